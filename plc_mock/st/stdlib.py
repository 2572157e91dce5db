"""Standard function blocks the ST sources call: IEC timers and edge triggers, and
PLCopen motion (MC_Power, MC_MoveAbsolute, MC_Halt, MC_Reset, MC_ReadActualPosition)
on simulated axes.

Each class declares its ST interface in ``ST_VARS`` (name -> (direction, type
name)); the compiler type-checks calls against it. Instances are built with the
runtime (``cls(rt)``) and called with no arguments after their inputs are set,
exactly like the generated function blocks. Timers read ``rt.now_ms``, the start
time of the current task cycle, as TwinCAT's TON reads the task's time.

Simulated axis (``SimAxis``, the value of an ``AXIS_REF``): position in the
axis unit (here mm of cable), velocity in unit/s. A move follows an exact
trapezoidal profile planned when it starts: ramp at ``Acceleration`` to at
most ``Velocity``, cruise, brake at ``Deceleration`` to stop on the target (a
triangle when the move is short; an axis moving away from the target, or too
fast to stop in time, first brakes to rest). The profile is sampled once per
cycle, after the programs ran. Error ids are the executor's own (docs/PLC.md).
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["BUILTIN_FBS", "SimAxis", "ERR_NOT_POWERED", "ERR_BAD_PARAMETER", "ERR_AXIS_FAULT"]

ERR_NOT_POWERED = 0x4260      # move or halt on an axis that is not powered
ERR_BAD_PARAMETER = 0x4221    # velocity/acceleration <= 0 or non-finite target
ERR_AXIS_FAULT = 0x4550       # the (simulated) drive reports a fault


class _Fb:
    ST_VARS: dict[str, tuple[str, str]] = {}
    __slots__ = ("_rt",)

    def __init__(self, rt: Any) -> None:
        self._rt = rt


# --- timers and triggers --------------------------------------------------------------
class TON(_Fb):
    """On-delay: Q rises once IN has been TRUE for PT; ET counts up to PT."""

    ST_VARS = {"IN": ("in", "BOOL"), "PT": ("in", "TIME"), "Q": ("out", "BOOL"),
               "ET": ("out", "TIME")}
    __slots__ = ("IN", "PT", "Q", "ET", "_start")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.IN = False
        self.PT = 0
        self.Q = False
        self.ET = 0
        self._start: int | None = None

    def __call__(self) -> None:
        if not self.IN:
            self._start = None
            self.Q = False
            self.ET = 0
            return
        now = self._rt.now_ms
        if self._start is None:
            self._start = now
        elapsed = now - self._start
        if elapsed >= self.PT:
            self.Q = True
            self.ET = self.PT
        else:
            self.Q = False
            self.ET = elapsed


class TOF(_Fb):
    """Off-delay: Q follows IN up, and falls once IN has been FALSE for PT."""

    ST_VARS = TON.ST_VARS
    __slots__ = ("IN", "PT", "Q", "ET", "_start")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.IN = False
        self.PT = 0
        self.Q = False
        self.ET = 0
        self._start: int | None = None

    def __call__(self) -> None:
        if self.IN:
            self._start = None
            self.Q = True
            self.ET = 0
            return
        if not self.Q:
            self.ET = 0 if self._start is None else self.ET
            return
        now = self._rt.now_ms
        if self._start is None:
            self._start = now
        elapsed = now - self._start
        if elapsed >= self.PT:
            self.Q = False
            self.ET = self.PT
        else:
            self.ET = elapsed


class TP(_Fb):
    """Pulse: a rising edge of IN gives Q = TRUE for exactly PT (not retriggerable)."""

    ST_VARS = TON.ST_VARS
    __slots__ = ("IN", "PT", "Q", "ET", "_start", "_last_in")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.IN = False
        self.PT = 0
        self.Q = False
        self.ET = 0
        self._start: int | None = None
        self._last_in = False

    def __call__(self) -> None:
        now = self._rt.now_ms
        if self._start is None and self.IN and not self._last_in:
            self._start = now
        self._last_in = self.IN
        if self._start is not None:
            elapsed = now - self._start
            if elapsed >= self.PT:
                self.Q = False
                self.ET = self.PT
                if not self.IN:
                    self._start = None
                    self.ET = 0
            else:
                self.Q = True
                self.ET = elapsed
        else:
            self.Q = False
            self.ET = 0


class R_TRIG(_Fb):
    """Rising edge: Q is TRUE for the one call where CLK went FALSE -> TRUE."""

    ST_VARS = {"CLK": ("in", "BOOL"), "Q": ("out", "BOOL")}
    __slots__ = ("CLK", "Q", "M")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.CLK = False
        self.Q = False
        self.M = False

    def __call__(self) -> None:
        self.Q = self.CLK and not self.M
        self.M = self.CLK


class F_TRIG(_Fb):
    """Falling edge: Q is TRUE for the one call where CLK went TRUE -> FALSE."""

    ST_VARS = R_TRIG.ST_VARS
    __slots__ = ("CLK", "Q", "M")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.CLK = False
        self.Q = False
        self.M = False   # previous CLK; no edge on the first call with CLK = FALSE

    def __call__(self) -> None:
        self.Q = self.M and not self.CLK
        self.M = self.CLK


# --- motion -----------------------------------------------------------------------------
class SimAxis:
    """A simulated NC axis: the value behind one AXIS_REF."""

    STANDSTILL_TOLERANCE = 1e-6

    def __init__(self, rt: Any) -> None:
        self.name = ""
        self.position = 0.0
        self.velocity = 0.0
        self.powered = False
        self.error_id = 0
        self.mode = "idle"          # idle | move | halt
        self.owner: Any = None      # the MC_* instance whose command is active
        self.target = 0.0
        self.peak_velocity = 0.0    # largest |velocity| seen: lets tests check the limits
        self._segments: list[tuple[float, float, float, float, float]] = []
        self._t = 0.0               # time since the active command started, s
        rt.register_axis(self)

    @property
    def in_error(self) -> bool:
        return self.error_id != 0

    @property
    def standstill(self) -> bool:
        return self.mode == "idle" and abs(self.velocity) < self.STANDSTILL_TOLERANCE

    def inject_fault(self, error_id: int = ERR_AXIS_FAULT) -> None:
        """Simulate a drive fault: the axis stops dead and every command errors."""
        self.error_id = error_id
        self._stop_dead()

    def _stop_dead(self) -> None:
        self.mode = "idle"
        self.velocity = 0.0
        self._segments = []

    def command(self, owner: Any, mode: str, target: float = 0.0, v_max: float = 0.0,
                acc: float = 0.0, dec: float = 0.0) -> None:
        """Start a move to ``target`` or a halt, from the present position and velocity."""
        self.owner = owner
        self.mode = mode
        self.target = target if mode == "move" else self.position
        self._t = 0.0
        if mode == "halt":
            self._segments = _brake(0.0, self.position, self.velocity, dec)
            self.target = _end_position(self._segments, self.position)
        else:
            self._segments = _trapezoid(self.position, self.velocity, target, v_max, acc, dec)

    def step(self, dt_s: float) -> None:
        if not self.powered or self.error_id:
            self._stop_dead()
            return
        if self.mode == "idle":
            self.velocity = 0.0
            return
        self._t += dt_s
        for t0, duration, p0, v0, a in self._segments:
            if self._t < t0 + duration:
                tau = self._t - t0
                self.position = p0 + v0 * tau + 0.5 * a * tau * tau
                self.velocity = v0 + a * tau
                self.peak_velocity = max(self.peak_velocity, abs(self.velocity))
                return
        self.position = self.target
        self.velocity = 0.0
        self.mode = "idle"


def _end_position(segments: list[tuple], default: float) -> float:
    if not segments:
        return default
    _, duration, p0, v0, a = segments[-1]
    return p0 + v0 * duration + 0.5 * a * duration * duration


def _brake(t0: float, p0: float, v0: float, dec: float) -> list[tuple]:
    """One segment from velocity v0 to standstill at ``dec``."""
    if v0 == 0.0:
        return []
    a = -math.copysign(dec, v0)
    return [(t0, abs(v0) / dec, p0, v0, a)]


def _trapezoid(p0: float, v0: float, target: float, v_max: float, acc: float,
               dec: float) -> list[tuple]:
    """Segments (t_start, duration, p_start, v_start, a) of a trapezoidal move to ``target``.

    Starting with velocity away from the target, or too fast to stop in time, the axis first
    brakes to standstill at ``dec`` and then moves from rest.
    """
    segments: list[tuple] = []
    t = 0.0
    distance = target - p0
    direction = 1.0 if distance > 0 else -1.0
    u0 = v0 * direction                       # speed towards the target
    if u0 < 0 or u0 * u0 / (2 * dec) > abs(distance) + 1e-12:
        segments = _brake(0.0, p0, v0, dec)
        if segments:
            _, duration, _, _, a = segments[0]
            t = duration
            p0 = p0 + v0 * duration + 0.5 * a * duration * duration
        distance = target - p0
        direction = 1.0 if distance > 0 else -1.0
        u0 = 0.0
    length = abs(distance)
    if length == 0.0 and u0 == 0.0:
        return segments
    peak = min(v_max, math.sqrt((2 * acc * dec * length + dec * u0 * u0) / (acc + dec)))
    peak = max(peak, 0.0)
    a1 = acc if peak >= u0 else -dec
    d1 = (peak * peak - u0 * u0) / (2 * a1) if peak != u0 else 0.0
    d3 = peak * peak / (2 * dec)
    d2 = max(length - d1 - d3, 0.0)
    pos = p0
    for duration, v_start, a in (
        ((peak - u0) / a1 if peak != u0 else 0.0, u0, a1),
        (d2 / peak if peak > 0 else 0.0, peak, 0.0),
        (peak / dec, peak, -dec),
    ):
        if duration <= 0.0:
            continue
        segments.append((t, duration, pos, v_start * direction, a * direction))
        pos += direction * (v_start * duration + 0.5 * a * duration * duration)
        t += duration
    return segments


class MC_Power(_Fb):
    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Enable": ("in", "BOOL"),
               "Enable_Positive": ("in", "BOOL"), "Enable_Negative": ("in", "BOOL"),
               "Override": ("in", "LREAL"), "Status": ("out", "BOOL"), "Valid": ("out", "BOOL"),
               "Error": ("out", "BOOL"), "ErrorID": ("out", "UDINT")}
    __slots__ = tuple(ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Enable = self.Enable_Positive = self.Enable_Negative = False
        self.Override = 100.0
        self.Status = self.Valid = self.Error = False
        self.ErrorID = 0

    def __call__(self) -> None:
        axis = self.Axis
        axis.powered = bool(self.Enable) and not axis.in_error
        if not self.Enable:
            axis.mode = "idle"
            axis.velocity = 0.0
        self.Status = axis.powered
        self.Valid = True
        self.Error = axis.in_error
        self.ErrorID = axis.error_id


class _MotionCommand(_Fb):
    """Shared PLCopen handshake: rising Execute starts; outputs latch while Execute."""

    __slots__ = ()

    def _start(self) -> None:
        raise NotImplementedError

    def _finished(self, axis: SimAxis) -> bool:
        raise NotImplementedError

    def _reset_outputs(self) -> None:
        self.Done = self.Busy = self.Active = self.CommandAborted = self.Error = False
        self.ErrorID = 0

    def _fail(self, error_id: int) -> None:
        self._reset_outputs()
        self.Error = True
        self.ErrorID = error_id

    def __call__(self) -> None:
        axis = self.Axis
        execute = bool(self.Execute)
        if execute and not self._last_execute:
            self._reset_outputs()
            if axis.in_error:
                self._fail(axis.error_id)
            elif not axis.powered:
                self._fail(ERR_NOT_POWERED)
            else:
                self._start()
        elif self.Busy:
            if axis.in_error:
                self._fail(axis.error_id)
            elif axis.owner is not self:
                self._reset_outputs()
                self.CommandAborted = True
            elif not axis.powered:
                self._fail(ERR_NOT_POWERED)
            elif self._finished(axis):
                self._reset_outputs()
                self.Done = True
                axis.owner = None
        elif not execute and not self._last_execute:
            # Done/Error/CommandAborted stay TRUE while Execute is held, else for one cycle.
            self._reset_outputs()
        self._last_execute = execute


class MC_MoveAbsolute(_MotionCommand):
    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Position": ("in", "LREAL"), "Velocity": ("in", "LREAL"),
               "Acceleration": ("in", "LREAL"), "Deceleration": ("in", "LREAL"),
               "Jerk": ("in", "LREAL"), "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"),
               "Active": ("out", "BOOL"), "CommandAborted": ("out", "BOOL"),
               "Error": ("out", "BOOL"), "ErrorID": ("out", "UDINT")}
    __slots__ = (*ST_VARS, "_last_execute")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Execute = False
        self.Position = self.Velocity = self.Acceleration = self.Deceleration = 0.0
        self.Jerk = 0.0
        self._reset_outputs()
        self._last_execute = False

    def _start(self) -> None:
        acc = self.Acceleration
        dec = self.Deceleration if self.Deceleration > 0 else acc
        values = (self.Position, self.Velocity, acc, dec)
        if not all(math.isfinite(v) for v in values) or min(self.Velocity, acc, dec) <= 0:
            self._fail(ERR_BAD_PARAMETER)
            return
        self.Axis.command(self, "move", self.Position, self.Velocity, acc, dec)
        self.Busy = self.Active = True

    def _finished(self, axis: SimAxis) -> bool:
        return axis.mode == "idle" and axis.position == self.Position


class MC_Halt(_MotionCommand):
    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Deceleration": ("in", "LREAL"), "Jerk": ("in", "LREAL"),
               "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Active": ("out", "BOOL"),
               "CommandAborted": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT")}
    __slots__ = (*ST_VARS, "_last_execute")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Execute = False
        self.Deceleration = self.Jerk = 0.0
        self._reset_outputs()
        self._last_execute = False

    def _start(self) -> None:
        if not (self.Deceleration > 0 and math.isfinite(self.Deceleration)):
            self._fail(ERR_BAD_PARAMETER)
            return
        self.Axis.command(self, "halt", dec=self.Deceleration)
        self.Busy = self.Active = True

    def _finished(self, axis: SimAxis) -> bool:
        return axis.standstill


class MC_Reset(_Fb):
    """Clears an axis error on a rising edge of Execute (Done while Execute is held)."""

    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT")}
    __slots__ = (*ST_VARS, "_last_execute")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Execute = self.Done = self.Busy = self.Error = False
        self.ErrorID = 0
        self._last_execute = False

    def __call__(self) -> None:
        if self.Execute and not self._last_execute:
            self.Axis.error_id = 0
            self.Axis.owner = None
            self.Done = True
        elif not self.Execute:
            self.Done = False
        self._last_execute = bool(self.Execute)


class MC_ReadActualPosition(_Fb):
    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Enable": ("in", "BOOL"),
               "Valid": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT"), "Position": ("out", "LREAL")}
    __slots__ = tuple(ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Enable = self.Valid = self.Busy = self.Error = False
        self.ErrorID = 0
        self.Position = 0.0

    def __call__(self) -> None:
        self.Valid = self.Busy = bool(self.Enable)
        self.Position = self.Axis.position if self.Enable else 0.0


BUILTIN_FBS: dict[str, type] = {
    cls.__name__: cls
    for cls in (TON, TOF, TP, R_TRIG, F_TRIG, MC_Power, MC_MoveAbsolute, MC_Halt, MC_Reset,
                MC_ReadActualPosition)
}

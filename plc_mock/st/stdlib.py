"""Standard function blocks the ST sources call: IEC timers and edge triggers, and
Tc2_MC2 motion (MC_Power, MC_MoveAbsolute, MC_Halt, MC_Home, MC_Reset,
MC_ReadActualPosition, MC_ReadAxisError, MC_ExtSetPointGenEnable/Disable and the
function MC_ExtSetPointGenFeed) on simulated axes.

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
cycle, after the programs ran; the actual position follows it after a dead time
(the following error). Error ids are the executor's own (docs/PLC.md).
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from typing import Any

from .types import ELEMENTARY, EnumType

__all__ = ["BUILTIN_FBS", "LIBRARY_TYPES", "SimAxis", "ext_set_point_gen_feed",
           "ERR_NOT_POWERED", "ERR_BAD_PARAMETER", "ERR_AXIS_FAULT", "ERR_FOLLOWING_ERROR",
           "ERR_NOT_LINKED"]

ERR_NOT_POWERED = 0x4260      # move or halt on an axis that is not powered
ERR_BAD_PARAMETER = 0x4221    # velocity <= 0, acceleration < 0, non-finite target, homing mode
ERR_AXIS_FAULT = 0x4650       # the (simulated) drive reports a fault
ERR_FOLLOWING_ERROR = 0x4550  # following error above SimAxis.FOLLOWING_ERROR_LIMIT
ERR_NOT_LINKED = 0x4FFF       # the AXIS_REF is not linked to an NC axis


class _Fb:
    ST_VARS: dict[str, tuple[str, str]] = {}
    __slots__ = ("_rt",)

    def __init__(self, rt: Any) -> None:
        self._rt = rt


def _bound(axis: SimAxis | None) -> SimAxis:
    """The AXIS_REF of a VAR_IN_OUT: None until the calling program binds it."""
    if axis is None:
        raise AttributeError("AXIS_REF is not bound")
    return axis


def _new_slots(base: type[_Fb], names: Iterable[str]) -> tuple[str, ...]:
    """A subclass's own slots: ``names`` without the ones ``base`` already holds."""
    return tuple(name for name in names if name not in base.__slots__)


# --- timers and triggers --------------------------------------------------------------
class _Timer(_Fb):
    """IN, PT -> Q, ET of Tc2_Standard's timers; ``_start`` is when the running period began."""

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


class TON(_Timer):
    """On-delay: Q rises once IN has been TRUE for PT; ET counts up to PT."""

    __slots__ = ()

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


class TOF(_Timer):
    """Off-delay: Q follows IN up, and falls once IN has been FALSE for PT."""

    __slots__ = ()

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


class TP(_Timer):
    """Pulse: a rising edge of IN gives Q = TRUE for exactly PT (not retriggerable)."""

    __slots__ = ("_last_in",)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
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


class _Trigger(_Fb):
    """CLK -> Q of Tc2_Standard's edge detectors; M is the previous CLK."""

    ST_VARS = {"CLK": ("in", "BOOL"), "Q": ("out", "BOOL")}
    __slots__ = ("CLK", "Q", "M")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.CLK = False
        self.Q = False
        self.M = False   # no edge on a first call with CLK = FALSE


class R_TRIG(_Trigger):
    """Rising edge: Q is TRUE for the one call where CLK went FALSE -> TRUE."""

    __slots__ = ()

    def __call__(self) -> None:
        self.Q = self.CLK and not self.M
        self.M = self.CLK


class F_TRIG(_Trigger):
    """Falling edge: Q is TRUE for the one call where CLK went TRUE -> FALSE."""

    __slots__ = ()

    def __call__(self) -> None:
        self.Q = self.M and not self.CLK
        self.M = self.CLK


# --- motion -----------------------------------------------------------------------------
class SimAxis:
    """A simulated NC axis: the value behind one AXIS_REF.

    Two positions, as on an NC axis: the set point (``set_position``), made by the NC's
    own profile (MC_MoveAbsolute, MC_Halt) or fed by the PLC (external set-point generator),
    and the actual position (``position``), which follows the set point after a dead time of
    ``LAG_CYCLES`` cycles: the following error ``set_position - position`` is the velocity
    times that dead time, like a position loop with velocity feed-forward, and the NC's
    following-error monitoring faults the axis (``ERR_FOLLOWING_ERROR``) when it exceeds
    ``FOLLOWING_ERROR_LIMIT`` (a set point that jumps, an axis that cannot follow). Only a *linked*
    axis (``linked``: the mock links every AXIS_REF that is a GVL or PROGRAM variable, as
    the I/O configuration links those to NC axes) powers and moves; every command on an
    unlinked one fails with ``ERR_NOT_LINKED``.
    """

    STANDSTILL_TOLERANCE = 1e-6
    LAG_CYCLES = 2                  # following error = velocity x 20 ms
    FOLLOWING_ERROR_LIMIT = 5.0     # unit: the NC's default position-lag limit, 5 mm
    DEFAULT_ACCELERATION = 500.0    # unit/s^2: the NC's value when a command passes 0
    DEFAULT_DECELERATION = 500.0

    def __init__(self, rt: Any) -> None:
        self.name = ""
        self.linked = False
        self.powered = False
        self.error_id = 0
        self.homed = False
        self.mode = "idle"          # idle | move | halt | external
        self.owner: Any = None      # the MC_* instance whose command is active
        self.target = 0.0
        self.set_position = 0.0
        self.set_velocity = 0.0
        self.velocity = 0.0         # actual velocity, unit/s
        self.peak_velocity = 0.0    # largest |velocity| seen: lets tests check the limits
        self._position = 0.0
        self._lag: list[tuple[float, float]] = []   # set points on their way to the actual
        self._segments: list[tuple[float, float, float, float, float]] = []
        self._t = 0.0               # time since the active command started, s
        rt.register_axis(self)

    @property
    def position(self) -> float:
        """Actual position (NcToPlc.ActPos)."""
        return self._position

    @position.setter
    def position(self, value: float) -> None:
        """Place the axis at rest at ``value`` (set point and actual), as a test or the mock
        placing the platform does."""
        self._position = self.set_position = float(value)
        self.velocity = self.set_velocity = 0.0
        self._lag = []

    @property
    def in_error(self) -> bool:
        return self.error_id != 0

    @property
    def standstill(self) -> bool:
        return (self.mode in ("idle", "external") and abs(self.velocity) < self.STANDSTILL_TOLERANCE
                and abs(self.set_velocity) < self.STANDSTILL_TOLERANCE
                and self._position == self.set_position)

    @property
    def moving(self) -> bool:
        return not self.standstill

    @property
    def following_error(self) -> float:
        return self.set_position - self._position

    def inject_fault(self, error_id: int = ERR_AXIS_FAULT) -> None:
        """Simulate a drive fault: the axis stops dead and every command errors."""
        self.error_id = error_id
        self._stop_dead()

    def _stop_dead(self) -> None:
        self.mode = "idle"
        self.position = self._position
        self._segments = []

    def command(self, owner: Any, mode: str, target: float = 0.0, v_max: float = 0.0,
                acc: float = 0.0, dec: float = 0.0) -> None:
        """Start a move to ``target``, a halt or external set points, from the present set
        point and set velocity."""
        self.owner = owner
        self.mode = mode
        self._t = 0.0
        self._segments = []
        if mode == "halt":
            self._segments = _brake(0.0, self.set_position, self.set_velocity, dec)
            self.target = _end_position(self._segments, self.set_position)
        elif mode == "move":
            self.target = target
            self._segments = _trapezoid(self.set_position, self.set_velocity, target, v_max,
                                        acc, dec)
        else:
            self.target = self.set_position

    def feed(self, position: float, velocity: float) -> None:
        """MC_ExtSetPointGenFeed: this cycle's set point, when the external generator is on."""
        if self.mode == "external":
            self.set_position = float(position)
            self.set_velocity = float(velocity)

    def step(self, dt_s: float) -> None:
        if not self.linked:
            return
        if not self.powered or self.error_id:
            self._stop_dead()
            return
        self._generate(dt_s)
        self._lag.append((self.set_position, self.set_velocity))
        if len(self._lag) > self.LAG_CYCLES:
            self._position, self.velocity = self._lag.pop(0)
        self.peak_velocity = max(self.peak_velocity, abs(self.velocity))
        if abs(self.following_error) > self.FOLLOWING_ERROR_LIMIT:
            self.inject_fault(ERR_FOLLOWING_ERROR)

    def _generate(self, dt_s: float) -> None:
        if self.mode == "external":
            return
        if self.mode == "idle":
            self.set_velocity = 0.0
            return
        self._t += dt_s
        for t0, duration, p0, v0, a in self._segments:
            if self._t < t0 + duration:
                tau = self._t - t0
                self.set_position = p0 + v0 * tau + 0.5 * a * tau * tau
                self.set_velocity = v0 + a * tau
                return
        self.set_position = self.target
        self.set_velocity = 0.0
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


# Library types of Tc2_MC2 the blocks below use (values as in the library's declarations).
MC_BUFFER_MODE = EnumType("MC_BufferMode", ELEMENTARY["INT"], {
    "MC_Aborting": 0, "MC_Buffered": 1, "MC_BlendingLow": 2, "MC_BlendingPrevious": 3,
    "MC_BlendingNext": 4, "MC_BlendingHigh": 5})
MC_HOMING_MODE = EnumType("MC_HomingMode", ELEMENTARY["INT"], {
    "MC_DefaultHoming": 0, "MC_Direct": 1, "MC_ForceCalibration": 2, "MC_ResetCalibration": 3})
E_POSITION_TYPE = EnumType("E_PositionType", ELEMENTARY["INT"], {
    "POSITIONTYPE_ABSOLUTE": 1, "POSITIONTYPE_RELATIVE": 2})
LIBRARY_TYPES = {t.name: t for t in (MC_BUFFER_MODE, MC_HOMING_MODE, E_POSITION_TYPE)}


def _refusal(axis: SimAxis) -> int:
    """The ErrorID a command on ``axis`` fails with before it starts (0: it may start)."""
    if not axis.linked:
        return ERR_NOT_LINKED
    if axis.in_error:
        return axis.error_id
    if not axis.powered:
        return ERR_NOT_POWERED
    return 0


class MC_Power(_Fb):
    """Software enable of an axis. Enable_Positive/Enable_Negative are accepted and stored;
    the simulation does not restrict the direction. BufferMode is accepted (the disable is
    always immediate: the program stops the axes first)."""

    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Enable": ("in", "BOOL"),
               "Enable_Positive": ("in", "BOOL"), "Enable_Negative": ("in", "BOOL"),
               "Override": ("in", "LREAL"), "BufferMode": ("in", "MC_BufferMode"),
               "Status": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Active": ("out", "BOOL"),
               "Error": ("out", "BOOL"), "ErrorID": ("out", "UDINT")}
    __slots__ = tuple(ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis: SimAxis | None = None
        self.Enable = self.Enable_Positive = self.Enable_Negative = False
        self.Override = 100.0
        self.BufferMode = 0
        self.Status = self.Busy = self.Active = self.Error = False
        self.ErrorID = 0

    def __call__(self) -> None:
        axis = _bound(self.Axis)
        enable = bool(self.Enable)
        if not axis.linked:
            self.Status = self.Active = False
            self.Busy = enable
            self.Error = enable
            self.ErrorID = ERR_NOT_LINKED if enable else 0
            return
        axis.powered = enable and not axis.in_error
        if not axis.powered and axis.mode != "idle":
            axis._stop_dead()
        self.Status = self.Active = axis.powered
        self.Busy = enable
        self.Error = axis.in_error
        self.ErrorID = axis.error_id


class _MotionCommand(_Fb):
    """Shared PLCopen handshake: rising Execute starts; outputs latch while Execute."""

    __slots__ = ("Axis", "Execute", "Done", "Busy", "Active", "CommandAborted", "Error",
                 "ErrorID", "_last_execute")
    Axis: SimAxis | None
    Execute: bool
    _last_execute: bool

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
        axis = _bound(self.Axis)
        execute = bool(self.Execute)
        if execute and not self._last_execute:
            self._reset_outputs()
            refusal = _refusal(axis)
            if refusal:
                self._fail(refusal)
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


def _or_default(value: float, default: float) -> float:
    """PLCopen: an acceleration or deceleration of 0 means the axis' configured value."""
    return default if value == 0.0 else value


class MC_MoveAbsolute(_MotionCommand):
    """Trapezoidal move of the NC's own profile. BufferMode and Options are accepted
    (every move aborts the one before, MC_Aborting); Jerk is ignored (no jerk limit)."""

    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Position": ("in", "LREAL"), "Velocity": ("in", "LREAL"),
               "Acceleration": ("in", "LREAL"), "Deceleration": ("in", "LREAL"),
               "Jerk": ("in", "LREAL"), "BufferMode": ("in", "MC_BufferMode"),
               "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"),
               "Active": ("out", "BOOL"), "CommandAborted": ("out", "BOOL"),
               "Error": ("out", "BOOL"), "ErrorID": ("out", "UDINT")}
    __slots__ = _new_slots(_MotionCommand, ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Execute = False
        self.Position = self.Velocity = self.Acceleration = self.Deceleration = 0.0
        self.Jerk = 0.0
        self.BufferMode = 0
        self._reset_outputs()
        self._last_execute = False

    def _start(self) -> None:
        acc = _or_default(self.Acceleration, SimAxis.DEFAULT_ACCELERATION)
        dec = _or_default(self.Deceleration, SimAxis.DEFAULT_DECELERATION)
        values = (self.Position, self.Velocity, acc, dec)
        if not all(math.isfinite(v) for v in values) or min(self.Velocity, acc, dec) <= 0:
            self._fail(ERR_BAD_PARAMETER)
            return
        _bound(self.Axis).command(self, "move", self.Position, self.Velocity, acc, dec)
        self.Busy = self.Active = True

    def _finished(self, axis: SimAxis) -> bool:
        return axis.mode == "idle" and axis.standstill and axis.position == self.Position


class MC_Halt(_MotionCommand):
    """Brakes the axis' set point to standstill; the axis is free for the next command."""

    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Deceleration": ("in", "LREAL"), "Jerk": ("in", "LREAL"),
               "BufferMode": ("in", "MC_BufferMode"),
               "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Active": ("out", "BOOL"),
               "CommandAborted": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT")}
    __slots__ = _new_slots(_MotionCommand, ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Execute = False
        self.Deceleration = self.Jerk = 0.0
        self.BufferMode = 0
        self._reset_outputs()
        self._last_execute = False

    def _start(self) -> None:
        dec = _or_default(self.Deceleration, SimAxis.DEFAULT_DECELERATION)
        if not (dec > 0 and math.isfinite(dec)):
            self._fail(ERR_BAD_PARAMETER)
            return
        _bound(self.Axis).command(self, "halt", dec=dec)
        self.Busy = self.Active = True

    def _finished(self, axis: SimAxis) -> bool:
        return axis.mode == "idle" and axis.standstill


class MC_Home(_MotionCommand):
    """Referencing. MC_Direct sets the position to ``Position`` without a move (the axis must
    be at standstill); MC_ForceCalibration / MC_ResetCalibration set / clear the homed flag.
    MC_DefaultHoming (a search for a cam or a zero pulse) is not simulated: it fails with
    ERR_BAD_PARAMETER. BufferMode and bCalibrationCam are accepted."""

    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Position": ("in", "LREAL"), "HomingMode": ("in", "MC_HomingMode"),
               "BufferMode": ("in", "MC_BufferMode"), "bCalibrationCam": ("in", "BOOL"),
               "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Active": ("out", "BOOL"),
               "CommandAborted": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT")}
    __slots__ = _new_slots(_MotionCommand, ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Execute = self.bCalibrationCam = False
        self.Position = 0.0
        self.HomingMode = self.BufferMode = 0
        self._reset_outputs()
        self._last_execute = False

    def _start(self) -> None:
        axis = _bound(self.Axis)
        mode = self.HomingMode
        modes = MC_HOMING_MODE.members
        if mode == modes["MC_Direct"]:
            if not (math.isfinite(self.Position) and axis.standstill):
                self._fail(ERR_BAD_PARAMETER)
                return
            axis.position = self.Position
            axis.homed = True
        elif mode in (modes["MC_ForceCalibration"], modes["MC_ResetCalibration"]):
            axis.homed = mode == modes["MC_ForceCalibration"]
        else:
            self._fail(ERR_BAD_PARAMETER)
            return
        axis.owner = self
        self.Busy = self.Active = True

    def _finished(self, axis: SimAxis) -> bool:
        return True


class MC_Reset(_Fb):
    """Clears an axis error on a rising edge of Execute (Done while Execute is held)."""

    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT")}
    __slots__ = (*ST_VARS, "_last_execute")

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis: SimAxis | None = None
        self.Execute = self.Done = self.Busy = self.Error = False
        self.ErrorID = 0
        self._last_execute = False

    def __call__(self) -> None:
        if self.Execute and not self._last_execute:
            axis = _bound(self.Axis)
            if not axis.linked:
                self.Done, self.Error, self.ErrorID = False, True, ERR_NOT_LINKED
            else:
                axis.error_id = 0
                axis.owner = None
                self.Done, self.Error, self.ErrorID = True, False, 0
        elif not self.Execute:
            self.Done = self.Error = False
            self.ErrorID = 0
        self._last_execute = bool(self.Execute)


class _ReadValue(_Fb):
    """Shared by the MC_Read* blocks: outputs valid while Enable, on a linked axis."""

    __slots__ = ("Axis", "Enable", "Valid", "Busy", "Error", "ErrorID")
    Axis: SimAxis | None
    Enable: bool

    def _read(self, valid: bool) -> None:
        raise NotImplementedError

    def __call__(self) -> None:
        enable = bool(self.Enable)
        linked = _bound(self.Axis).linked
        self.Busy = enable
        self.Valid = enable and linked
        self.Error = enable and not linked
        self.ErrorID = ERR_NOT_LINKED if self.Error else 0
        self._read(self.Valid)


class MC_ReadActualPosition(_ReadValue):
    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Enable": ("in", "BOOL"),
               "Valid": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT"), "Position": ("out", "LREAL")}
    __slots__ = _new_slots(_ReadValue, ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Enable = self.Valid = self.Busy = self.Error = False
        self.ErrorID = 0
        self.Position = 0.0

    def _read(self, valid: bool) -> None:
        self.Position = _bound(self.Axis).position if valid else 0.0


class MC_ReadAxisError(_ReadValue):
    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Enable": ("in", "BOOL"),
               "Valid": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT"), "AxisErrorID": ("out", "DWORD")}
    __slots__ = _new_slots(_ReadValue, ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Enable = self.Valid = self.Busy = self.Error = False
        self.ErrorID = self.AxisErrorID = 0

    def _read(self, valid: bool) -> None:
        self.AxisErrorID = _bound(self.Axis).error_id if valid else 0


class _ExtSetPointGen(_Fb):
    """Shared by MC_ExtSetPointGenEnable/Disable: act on a rising Execute; Enabled always
    shows whether the axis takes its set points from MC_ExtSetPointGenFeed."""

    __slots__ = ("Axis", "Execute", "Done", "Busy", "Error", "ErrorID", "Enabled",
                 "_last_execute")
    Axis: SimAxis | None
    Execute: bool
    _last_execute: bool

    def _act(self, axis: SimAxis) -> None:
        raise NotImplementedError

    def __call__(self) -> None:
        axis = _bound(self.Axis)
        execute = bool(self.Execute)
        if execute and not self._last_execute:
            refusal = _refusal(axis)
            self.Done, self.Error, self.ErrorID = not refusal, bool(refusal), refusal
            if not refusal:
                self._act(axis)
        elif not execute:
            self.Done = self.Error = False
            self.ErrorID = 0
        self.Busy = False
        self.Enabled = axis.mode == "external"
        self._last_execute = execute


class MC_ExtSetPointGenEnable(_ExtSetPointGen):
    """From now on the axis' set point is what MC_ExtSetPointGenFeed writes each cycle
    (starting from its present set point). ``Position`` (target monitoring) and
    PositionType are accepted."""

    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Position": ("in", "LREAL"), "PositionType": ("in", "E_PositionType"),
               "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT"), "Enabled": ("out", "BOOL")}
    __slots__ = _new_slots(_ExtSetPointGen, ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Execute = self.Done = self.Busy = self.Error = self.Enabled = False
        self.Position = 0.0
        self.PositionType = 1
        self.ErrorID = 0
        self._last_execute = False

    def _act(self, axis: SimAxis) -> None:
        axis.command(self, "external")


class MC_ExtSetPointGenDisable(_ExtSetPointGen):
    """The axis' own generator again; it holds the last set point (brakes first if it still
    moved)."""

    ST_VARS = {"Axis": ("inout", "AXIS_REF"), "Execute": ("in", "BOOL"),
               "Done": ("out", "BOOL"), "Busy": ("out", "BOOL"), "Error": ("out", "BOOL"),
               "ErrorID": ("out", "UDINT"), "Enabled": ("out", "BOOL")}
    __slots__ = _new_slots(_ExtSetPointGen, ST_VARS)

    def __init__(self, rt: Any) -> None:
        super().__init__(rt)
        self.Axis = None
        self.Execute = self.Done = self.Busy = self.Error = self.Enabled = False
        self.ErrorID = 0
        self._last_execute = False

    def _act(self, axis: SimAxis) -> None:
        if axis.mode == "external":
            axis.command(self, "halt", dec=SimAxis.DEFAULT_DECELERATION)


def ext_set_point_gen_feed(axis: SimAxis, position: float, velocity: float,
                           acceleration: float, direction: int) -> bool:
    """FUNCTION MC_ExtSetPointGenFeed: copies the set point into the axis' cyclic interface;
    its result is always FALSE, as in Tc2_MC2. Acceleration and Direction are accepted."""
    axis.feed(position, velocity)
    return False


# FUNCTION MC_ExtSetPointGenFeed's inputs in declared order, then its VAR_IN_OUT.
EXT_SET_POINT_GEN_FEED_VARS = (("Position", "LREAL"), ("Velocity", "LREAL"),
                               ("Acceleration", "LREAL"), ("Direction", "DINT"),
                               ("Axis", "AXIS_REF"))


BUILTIN_FBS: dict[str, type[_Fb]] = {
    cls.__name__: cls
    for cls in (TON, TOF, TP, R_TRIG, F_TRIG, MC_Power, MC_MoveAbsolute, MC_Halt, MC_Home,
                MC_Reset, MC_ReadActualPosition, MC_ReadAxisError, MC_ExtSetPointGenEnable,
                MC_ExtSetPointGenDisable)
}

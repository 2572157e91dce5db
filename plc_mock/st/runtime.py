"""One running PLC: GVL memory, program instances, simulated axes and the task clock.

``Runtime.cycle()`` is one cycle of the PLC task: it calls every scheduled
program in order, then advances every simulated axis by the cycle time, then the
clock. Time is simulated: ``now_ms`` is the start of the current cycle (0 for the
first), so a TON with PT = 300 ms called every cycle from cycle k on gives Q on
cycle k + 30, whatever the wall-clock speed. ``F_GetSystemTime()`` returns
``start_filetime_100ns + now_ms * 10_000`` (100 ns units since 1601-01-01).

The task timing can be made imperfect, as a real task's is (``CycleTiming``): each
cycle may start up to ``jitter_ms`` after its tick, and a cycle may overrun (run longer
than the cycle time), so that the next one or more ticks are skipped as a TwinCAT task
skips them ("cycle time exceeded"). Timers and axes always see the task time that
actually passed, so ST that counts time with TON rather than cycles does not notice.
"""

from __future__ import annotations

import random
import threading
import traceback
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

from .errors import StError, StRuntimeError
from .memory import Memory
from .stdlib import SimAxis
from .tcunit import TcUnitRunner, TestResult

if TYPE_CHECKING:
    from .memory import SymbolInfo
    from .project import Project

__all__ = ["Runtime", "CycleTiming", "GENERATED_FILENAME", "DEFAULT_START_FILETIME_100NS"]

GENERATED_FILENAME = "<st-generated>"
# 2026-01-01T00:00:00Z as a Windows FILETIME (100 ns since 1601-01-01).
DEFAULT_START_FILETIME_100NS = 134_115_552_000_000_000


@dataclass(frozen=True)
class CycleTiming:
    """Imperfect task timing, drawn from a seeded generator (runs repeat exactly).

    ``jitter_ms``: each cycle starts 0..jitter_ms after its tick (less than the cycle
    time). ``overrun_share``: the share of cycles that overrun; an overrun skips 1 to
    ``max_skipped_ticks`` ticks before the next cycle starts.
    """

    jitter_ms: int = 0
    overrun_share: float = 0.0
    max_skipped_ticks: int = 1
    seed: int = 0

    def check(self, cycle_ms: int) -> None:
        if not 0 <= self.jitter_ms < cycle_ms:
            raise ValueError(f"jitter_ms must be 0..{cycle_ms - 1} (below the cycle time), "
                             f"not {self.jitter_ms}")
        if not 0.0 <= self.overrun_share <= 1.0:
            raise ValueError(f"overrun_share must be 0..1, not {self.overrun_share}")
        if self.max_skipped_ticks < 1:
            raise ValueError(f"max_skipped_ticks must be at least 1, not {self.max_skipped_ticks}")


class Runtime:
    """Instantiated project. Build with :meth:`Project.instantiate`."""

    def __init__(self, project: Project, programs: list[str], cycle_ms: int = 10,
                 start_filetime_100ns: int = DEFAULT_START_FILETIME_100NS,
                 timing: CycleTiming | None = None) -> None:
        if cycle_ms <= 0:
            raise ValueError("cycle_ms must be positive")
        self.project = project
        self.cycle_ms = cycle_ms
        self.timing = timing or CycleTiming()
        self.timing.check(cycle_ms)
        self._random = random.Random(self.timing.seed)
        self._tick = 0                 # the task tick the current cycle belongs to
        self.cycle_count = 0
        self.now_ms = 0
        self.start_filetime_100ns = start_filetime_100ns
        self.lock = threading.RLock()
        self.tcunit = TcUnitRunner(self)
        self._axes: list[SimAxis] = []
        ns = project.new_namespace(self)
        self._ns = ns
        gvls: dict[str, tuple[Any, Any, list[int]]] = {}
        for gname, (layout, groups) in project.gvl_layouts.items():
            obj = ns[f"_make_gvl_{gname}"](self)
            ns[f"_g_{gname}"] = obj
            gvls[gname] = (layout, obj, groups)
        self._programs: dict[str, Any] = {}
        for pname in project.program_names:
            inst = ns[f"_c_{pname}"](self)
            ns[f"_p_{pname}"] = inst
            self._programs[pname.lower()] = inst
        self._scheduled = []
        for name in programs:
            inst = self._programs.get(name.lower())
            if inst is None:
                raise StError(f"no PROGRAM {name!r} in {project.root} "
                              f"(programs: {', '.join(project.program_names) or 'none'})")
            self._scheduled.append(inst)
        self.memory = Memory(gvls, self.lock)
        self.axes: dict[str, SimAxis] = self._name_axes(gvls)
        self._publish_axes()

    # --- used by generated code and stdlib ----------------------------------------------
    def register_axis(self, axis: SimAxis) -> None:
        self._axes.append(axis)

    def system_time_100ns(self) -> int:
        return self.start_filetime_100ns + self.now_ms * 10_000

    # --- scheduling ---------------------------------------------------------------------
    def cycle(self) -> None:
        """Run one task cycle; raises StRuntimeError naming the ST file:line on failure."""
        with self.lock:
            try:
                for program in self._scheduled:
                    program()
            except StError:
                raise
            except Exception as exc:  # noqa: BLE001 - mapped to the ST statement below
                raise StRuntimeError(f"{self._st_location(exc)}: {type(exc).__name__}: {exc} "
                                     f"(cycle {self.cycle_count})") from exc
            next_ms = self._next_start_ms()
            dt_s = (next_ms - self.now_ms) / 1000.0
            for axis in self._axes:
                axis.step(dt_s)
            self.cycle_count += 1
            self.now_ms = next_ms

    def _next_start_ms(self) -> int:
        """When the next cycle starts: the next tick (or a later one after an overrun),
        plus this cycle's start jitter."""
        timing = self.timing
        self._tick += 1
        if timing.overrun_share and self._random.random() < timing.overrun_share:
            self._tick += self._random.randint(1, timing.max_skipped_ticks)
        jitter = self._random.randint(0, timing.jitter_ms) if timing.jitter_ms else 0
        return self._tick * self.cycle_ms + jitter

    def run_cycles(self, count: int) -> None:
        for _ in range(count):
            self.cycle()

    def run_for_ms(self, duration_ms: int) -> None:
        """Run cycles until ``duration_ms`` of task time have passed."""
        end_ms = self.now_ms + duration_ms
        while self.now_ms < end_ms:
            self.cycle()

    def run_tcunit(self, max_cycles: int = 100_000) -> list[TestResult]:
        """Cycle until every TcUnit test finished (or ``max_cycles``); returns the results."""
        for _ in range(max_cycles):
            self.cycle()
            if self.tcunit.all_finished:
                break
        return self.tcunit.ordered_results()

    def _st_location(self, exc: BaseException) -> str:
        origin = self.project.origin
        where = None
        for frame in traceback.extract_tb(exc.__traceback__):
            if frame.filename == GENERATED_FILENAME and frame.lineno and \
                    frame.lineno <= len(origin):
                where = origin[frame.lineno - 1] or where
        return str(where) if where is not None else "<ST>"

    # --- inspection ---------------------------------------------------------------------
    def program(self, name: str) -> Any:
        """The instance of PROGRAM ``name`` (attributes are its variables)."""
        found = self._programs.get(name.lower())
        if found is None:
            raise KeyError(f"no PROGRAM {name!r}")
        return found

    def call_function(self, name: str, *args: Any) -> Any:
        """Call ST FUNCTION ``name`` with its inputs in declared order (Python values)."""
        info = self.project.c.functions.get(name.lower())
        if info is None:
            raise KeyError(f"no FUNCTION {name!r}")
        with self.lock:
            return self._ns[f"_f_{info.name}"](*args)

    def gvl(self, name: str) -> Any:
        return self._ns[f"_g_{self.project.gvl_name(name)}"]

    # --- memory API (see plc_mock.st docstring) ---------------------------------------
    @property
    def symbols(self) -> dict[str, SymbolInfo]:
        return self.memory.symbols

    @property
    def computed_symbols(self) -> list[SymbolInfo]:
        """Read-only inputs outside the GVLs: each named axis' ``.NcToPlc.ActPos`` etc."""
        return self.memory.computed_symbols

    def resolve(self, path: str) -> SymbolInfo:
        return self.memory.resolve(path)

    def read_bytes(self, path: str) -> bytes:
        return self.memory.read_bytes(path)

    def write_bytes(self, path: str, data: bytes) -> None:
        self.memory.write_bytes(path, data)

    def get(self, path: str) -> Any:
        return self.memory.get(path)

    def set(self, path: str, value: Any) -> None:
        self.memory.set(path, value)

    def _publish_axes(self) -> None:
        """Link every named axis (a GVL or PROGRAM variable: what the I/O configuration links
        to an NC axis) and serve its NcToPlc values by symbol name, as TwinCAT does."""
        from .types import ELEMENTARY

        lreal = ELEMENTARY["LREAL"]
        for path, axis in self.axes.items():
            axis.linked = True
            for name, getter, comment in (
                    ("ActPos", lambda a=axis: a.position, "actual position"),
                    ("ActVelo", lambda a=axis: a.velocity, "actual velocity"),
                    ("SetPos", lambda a=axis: a.set_position, "set position"),
                    ("PosDiff", lambda a=axis: a.following_error, "following error")):
                self.memory.add_computed(f"{path}.NcToPlc.{name}", lreal, getter, comment)

    def _name_axes(self, gvls: dict[str, tuple[Any, Any, list[int]]]) -> dict[str, SimAxis]:
        named: dict[str, SimAxis] = {}

        def visit(path: str, value: Any) -> None:
            if isinstance(value, SimAxis):
                value.name = path
                named[path] = value
            elif isinstance(value, list):
                for i, item in enumerate(value):
                    visit(f"{path}[{i}]", item)

        def visit_fields(prefix: str, fields: list[tuple[str, Any, Any]]) -> None:
            for name, ftype, value in fields:
                if isinstance(value, list) and value and isinstance(value[0], SimAxis):
                    for i, axis in enumerate(value):
                        axis.name = f"{prefix}.{name}[{ftype.lo + i}]"
                        named[axis.name] = axis
                else:
                    visit(f"{prefix}.{name}", value)

        for gname, (layout, obj, _groups) in gvls.items():
            visit_fields(gname, [(f.name, f.type, getattr(obj, f.attr)) for f in layout.fields])
        for fb in self.project.c.programs.values():
            inst = self._programs[fb.name.lower()]
            visit_fields(fb.name, [(d.name, d.type, getattr(inst, d.attr))
                                   for d in fb.vars.values() if d.direction != "temp"])
        return named


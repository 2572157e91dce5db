"""One mock CX5130, wired: the ST program loaded and its cell started, the ADS (and
optionally OPC-UA) server around the symbols, the replay feeding the inputs, and the
10 ms task of :mod:`plc_mock.task` running it all until stopped.

:func:`serve` is what ``cdpr-plc-mock serve`` runs; :func:`load_runtime`,
:func:`start_cell` and :func:`place_platform_at_stop_1` are the steps tests and
benchmarks reuse on their own runtimes.
"""

from __future__ import annotations

import gc
import sys
import threading
from collections.abc import Callable
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from plc_mock.ads.datatypes import DataTypeCatalog
from plc_mock.ads.state import PlcRunState
from plc_mock.ads_server import AMS_PORT_PLC, MockAdsServer, PlcAdsHandler, SymbolTable
from plc_mock.replay import DC_TICKS_PER_CYCLE, Replay, TorqueFeed
from plc_mock.task import CYCLE_S, CycleSummary, PlcTask

__all__ = [
    "DEFAULT_PROJECT_DIR",
    "BindError",
    "ServeConfig",
    "load_runtime",
    "place_platform_at_stop_1",
    "serve",
    "start_cell",
]


def _bundled_project_dir() -> Path:
    """The project's own ``twincat_st/``: the one place that knows where it is.

    A wheel ships it as ``plc_mock/twincat_st`` (pyproject.toml maps it there);
    in a source checkout, editable install or not, it is the repo-root folder
    beside ``plc_mock/``.
    """
    installed = resources.files("plc_mock") / "twincat_st"
    if installed.is_dir():
        return Path(str(installed))  # installed from a wheel: a real folder
    return Path(__file__).resolve().parent.parent / "twincat_st"


DEFAULT_PROJECT_DIR = _bundled_project_dir()


@dataclass(frozen=True)
class ServeConfig:
    """Everything ``serve`` needs besides the torque feed (the CLI's options)."""

    ip: str = "127.0.0.1"
    ads_port: int = 48898
    ams_net_id: str = "127.0.0.1.1.1"
    opcua_endpoint: str | None = None
    speed: float = 1.0
    run_program: bool = True
    toolpath: bool = False  # run the ST toolpath through its stops instead of resting at stop 1
    cycles: int | None = None
    linger_s: float = 1.0  # after the last sample, keep serving this long (clients catch up)
    project_dir: Path = DEFAULT_PROJECT_DIR


class BindError(OSError):
    """A server could not bind its address; ``address`` names it (``ADS 127.0.0.2:48898``)."""

    def __init__(self, address: str, reason: str) -> None:
        super().__init__(f"cannot serve {address}: {reason}")
        self.address = address


def load_runtime(project_dir: Path, run_program: bool, dc_start_100ns: int):
    """The ST executor's runtime of ``project_dir``: MAIN scheduled when ``run_program``;
    its clock (``F_GetSystemTime``) starts at ``dc_start_100ns``."""
    from plc_mock.st import load_project

    project = load_project(project_dir)
    return project.instantiate(programs=["MAIN"] if run_program else [],
                               cycle_ms=round(CYCLE_S * 1000),
                               start_filetime_100ns=dc_start_100ns)


def place_platform_at_stop_1(runtime) -> None:
    """Replay: the platform rests at stop 1 from power-up (docs/INTERFACES.md section 3).

    Puts the four simulated axes at the cable lengths of stop 1 as the ST
    program itself computes them (``MAIN.fbToolpath``'s stop table and
    ``F_CableLength``): the platform on the park fixture, where
    FB_CdprToolpath references the axes (MC_Home, MC_Direct) and rests.
    """
    toolpath = runtime.program("MAIN").fbToolpath
    # ST arrays are lists whose index 0 holds the lower bound (stop 1).
    x_m, y_m, z_m = toolpath.afStopX[0], toolpath.afStopY[0], toolpath.afStopZ[0]
    for cable in range(1, 5):
        length_mm = runtime.call_function("F_CableLength", x_m, y_m, z_m, cable)
        runtime.axes[f"GVL_IO.aAxis[{cable}]"].position = length_mm


MACHINE_ENABLE = "GVL_IO.bMachineEnable"  # AT %I*, FALSE until the cell's enable chain closes


def start_cell(runtime) -> None:
    """The cell at start-up as the mock simulates it: the platform rests on the park fixture
    at stop 1 (``place_platform_at_stop_1``) and the enable chain is closed
    (``GVL_IO.bMachineEnable`` = TRUE), so MAIN powers, references and engages the axes."""
    place_platform_at_stop_1(runtime)
    runtime.set(MACHINE_ENABLE, True)


def serve(config: ServeConfig, feed: TorqueFeed, dc_start_100ns: int, stop: threading.Event,
          announce: Callable[[str], None] = print) -> CycleSummary:
    """Run the mock PLC until the feed ends, ``config.cycles`` ran, or ``stop`` is set
    (then it serves the frozen memory ``config.linger_s`` longer, unless stopped).

    Binds the ADS server (and the OPC-UA server when configured), calls
    ``announce`` with the READY line once both serve, runs the task and
    closes both servers before returning. Raises ``BindError`` when an
    address cannot be bound (nothing is left listening then).
    """
    # The GIL hands over every 5 ms by default: far too coarse for a 10 ms
    # task sharing the process with server threads.
    sys.setswitchinterval(0.0005)
    runtime = load_runtime(config.project_dir, config.run_program, dc_start_100ns)
    lock = runtime.lock
    if config.run_program:
        start_cell(runtime)

    def dc_time(k: int) -> int:
        return dc_start_100ns + k * DC_TICKS_PER_CYCLE

    replay = Replay(runtime, feed, dc_time, run_program=config.run_program,
                    hold_at_stop=not config.toolpath)
    run_state = PlcRunState()
    task = PlcTask(replay, lock, speed=config.speed, run_state=run_state)
    catalog = DataTypeCatalog({name: layout for name, (layout, _groups)
                               in runtime.project.gvl_layouts.items()})
    # Notification time stamps, the PLC clock: while a cycle's samples are taken,
    # that cycle's DC time (the nDcTime its sample carries); between cycles, the next's.
    handler = PlcAdsHandler(SymbolTable(runtime, catalog=catalog), lock,
                            ams_net_id=config.ams_net_id, run_state=run_state,
                            clock=lambda: dc_time(task.cycles_done))
    task.after_cycle = handler.notifications.after_cycle
    try:
        ads = MockAdsServer(handler, config.ip, config.ads_port)
    except OSError as error:
        address = f"ADS {config.ip}:{config.ads_port}"
        raise BindError(address, error.strerror or str(error)) from None
    opcua = None
    try:
        ads.start()
        ready = (f"READY ads={config.ip}:{config.ads_port}"
                 f" ams={config.ams_net_id}:{AMS_PORT_PLC}")
        if config.opcua_endpoint:
            # Imported only when asked for: asyncua alone takes ~0.7 s to import.
            from plc_mock.opcua_server import MockOpcUaServer, nodes_from_memory

            objects, leaves = nodes_from_memory(runtime)
            opcua = MockOpcUaServer(config.opcua_endpoint, objects, leaves, runtime, lock)
            try:
                opcua.start()
            except OSError as error:
                raise BindError(f"OPC-UA {config.opcua_endpoint}",
                                error.strerror or str(error)) from None
            ready += f" opcua={config.opcua_endpoint} ns={opcua.namespace_index}"
        # Everything built so far (ST memory, OPC-UA address space) lives until
        # exit; freezing it keeps the garbage collector's full passes, which
        # stop every thread, from walking it (they took ~150 ms with OPC-UA).
        gc.collect()
        gc.freeze()
        announce(ready)
        summary = task.run(stop, config.cycles)
        stop.wait(config.linger_s)  # returns at once after a signal
        return summary
    finally:
        if opcua is not None:
            opcua.stop()
        ads.close()

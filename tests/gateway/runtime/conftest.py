"""Fixtures of the runtime tests: simulated torques, a short gust recording, free addresses,
the pipeline feeder and the inline fit executor.

Addresses 127.0.0.100..129 belong to these tests (one per mock PLC and
gateway); ports are asked from the OS.
"""

from __future__ import annotations

from concurrent.futures import Executor, Future
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from gateway.detector import params_for
from gateway.plc.stream import Gap, SampleBatch
from gateway.recordings import read_labels, read_recording
from gateway.runtime.pipeline import RobotPipeline
from tools import addresses
from tools.addresses import free_port
from tools.gateway_process import GatewayProcess, write_gateway_config
from tools.recordings import simulate

# 127.0.0.104 is test_run_command's own
_ADDRESSES = addresses.cycle(105, 129)


def next_address() -> str:
    """A loopback address of this suite (127.0.0.105..129), round robin."""
    return next(_ADDRESSES)


@dataclass(frozen=True)
class Simulated:
    path: Path
    time_s: np.ndarray
    torque: np.ndarray
    labels: list[tuple[float, float]]
    calibration_s: float


def _simulate(folder: Path, scenario: str, hours: float, seed: int) -> Simulated:
    path = simulate(folder / f"{scenario}.csv", scenario, hours, seed)
    rec = read_recording(path)
    return Simulated(path, rec.time_s, rec.torque, read_labels(path.with_suffix(".log")),
                     rec.calibration_s)


@pytest.fixture(scope="session")
def calm_torques(tmp_path_factory) -> Simulated:
    """80 s of the simulated robot at rest, no wind."""
    return _simulate(tmp_path_factory.mktemp("calm"), "calm", 80 / 3600, 3)


@pytest.fixture(scope="session")
def gust_recording(tmp_path_factory) -> Simulated:
    """gust-cycles compressed to 144 s: calm calibration, a gust at ~33-55 s, another at ~88 s."""
    return _simulate(tmp_path_factory.mktemp("gust"), "gust-cycles", 0.04, 7)


# --------------------------------------------------------------------------- pipelines
# Shared by test_pipeline.py and test_model_trust.py (``from .conftest import ...``).

PARAMS = params_for("adaptive", calibration_s=4.0)  # 400 samples: short tests
BATCH = 5  # samples per poll, as at 100 Hz every 50 ms


class Feeder:
    """Cuts torques into SampleBatches with rising nSeq and feeds a pipeline."""

    def __init__(self, pipeline: RobotPipeline) -> None:
        self.pipeline = pipeline
        self.seq = 0
        self.first = True
        self.outputs = []

    def feed(self, torque: np.ndarray, *, at_stop: bool = True, stop_id: int = 1,
             lost: int = 0, gaps: Gap = Gap.NONE, batch_size: int = BATCH):
        start = len(self.outputs)
        for i in range(0, len(torque), batch_size):
            part = torque[i:i + batch_size]
            self.seq += lost
            seq = np.arange(self.seq, self.seq + len(part), dtype=np.uint32)
            self.seq += len(part)
            batch_gaps = gaps | (Gap.START if self.first else Gap.NONE)
            batch = SampleBatch(seq=seq, dc_time=seq.astype(np.uint64) * 100_000,
                                torque_nm=part, at_stop=at_stop, stop_id=stop_id, lost=lost,
                                gaps=batch_gaps, read_monotonic_s=0.0)
            self.outputs.append(self.pipeline.handle([batch]))
            self.first, lost, gaps = False, 0, Gap.NONE
        return self.outputs[start:]


class InlineExecutor(Executor):
    """Runs each submitted fit at once, so a test knows exactly when it is done."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as error:  # handed to the pipeline, as a pool would
            future.set_exception(error)
        return future


# --------------------------------------------------------------------------- processes


def write_config(folder: Path, ip: str, *, models: Path | None = None, opcua_port: int,
                 metrics_port: int, extra_robot: str = "", extra: str = "") -> Path:
    """A gateway config for one robot on the mock PLC at ``ip`` (OPC-UA None, read-only,
    10 s calibration); ``extra_robot`` goes into its ``[[robots]]`` table, ``extra`` at
    the end."""
    return write_gateway_config(folder, plc_ip=ip, opcua_ip=ip, opcua_port=opcua_port,
                                metrics_port=metrics_port, calibration_s=10.0, models=models,
                                extra_robot=extra_robot, extra=extra)


@pytest.fixture(scope="session")
def gateway_config():
    """Factory: ``write_config(folder, ip, opcua_port=..., metrics_port=..., models=None)``."""
    return write_config


def _describe_changes(views: list[dict], keys: tuple[str, ...]) -> str:
    """One line per view (a dict with ``plc_s``) in which any of ``keys`` changed."""
    lines, last = [], None
    for view in views:
        key = tuple(view[k] for k in keys)
        if key != last:
            fields = " ".join(f"{k}={view[k]}" for k in view if k != "plc_s")
            lines.append(f"{view['plc_s']:7.2f} s {fields}")
            last = key
    return "\n".join(lines)


@pytest.fixture(scope="session")
def describe_changes():
    """``describe_changes(views, keys)``: the PLC views (dicts) where any of ``keys``
    changed, one line each (for failure messages)."""
    return _describe_changes


@pytest.fixture(scope="session")
def addresses():
    """``next_address()`` and ``free_port(ip)`` of this suite."""
    return next_address, free_port


@pytest.fixture(scope="module")
def start_gateway():
    """Factory: ``start(*run_args)`` -> GatewayProcess; all are stopped at the module's end."""
    started: list[GatewayProcess] = []

    def start(*args: str) -> GatewayProcess:
        process = GatewayProcess(*args)
        started.append(process)
        return process

    yield start
    for process in started:
        process.terminate()

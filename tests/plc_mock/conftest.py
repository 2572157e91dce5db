"""Fixtures for the mock PLC's tests (all named ``mock_plc_*``)."""

from __future__ import annotations

import datetime as dt
import random
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pyads
import pytest

from gateway.recordings import write_recording
from plc_mock.process import MockProcess, MockStartError, start_mock
from tools import addresses

START = dt.datetime(2025, 3, 14, 8, 0, 0)


@dataclass(frozen=True)
class MockRecording:
    path: Path
    torque: np.ndarray  # (n, 4) exactly as written (4 decimals)
    start: dt.datetime


def _write(folder: Path, name: str, rows: int, seed: int) -> MockRecording:
    rng = np.random.default_rng(seed)
    torque = np.round(rng.normal([0.70, 0.50, 0.68, 0.56], 0.02, size=(rows, 4)), 4)
    path = folder / name
    write_recording(path, np.arange(rows) * 0.01, torque, calibration_s=1.0, start_datetime=START)
    return MockRecording(path, torque, START)


@pytest.fixture
def mock_plc_recording(tmp_path: Path) -> Callable[..., MockRecording]:
    """Factory: ``make(rows, seed=0, name="rec.csv")`` writes a recording of random torques."""

    def make(rows: int, seed: int = 0, name: str = "rec.csv") -> MockRecording:
        return _write(tmp_path, name, rows, seed)

    return make


def _free_ips(count: int) -> list[str]:
    # 127.0.0.200..250, random so that engineers' test runs do not collide
    return random.sample(addresses.share(200, 250), count)


@pytest.fixture
def mock_plc_start() -> Iterator[Callable[..., MockProcess]]:
    """Factory: ``start(args, ip=None)`` runs a mock on a free 127.0.0.x; all stopped at the end.

    Without ``ip`` it retries other addresses when the chosen one is taken;
    ``{ip}`` in an argument is replaced by the address chosen.
    """
    started: list[MockProcess] = []

    def start(args: Sequence[str], ip: str | None = None, timeout_s: float = 60.0) -> MockProcess:
        candidates = [ip] if ip else _free_ips(4)
        for attempt, address in enumerate(candidates):
            try:
                mock = start_mock([a.replace("{ip}", address) for a in args] + ["--ip", address],
                                  timeout_s=timeout_s)
            except MockStartError as error:
                if "cannot serve" in str(error) and attempt + 1 < len(candidates):
                    continue
                raise
            started.append(mock)
            return mock
        raise AssertionError("unreachable")

    yield start
    for mock in started:
        mock.stop()


@pytest.fixture
def mock_plc_connect() -> Iterator[Callable[[MockProcess], pyads.Connection]]:
    """Factory: an open pyads Connection to a running mock (closed at the end)."""
    connections: list[pyads.Connection] = []

    def connect(mock: MockProcess) -> pyads.Connection:
        connection = pyads.Connection(mock.ams_net_id, mock.ams_port, mock.ip)
        connection.open()
        connections.append(connection)
        return connection

    yield connect
    for connection in connections:
        connection.close()


# Far below one EL7211 count (0.36 mN·m) and above a REAL's rounding of the scaling.
TORQUE_ATOL_NM = 1e-6


@pytest.fixture
def mock_plc_as_reported() -> Callable[[pyads.Connection, np.ndarray], np.ndarray]:
    """Factory: the torques the ring must hold for ``torque`` (n, 4) N·m: each one sent as the
    EL7211 INT (1/1000 of rated current) and scaled back, with the motor data read from the
    mock over ADS. Checks on the way that no torque moved by more than half a count."""
    from plc_mock.replay import TorqueScale

    def as_reported(plc: pyads.Connection, torque: np.ndarray) -> np.ndarray:
        scale = TorqueScale(plc.read_by_name("GVL_IO.fMotorRatedCurrent", pyads.PLCTYPE_REAL),
                            plc.read_by_name("GVL_IO.fMotorTorqueConstant", pyads.PLCTYPE_REAL))
        reported = np.float32([[scale.newton_metres(scale.counts(v)) for v in row]
                               for row in np.asarray(torque, dtype=float)])
        assert np.all(np.abs(reported - torque) <= scale.nm_per_count / 2 + TORQUE_ATOL_NM)
        return reported

    return as_reported

"""Fixtures of the fault-matrix and soak tests: a calm recording, loopback addresses.

Helpers live in the shared harness ``tools/`` (gateway process, PLC watcher, fault
proxy). Addresses 127.0.0.140..165 belong to these tests (one per mock PLC, proxy and gateway).
"""

from __future__ import annotations

from pathlib import Path

import pytest

from tools import addresses
from tools.recordings import calm_recording

_ADDRESSES = addresses.cycle(140, 165)


@pytest.fixture(scope="session")
def next_ip():
    """``next_ip()``: a loopback address of this suite (127.0.0.140..165), round robin."""
    return lambda: next(_ADDRESSES)


@pytest.fixture(scope="session")
def calm(tmp_path_factory) -> Path:
    """Five minutes of the simulated robot at rest (replayed with --loop)."""
    return calm_recording(tmp_path_factory.mktemp("calm"), 300)

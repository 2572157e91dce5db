"""Loopback addresses of the test suites, shared out between pytest-xdist workers; free ports.

Each suite owns a range of 127.0.0.x (named in its conftest). With
``pytest -n N`` the suites run side by side, so worker k of N gets every N-th
address of a range: two workers never start servers on the same address.
Without xdist the one process gets the whole range.
"""

from __future__ import annotations

import itertools
import os
import socket
from collections.abc import Iterator

__all__ = ["share", "cycle", "free_port"]


def _worker() -> tuple[int, int]:
    """(index, count) of this pytest-xdist worker; (0, 1) without xdist."""
    name = os.environ.get("PYTEST_XDIST_WORKER", "gw0")
    return int(name.removeprefix("gw")), int(os.environ.get("PYTEST_XDIST_WORKER_COUNT", "1"))


def share(first: int, last: int) -> list[str]:
    """This worker's addresses of 127.0.0.first..last."""
    index, count = _worker()
    mine = [f"127.0.0.{x}" for x in range(first, last + 1)][index::count]
    if not mine:
        raise RuntimeError(f"127.0.0.{first}..{last} has no address for worker {index} of {count}")
    return mine


def cycle(first: int, last: int) -> Iterator[str]:
    """This worker's addresses of 127.0.0.first..last, round robin."""
    return itertools.cycle(share(first, last))


def free_port(ip: str = "127.0.0.1") -> int:
    """A TCP port of ``ip`` that the OS says is free now (it may be taken before use)."""
    with socket.socket() as probe:
        probe.bind((ip, 0))
        return probe.getsockname()[1]

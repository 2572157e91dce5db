"""CPU time and resident memory of a running process, from ``/proc`` (Linux)."""

from __future__ import annotations

import os
import time
from pathlib import Path

__all__ = ["child_pids", "cpu_s", "rss_kib"]

_CLOCK_TICKS_S = os.sysconf("SC_CLK_TCK")


def child_pids(pid: int) -> list[int]:
    """The live children of every thread of ``pid`` (none once ``pid`` has ended)."""
    pids: list[int] = []
    try:
        tasks = list(Path(f"/proc/{pid}/task").iterdir())
    except OSError:
        return pids
    for task in tasks:
        try:
            pids.extend(int(p) for p in (task / "children").read_text().split())
        except OSError:  # the thread ended meanwhile
            pass
    return pids


def cpu_s(pid: int, *, with_children: bool = False) -> float:
    """utime + stime of ``pid`` in seconds (its own threads); ``with_children``: plus those
    of its live children (a child that already ended is not counted)."""
    pids = [pid, *(child_pids(pid) if with_children else ())]
    total = 0.0
    for one in pids:
        try:
            stat = Path(f"/proc/{one}/stat").read_text()
        except OSError:
            if one == pid:
                raise
            continue
        fields = stat.rsplit(")", 1)[1].split()  # after "pid (comm)"
        total += (int(fields[11]) + int(fields[12])) / _CLOCK_TICKS_S
    return total


def rss_kib(pid: int) -> int:
    """Resident set size of ``pid`` in KiB."""
    with open(f"/proc/{pid}/status", encoding="ascii") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    raise ProcessLookupError(pid)


def cpu_share_pct(pid: int, warm_up_s: float, window_s: float) -> float:
    """Sleep through ``warm_up_s``, then return the CPU share (% of one core) of ``pid``
    and its children over the next ``window_s`` of wall time."""
    time.sleep(warm_up_s)
    cpu0, wall0 = cpu_s(pid, with_children=True), time.monotonic()
    time.sleep(window_s)
    return 100.0 * (cpu_s(pid, with_children=True) - cpu0) / (time.monotonic() - wall0)

"""Figures parsed from the gateway's log (``key=value`` lines, docs/RUNTIME.md)."""

from __future__ import annotations

import re

__all__ = ["verdict_change_ms"]

_WRITTEN_AFTER = re.compile(r"event=verdict .*written_after_ms=([0-9.]+)")


def verdict_change_ms(log: str, from_line: int = 0) -> list[float]:
    """Every verdict change the gateway logged from line ``from_line`` on:
    ``written_after_ms``, the age of the sample that changed the verdict when its ADS
    write returned (the gateway's own estimate, docs/RUNTIME.md)."""
    return [float(m[1]) for line in log.splitlines()[from_line:]
            if (m := _WRITTEN_AFTER.search(line))]

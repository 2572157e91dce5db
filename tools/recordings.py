"""Simulated recordings for the tests and benchmarks (``cdpr-plc-mock simulate``)."""

from __future__ import annotations

import re
import subprocess
import sys
from pathlib import Path

__all__ = ["calm_recording", "simulate"]


def simulate(path: Path, scenario: str, hours: float, seed: int) -> Path:
    """``cdpr-plc-mock simulate`` of ``scenario`` into ``path`` (its labels beside it)."""
    subprocess.run([sys.executable, "-m", "plc_mock", "simulate", "--scenario", scenario,
                    "--hours", str(hours), "--seed", str(seed), "--out", str(path)],
                   check=True, capture_output=True, timeout=120)
    return path


def calm_recording(folder: Path, seconds: float, *, seed: int = 3,
                   replace_rows: dict[int, tuple[float, float, float, float]] | None = None
                   ) -> Path:
    """A calm recording of ``seconds``; ``replace_rows`` {row: torques} overwrites some rows."""
    path = simulate(folder / f"calm-{seed}-{int(seconds)}.csv", "calm", seconds / 3600, seed)
    if replace_rows:
        # Edit the text itself: the writer refuses values it cannot print exactly (1e39).
        lines = path.read_text(encoding="utf-8").splitlines(keepends=True)
        for index, line in enumerate(lines):
            match = re.match(r"#(\d+),", line)
            if match and int(match[1]) in replace_rows:
                values = ", ".join(repr(float(v)) for v in replace_rows[int(match[1])])
                lines[index] = re.sub(r"Data: \([^)]*\)", f"Data: ({values})", line)
        path = folder / f"bad-{seed}-{int(seconds)}.csv"
        path.write_text("".join(lines), encoding="utf-8")
    return path

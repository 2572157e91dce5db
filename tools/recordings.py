"""Simulated recordings for the tests and benchmarks (``cdpr-plc-mock simulate``)."""

from __future__ import annotations

import re
import shutil
from pathlib import Path

import numpy as np

__all__ = ["calm_recording", "simulate", "switching_recording"]


#: (scenario, hours, seed) -> the recording this process simulated first for them.
_SIMULATED: dict[tuple[str, float, int], Path] = {}


def simulate(path: Path, scenario: str, hours: float, seed: int) -> Path:
    """``cdpr-plc-mock simulate`` of ``scenario`` into ``path`` (its labels beside it).

    The command runs in this process (a new interpreter would spend seconds of CPU
    importing scipy), and a recording simulated before with the same arguments is
    copied: the simulator is deterministic for a seed."""
    from click.testing import CliRunner

    from plc_mock.cli import main

    key = (scenario, float(hours), seed)
    earlier = _SIMULATED.get(key)
    if earlier is not None and earlier.is_file() and earlier.with_suffix(".log").is_file():
        shutil.copyfile(earlier, path)
        shutil.copyfile(earlier.with_suffix(".log"), path.with_suffix(".log"))
        return path
    result = CliRunner().invoke(main, ["simulate", "--scenario", scenario, "--hours", str(hours),
                                       "--seed", str(seed), "--out", str(path)])
    if result.exit_code != 0:
        raise RuntimeError(f"cdpr-plc-mock simulate {scenario} failed ({result.exit_code}):\n"
                           f"{result.output}") from result.exception
    _SIMULATED[key] = path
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


#: The benchmarks' tension shift: +-0.02 N·m on the motors of one diagonal.
TENSION_SHIFT_NM = np.array([0.02, 0.0, -0.02, 0.0])


def switching_recording(folder: Path, duration_s: float, *, switch_from_s: float,
                        switch_period_s: float, shift_nm: np.ndarray = TENSION_SHIFT_NM,
                        seed: int = 11) -> Path:
    """The robot at rest (``calm``, 10 s calibration) with, from ``switch_from_s`` on, a
    tension shift ``shift_nm`` switched on and off every ``switch_period_s / 2``: every
    switch flips the verdict of a detector that does not follow it."""
    from gateway.recordings import read_recording, write_recording

    rec = read_recording(simulate(folder / "calm.csv", "calm", duration_s / 3600, seed))
    torque, t = rec.torque.copy(), rec.time_s
    on = (t >= switch_from_s) & (((t - switch_from_s) // (switch_period_s / 2)) % 2 == 0)
    torque[on] += shift_nm
    path = folder / "switching.csv"
    write_recording(path, t, torque, calibration_s=10.0)
    return path

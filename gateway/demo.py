"""``cdpr-gateway demo``: the end-to-end demonstration behind ``make demo``.

The demo never imports ``plc_mock``: it starts the mock PLC's command line as
a separate process, as a user would.
"""

from __future__ import annotations

import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import click

DEMO_SCENARIO = "gust-cycles"
DEMO_HOURS = 0.5
DEMO_SEED = 7


def _mock_command() -> list[str]:
    exe = shutil.which("cdpr-plc-mock", path=str(Path(sys.executable).parent))
    return [exe] if exe else [sys.executable, "-m", "plc_mock"]


@click.command("demo")
@click.option("--out-dir", type=click.Path(file_okay=False, path_type=Path), default=None,
              help="Where to keep the demo's files (default: a temporary folder).")
def demo_command(out_dir: Path | None) -> None:
    """Simulate a gust scenario on the mock PLC and report on it."""
    from gateway.recordings import read_labels, read_recording

    work = out_dir or Path(tempfile.mkdtemp(prefix="cdpr-demo-"))
    work.mkdir(parents=True, exist_ok=True)
    recording = work / f"{DEMO_SCENARIO}.csv"
    click.echo(f"Simulating scenario {DEMO_SCENARIO!r} ({DEMO_HOURS} h, seed {DEMO_SEED}) ...")
    subprocess.run(
        [*_mock_command(), "simulate", "--scenario", DEMO_SCENARIO, "--out", str(recording),
         "--hours", str(DEMO_HOURS), "--seed", str(DEMO_SEED)],
        check=True,
    )
    rec = read_recording(recording)
    labels = read_labels(recording.with_suffix(".log"))
    click.echo(f"Recording {recording}: {len(rec.time_s)} samples, {rec.duration_s:.0f} s, "
               f"calibration {rec.calibration_s:.0f} s")
    mean = rec.torque.mean(axis=0)
    click.echo("Mean torque per motor [N·m]: " + ", ".join(f"{m:.4f}" for m in mean))
    click.echo(f"True anomalies (fan on): {len(labels)}")
    for start_s, end_s in labels:
        click.echo(f"  {start_s:8.1f} s - {end_s:8.1f} s")

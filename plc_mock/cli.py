"""Command line of the mock CX5130: ``cdpr-plc-mock``."""

from __future__ import annotations

import datetime as dt
import math
import os
from pathlib import Path

import click

# Clock time written as starttimeE of sample 0 by `simulate` (fixed: outputs are reproducible).
_SIMULATED_START = dt.datetime(2025, 3, 14, 8, 0, 0)


@click.group(context_settings={"help_option_names": ["-h", "--help"]})
@click.version_option(package_name="cdpr-gateway")
def main() -> None:
    """Mock Beckhoff CX5130 for the cdpr-gateway: torque simulator, recording
    replay, real ADS and OPC-UA servers on loopback."""


@main.command()
@click.option("--scenario", "scenario_name", required=True, metavar="NAME",
              help="Preset name (paper-01 ... paper-14, calm, gust-cycles, drift-only).")
@click.option("--out", "out_path", required=True, metavar="PATH.csv",
              type=click.Path(dir_okay=False, path_type=Path),
              help="Recording to write; the true anomaly intervals go to PATH.log.")
@click.option("--hours", type=float, default=None,
              help="Duration in hours (default: the preset's own; see docs/SIMULATOR.md).")
@click.option("--seed", type=int, default=0, show_default=True, help="Random seed.")
def simulate(scenario_name: str, out_path: Path, hours: float | None, seed: int) -> None:
    """Simulate a recording of the CDPR at rest under a fan schedule."""
    import time

    from gateway.recordings import write_labels, write_recording
    from plc_mock.scenarios import UnknownScenarioError, get_scenario
    from plc_mock.simulator import simulate as simulate_recording

    try:
        scenario = get_scenario(scenario_name)
    except UnknownScenarioError as error:
        raise click.BadParameter(str(error), param_hint="--scenario") from None
    if hours is not None and not (hours > 0 and math.isfinite(hours)):
        raise click.BadParameter(f"must be a positive number of hours, got {hours}",
                                 param_hint="--hours")
    labels_path = out_path.with_suffix(".log")
    if labels_path == out_path:
        raise click.BadParameter(f"{out_path} would be overwritten by its own label log; "
                                 "give the recording another suffix (e.g. .csv)",
                                 param_hint="--out")
    folder = out_path.parent if str(out_path.parent) else Path(".")
    if not folder.is_dir() or not os.access(folder, os.W_OK):
        raise click.BadParameter(f"cannot write {out_path}: folder {folder} does not exist "
                                 "or is not writable", param_hint="--out")
    started = time.perf_counter()
    try:
        recording = simulate_recording(scenario, seed=seed, hours=hours)
    except ValueError as error:
        raise click.BadParameter(str(error), param_hint="--hours") from None
    try:
        write_recording(out_path, recording.time_s, recording.torque_nm, recording.calibration_s,
                        duration_s=recording.duration_s, start_datetime=_SIMULATED_START,
                        position=recording.position_mm, velocity=recording.velocity_mm_s)
        write_labels(labels_path, recording.labels)
    except OSError as error:
        raise click.ClickException(f"cannot write {error.filename or out_path}: "
                                   f"{error.strerror or error}") from None
    click.echo(f"{out_path}: {scenario.name} seed {seed}, {recording.duration_s / 3600:.3g} h, "
               f"{len(recording.time_s)} samples, {len(recording.labels)} anomalies "
               f"-> {labels_path} ({time.perf_counter() - started:.1f} s)")

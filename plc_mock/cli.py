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
@click.option("--family", default="baseline", show_default=True, metavar="NAME",
              help="Robustness family of effects to switch on (ar1-0.98, pink, stick-slip, "
                   "...; docs/SIMULATOR.md, \"Families\").")
def simulate(scenario_name: str, out_path: Path, hours: float | None, seed: int,
             family: str) -> None:
    """Simulate a recording of the CDPR at rest under a fan schedule."""
    import dataclasses
    import time

    from plc_mock.scenarios import UnknownScenarioError, get_scenario
    from plc_mock.simulator import UnknownFamilyError, family_parameters

    try:
        scenario = get_scenario(scenario_name)
    except UnknownScenarioError as error:
        raise click.BadParameter(str(error), param_hint="--scenario") from None
    try:
        scenario = dataclasses.replace(
            scenario, parameters=family_parameters(family, scenario.parameters))
    except UnknownFamilyError as error:
        raise click.BadParameter(str(error), param_hint="--family") from None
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
    from gateway.recordings import write_labels, write_recording
    from plc_mock.simulator import simulate as simulate_recording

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
    shown = scenario.name if family == "baseline" else f"{scenario.name} family {family}"
    click.echo(f"{out_path}: {shown} seed {seed}, {recording.duration_s / 3600:.3g} h, "
               f"{len(recording.time_s)} samples, {len(recording.labels)} anomalies "
               f"-> {labels_path} ({time.perf_counter() - started:.1f} s)")


@main.command()
@click.option("--recording", "recording_path", metavar="REC.csv",
              type=click.Path(path_type=Path), help="Recording to replay (docs/INTERFACES.md §1).")
@click.option("--scenario", "scenario_name", metavar="NAME",
              help="Simulate this preset on the fly instead (see `simulate`).")
@click.option("--speed", type=float, default=1.0, show_default=True,
              help="Cycles run X times faster than real time (sim time: 10 ms per cycle).")
@click.option("--ip", default="127.0.0.1", show_default=True,
              help="Address the ADS (and OPC-UA) server binds, one per mock: 127.0.0.x.")
@click.option("--ads-port", type=int, default=48898, show_default=True,
              help="AMS/TCP port of the ADS server.")
@click.option("--ams-net-id", default=None, metavar="A.B.C.D.E.F",
              help="AMS Net ID of the mock PLC (default: <ip>.1.1).")
@click.option("--opcua-endpoint", default=None, metavar="URL",
              help="Serve OPC-UA at this endpoint, e.g. opc.tcp://127.0.0.1:4841 (default: off).")
@click.option("--no-program", is_flag=True,
              help="Do not run the ST program; only fill the ring buffer (and bAtStop, nStopId).")
@click.option("--toolpath", is_flag=True,
              help="Let the ST toolpath travel its stops 1..4 (each move gated by"
                   " FB_AnomalyGate) instead of resting at stop 1.")
@click.option("--project", "project_dir", default=None, metavar="DIR",
              type=click.Path(file_okay=False, path_type=Path),
              help="PLC project (a folder holding one .plcproj) whose ST the mock runs, e.g."
                   " a copy with your own GVL_Config tuning (default: this project's"
                   " twincat_st/).")
@click.option("--loop", is_flag=True, help="Start the source over at its end (nSeq keeps rising).")
@click.option("--seed", type=int, default=0, show_default=True, help="Seed of --scenario.")
@click.option("--hours", type=float, default=None,
              help="Duration of --scenario in hours (default: the preset's own).")
@click.option("--cycles", type=click.IntRange(min=1), default=None,
              help="Stop after this many cycles (benchmarks).")
@click.option("--linger", "linger_s", type=click.FloatRange(min=0), default=1.0,
              show_default=True, help="Seconds to keep serving after the last sample.")
def serve(recording_path: Path | None, scenario_name: str | None, speed: float, ip: str,
          ads_port: int, ams_net_id: str | None, opcua_endpoint: str | None, no_program: bool,
          toolpath: bool, project_dir: Path | None, loop: bool, seed: int, hours: float | None,
          cycles: int | None, linger_s: float) -> None:
    """Serve a mock CX5130 (ADS, optionally OPC-UA) replaying a recording or a scenario
    at 100 samples/s. Prints a READY line when serving and a summary on exit."""
    import ipaddress
    import signal
    import sys
    import threading

    from plc_mock.plc import DEFAULT_PROJECT_DIR, BindError, ServeConfig
    from plc_mock.plc import serve as serve_mock
    from plc_mock.replay import TorqueFeed, TorqueSourceError, chunks_of_scenario
    from plc_mock.st import StError
    from plc_mock.task import dc_time_100ns

    if (recording_path is None) == (scenario_name is None):
        raise click.UsageError("give exactly one of --recording REC.csv or --scenario NAME")
    if toolpath and no_program:
        raise click.UsageError("--toolpath needs the ST program; drop --no-program")
    if not (speed > 0 and math.isfinite(speed)):
        raise click.ClickException(f"--speed must be a positive number, got {speed}")
    try:
        ipaddress.IPv4Address(ip)
    except ValueError:
        raise click.ClickException(f"--ip {ip!r} is not an IPv4 address (use 127.0.0.x)") from None
    if not 0 < ads_port < 65536:
        raise click.ClickException(f"--ads-port must be 1..65535, got {ads_port}")
    ams_net_id = ams_net_id or f"{ip}.1.1"
    parts = ams_net_id.split(".")
    if len(parts) != 6 or not all(p.isdigit() and int(p) < 256 for p in parts):
        raise click.ClickException(f"--ams-net-id {ams_net_id!r} is not six numbers 0..255 "
                                   "(A.B.C.D.E.F)")
    if opcua_endpoint is not None and not opcua_endpoint.startswith("opc.tcp://"):
        raise click.ClickException(f"--opcua-endpoint {opcua_endpoint!r} must start with "
                                   "opc.tcp://")
    if project_dir is not None and not project_dir.is_dir():
        raise click.ClickException(f"--project {project_dir}: no such folder")
    started_at = dt.datetime.now(dt.UTC)
    if recording_path is not None:
        from gateway.recordings import RecordingError, read_recording

        if not recording_path.is_file():
            raise click.ClickException(f"recording {recording_path} not found")
        try:
            recording = read_recording(recording_path)
        except (RecordingError, OSError, ValueError) as error:
            raise click.ClickException(f"cannot read recording {recording_path}: {error}") from None
        feed = TorqueFeed.from_array(recording.torque, loop=loop)
        started_at = recording.start_datetime or started_at
    else:
        from plc_mock.scenarios import UnknownScenarioError

        assert scenario_name is not None  # exactly one of the two sources (checked above)
        try:
            feed = TorqueFeed(chunks_of_scenario(scenario_name, seed, hours), loop=loop)
        except UnknownScenarioError as error:
            raise click.ClickException(str(error).strip("'\"")) from None
        except ValueError as error:
            raise click.ClickException(f"--hours: {error}") from None
        started_at = _SIMULATED_START
    config = ServeConfig(ip=ip, ads_port=ads_port, ams_net_id=ams_net_id,
                         opcua_endpoint=opcua_endpoint, speed=speed,
                         run_program=not no_program, toolpath=toolpath, cycles=cycles,
                         linger_s=linger_s, project_dir=project_dir or DEFAULT_PROJECT_DIR)
    stop = threading.Event()
    for signal_number in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signal_number, lambda *_: stop.set())
    try:
        summary = serve_mock(config, feed, dc_time_100ns(started_at), stop,
                             announce=lambda line: click.echo(line))
    except BindError as error:
        raise click.ClickException(str(error)) from None
    except StError as error:  # the ST sources do not load, or a cycle failed in ST code
        raise click.ClickException(f"ST program: {error}") from None
    except TorqueSourceError as error:
        raise click.ClickException(str(error)) from None
    click.echo(f"SUMMARY {summary.text()}")
    # Both servers are closed and the port is free; skip interpreter teardown,
    # which takes most of a second here (measured 0.7-1.1 s) and would make
    # SIGTERM -> exit slower than the promised 1 s.
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(0)


@main.command("test")
@click.option("--project", "project_dir", default=None, metavar="DIR",
              type=click.Path(path_type=Path),
              help="PLC project to test: a folder holding one .plcproj, or the .plcproj"
                   " (default: this project's twincat_st/).")
@click.option("--program", default="PRG_TEST", show_default=True, metavar="NAME",
              help="The PROGRAM that instantiates the suites and calls TcUnit.RUN().")
@click.option("--max-cycles", type=click.IntRange(min=1), default=10_000, show_default=True,
              help="Stop after this many 10 ms cycles; unfinished tests fail.")
def test_project(project_dir: Path | None, program: str, max_cycles: int) -> None:
    """Compile the PLC project as the mock does and run every TcUnit suite.

    Prints each failed test and a last line `N passed, N failed`. Exit status:
    0 all passed, 1 a test failed, 2 the project was refused (file:line: reason)."""
    import sys

    from plc_mock.plc import DEFAULT_PROJECT_DIR
    from plc_mock.st import StError, load_project
    from plc_mock.st.testrun import run_all_tests

    try:
        project = load_project(project_dir or DEFAULT_PROJECT_DIR)
        outcomes = run_all_tests(project, program, max_cycles)
    except StError as error:  # refused at load, or a cycle failed in ST code
        click.echo(f"error: {error}", err=True)
        sys.exit(2)
    except KeyError as error:
        click.echo(f"error: {error.args[0]}", err=True)
        sys.exit(2)
    failed = [o for o in outcomes if not o.passed]
    for outcome in failed:
        click.echo(f"FAIL {outcome.suite}.{outcome.name}")
        for reason in outcome.failures:
            click.echo(f"    {reason}")
    click.echo(f"{len(outcomes) - len(failed)} passed, {len(failed)} failed")
    sys.exit(1 if failed or not outcomes else 0)

"""``cdpr-gateway evaluate``: run detector methods over a recording and score them.

This module owns the offline evaluation: :func:`evaluate_recording` (used by
the CLI, the benchmarks and ``studies/results_table.py``), the JSON
document of docs/INTERFACES.md section 2, the stdout table and the ``--plot``
figure. The numerics are :mod:`gateway.detector`, the scoring
:mod:`gateway.scoring`, the file reading :mod:`gateway.recordings`.
"""

from __future__ import annotations

import json
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import click
import numpy as np

if TYPE_CHECKING:  # imported where they are used, so --help stays fast
    from gateway.detector.params import ParamValue
    from gateway.scoring import Score

__all__ = ["MethodResult", "evaluate_recording", "evaluation_json", "evaluate_command"]

#: Samples per step when a progress bar is shown (10 min of signal).
_PROGRESS_STEP = 60_000


@dataclass(frozen=True, eq=False)
class MethodResult:
    """One method's run over one recording."""

    method: str
    anomaly: np.ndarray  # bool, one per sample
    relative_distance: np.ndarray  # float, one per sample (NaN while calibrating)
    refit_indices: tuple[int, ...]  # samples whose verdict triggered a model update
    wall_s: float  # detector + scoring time
    score: Score | None  # None without labels
    intervals: tuple[tuple[float, float], ...]  # closed flagged intervals, s
    fault: str | None  # calibration error, if any


def evaluate_recording(
    time_s: np.ndarray,
    torque: np.ndarray,
    calibration_s: float,
    labels: Sequence[tuple[float, float]] | None,
    methods: Sequence[str],
    overrides: dict[str, ParamValue] | None = None,
    progress: Callable[[int], None] | None = None,
) -> list[MethodResult]:
    """Run each of ``methods`` over ``torque`` and score it against ``labels``.

    ``overrides`` are detector parameters (``--set``); ``calibration_s``
    defaults to the recording's. ``progress(n)`` is called with the number
    of samples done after each step (then the batch is fed in steps, which
    gives the same verdicts as one call). Raises ValueError for a bad
    parameter or a calibration longer than the records.
    """
    from gateway.detector import Detector, params_for
    from gateway.scoring import flag_intervals, score_flags

    overrides = dict(overrides or {})
    overrides.setdefault("calibration_s", calibration_s)
    recorded_s = float(time_s[-1] - time_s[0]) if time_s.shape[0] else 0.0
    if float(overrides["calibration_s"]) > recorded_s:
        raise ValueError(f"calibration_s={overrides['calibration_s']} s is longer than the "
                         f"recording's records ({recorded_s:.2f} s): nothing would be judged")
    results = []
    for method in methods:
        params = params_for(method, **overrides)
        started = time.perf_counter()
        detector = Detector(params, motor_contribution=False)
        if progress is None:
            verdicts = detector.process(torque)
        else:
            parts = []
            for start in range(0, torque.shape[0], _PROGRESS_STEP):
                parts.append(detector.process(torque[start : start + _PROGRESS_STEP]))
                progress(parts[-1].shape[0])
            verdicts = np.concatenate(parts) if parts else detector.process(torque[:0])
        anomaly = verdicts["anomaly"]
        score = None
        if labels is not None:
            score = score_flags(time_s, anomaly, labels, params.calibration_s)
        intervals = tuple(flag_intervals(time_s, anomaly))
        wall_s = time.perf_counter() - started
        results.append(
            MethodResult(
                method=method,
                anomaly=anomaly,
                relative_distance=verdicts["relative_distance"],
                refit_indices=tuple(i for i, _ in detector.refit_log_),
                wall_s=wall_s,
                score=score,
                intervals=intervals,
                fault=str(detector.fault_) if detector.fault_ is not None else None,
            )
        )
    return results


def evaluation_json(recording_path: str, samples: int, duration_s: float,
                    calibration_s: float, results: Sequence[MethodResult]) -> dict:
    """The ``--json`` document (docs/INTERFACES.md section 2)."""
    methods = {}
    for result in results:
        entry: dict[str, object] = {}
        if result.score is not None:
            scored = result.score.as_dict()
            for key in ("tp_pct", "tn_pct", "event_recall_pct", "false_alarms_per_hour"):
                entry[key] = scored[key]
        entry["refits"] = len(result.refit_indices)
        entry["wall_s"] = round(result.wall_s, 4)
        entry["anomaly_intervals"] = [[a, b] for a, b in result.intervals]
        if result.score is not None:
            entry["events"] = result.score.as_dict()["events"]
        methods[result.method] = entry
    return {
        "recording": recording_path,
        "samples": samples,
        "duration_s": duration_s,
        "calibration_s": calibration_s,
        "methods": methods,
    }


def _fmt(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def table(results: Sequence[MethodResult]) -> str:
    """Readable per-method summary."""
    header = ("method", "TP %", "TN %", "events", "max latency s", "false alarms/h", "refits",
              "wall s")
    rows = [header]
    for r in results:
        s = r.score
        if s is None:
            events = latency = "-"
            tp = tn = fa = "-"
        else:
            detected = [e for e in s.events if e.detected]
            events = f"{len(detected)}/{len(s.events)}"
            latency = _fmt(max((e.latency_s for e in detected if e.latency_s is not None),
                               default=None), 2)
            tp, tn, fa = _fmt(s.tp_pct, 2), _fmt(s.tn_pct, 2), _fmt(s.false_alarms_per_hour, 2)
        rows.append((r.method, tp, tn, events, latency, fa, str(len(r.refit_indices)),
                     f"{r.wall_s:.3f}"))
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = []
    for n, row in enumerate(rows):
        cells = [row[0].ljust(widths[0])] + [c.rjust(w) for c, w in zip(row[1:], widths[1:],
                                                                          strict=True)]
        lines.append("  ".join(cells))
        if n == 0:
            lines.append("  ".join("-" * w for w in widths))
    return "\n".join(lines)


def plot(path: Path, title: str, time_s: np.ndarray, labels: Sequence[tuple[float, float]] | None,
         results: Sequence[MethodResult]) -> None:
    """PNG like the paper's figures: moving-average relative distance over
    hours (log scale), the threshold, refit marks (red triangles), true
    anomaly bands (yellow) and flagged intervals (red strip)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hours = time_s / 3600.0
    fig, axes = plt.subplots(len(results), 1, figsize=(11, 2.6 * len(results)), sharex=True,
                             squeeze=False)
    for ax, r in zip(axes[:, 0], results, strict=True):
        values = r.relative_distance
        step = max(1, values.size // 4000)
        n = values.size // step * step
        with warnings.catch_warnings():  # all-NaN bins while calibrating
            warnings.simplefilter("ignore", RuntimeWarning)
            peaks = np.nanmax(values[:n].reshape(-1, step), axis=1) if n else values[:0]
        ax.plot(hours[:n:step], np.clip(peaks, 1e-2, None), lw=0.6, color="tab:blue",
                label="moving-average distance / threshold")
        ax.axhline(1.0, color="black", lw=0.8, ls="--", label="threshold")
        for a, b in labels or ():
            ax.axvspan(a / 3600.0, b / 3600.0, color="gold", alpha=0.35, lw=0)
        for a, b in r.intervals:
            ax.axvspan(a / 3600.0, b / 3600.0, ymin=0.0, ymax=0.04, color="red", lw=0)
        if r.refit_indices:
            marks = hours[np.asarray(r.refit_indices)]
            ax.plot(marks, np.full(marks.size, 0.95), "v", color="red", ms=4,
                    transform=ax.get_xaxis_transform(), label="model update")
        ax.set_yscale("log")
        ax.set_ylabel("relative distance")
        summary = r.method
        if r.score is not None and r.score.tp_pct is not None and r.score.tn_pct is not None:
            summary += f"  TP {r.score.tp_pct:.1f} %  TN {r.score.tn_pct:.1f} %"
        ax.set_title(summary, fontsize=9, loc="left")
    axes[0, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("time [h]   (yellow: true anomaly, red strip: flagged)")
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


class _Assignment(click.ParamType):
    name = "NAME=VALUE"

    def convert(self, value, param, ctx):
        from gateway.detector import parse_assignment

        try:
            return parse_assignment(value)
        except ValueError as error:
            self.fail(str(error), param, ctx)


class _EvaluateCommand(click.Command):
    """Lists the detector parameters in --help, imported only when shown
    (the detector's imports are too heavy for every CLI start)."""

    def format_epilog(self, ctx: click.Context, formatter: click.HelpFormatter) -> None:
        from gateway.detector import PARAMETERS

        with formatter.section("Detector parameters (--set NAME=VALUE, see docs/DETECTOR.md)"):
            formatter.write_dl(list(PARAMETERS.items()))


@click.command("evaluate", cls=_EvaluateCommand)
@click.argument("recording", type=click.Path(exists=True, dir_okay=False, path_type=Path))
@click.option("--labels", type=click.Path(exists=True, dir_okay=False, path_type=Path),
              help="True anomaly intervals. Default: REC.log beside REC.csv when it exists "
                   "(without labels, only the flagged intervals are reported).")
@click.option("--method", "methods", multiple=True,
              type=click.Choice(["adaptive", "paper", "no-update", "power", "all"]),
              help="Method(s) to run; repeatable; 'all' = all four. Default: adaptive.")
@click.option("--set", "assignments", multiple=True, type=_Assignment(),
              help="Override a detector parameter, NAME=VALUE; repeatable.")
@click.option("--json", "json_out", metavar="PATH|-",
              help="Write the results as JSON ('-': stdout).")
@click.option("--plot", "plot_out", type=click.Path(dir_okay=False, path_type=Path),
              help="Write a PNG of the relative distance, threshold, refits and anomaly bands.")
@click.option("--no-cache", is_flag=True, help="Parse the recording text even if a parsed copy "
              "is cached.")
def evaluate_command(recording: Path, labels: Path | None, methods: tuple[str, ...],
                     assignments: tuple[tuple[str, ParamValue], ...], json_out: str | None,
                     plot_out: Path | None, no_cache: bool) -> None:
    """Run detector methods over a recording (REC.csv) and score them against
    the true anomaly intervals: TP %, TN %, events, latency, false alarms per
    hour and model updates per method."""
    from gateway.detector import METHODS, params_for
    from gateway.recordings import RecordingError, read_labels, read_recording

    chosen = list(METHODS) if "all" in methods else list(dict.fromkeys(methods or ["adaptive"]))
    overrides = dict(assignments)
    try:
        for method in chosen:  # check --set values before reading anything
            params_for(method, **{"calibration_s": 10.0, **overrides})
    except ValueError as error:
        raise click.BadParameter(str(error), param_hint="--set") from None

    if labels is None and recording.with_suffix(".log").is_file():
        labels = recording.with_suffix(".log")
    try:
        rec = read_recording(recording, use_cache=not no_cache)
        truth = read_labels(labels) if labels is not None else None
    except (RecordingError, OSError) as error:
        raise click.ClickException(str(error)) from None

    to_stdout = json_out == "-"
    show_progress = sys.stdout.isatty() and not to_stdout and rec.torque.shape[0] > 2 * \
        _PROGRESS_STEP
    try:
        if show_progress:
            with click.progressbar(length=rec.torque.shape[0] * len(chosen),
                                   label=f"evaluating {recording.name}") as bar:
                results = evaluate_recording(rec.time_s, rec.torque, rec.calibration_s, truth,
                                             chosen, overrides, progress=bar.update)
        else:
            results = evaluate_recording(rec.time_s, rec.torque, rec.calibration_s, truth,
                                         chosen, overrides)
    except ValueError as error:
        raise click.ClickException(f"{recording}: {error}") from None
    for r in results:
        if r.fault is not None:
            raise click.ClickException(f"{recording}: method {r.method}: {r.fault}")

    calibration_s = float(overrides.get("calibration_s", rec.calibration_s))
    document = evaluation_json(str(recording), int(rec.torque.shape[0]), float(rec.duration_s),
                               calibration_s, results)
    if to_stdout:
        click.echo(json.dumps(document, indent=1))
    else:
        where = f" (labels: {labels})" if labels is not None else " (no labels: not scored)"
        click.echo(f"{recording}: {rec.torque.shape[0]} samples, {rec.duration_s / 3600:.2f} h"
                   f"{where}")
        click.echo(table(results))
        if json_out:
            Path(json_out).write_text(json.dumps(document, indent=1) + "\n")
    if plot_out is not None:
        plot(plot_out, recording.name, rec.time_s, truth, results)

"""Robustness matrix: every detector method on simulator families x paper presets x seeds.

    .venv/bin/python -m studies.robustness --seeds tune|report [--hours H]
        [--families A,B] [--presets paper-02,...] [--methods adaptive,...]
        [--set NAME=VALUE ...] [--workers N] [--json OUT] [--write-docs]

A cell is one simulator family (``plc_mock.simulator.FAMILIES``: one effect
the default simulator does not have, e.g. AR(1) drive noise) applied to one
paper preset (``plc_mock.scenarios``, cut to ``--hours``) with one seed. Each
cell is simulated in memory and every method is run over it and scored with
``gateway.evaluate.evaluate_recording`` (the code behind ``cdpr-gateway
evaluate``; scoring is ``gateway.scoring.score_flags``).

Two seed sets, never mixed up:

* ``--seeds tune`` (100, 101): for choosing detector options (``--set``).
* ``--seeds report`` (1, 2): for the published table only. Options chosen on
  it would be tuned on the test data; ``--write-docs`` refuses any other set.

Per cell and method: TP % of anomaly time, TN % of calm time, events
detected / events, false alarms per hour, onset-to-flag latency (median,
p90, max over detected events), the max latency over "fast" gusts (those
reaching half their force within 0.5 s: half force comes at 1.23 x the
fan's spin-up time constant, so cells with a spin-up of at most 0.41 s),
and refits. Per method: pooled TP (weighted by anomaly time), mean and
worst-cell TN, events, and the figures the detector must reach (met / not
met): every event detected, pooled TP >= 99 %, TN >= 98 % mean and >= 95 %
in every cell, latency <= 1.0 s on fast gusts. ``--write-docs`` rewrites
the ``<!-- robustness -->`` section of docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import re
import subprocess
import sys
import time
from collections.abc import Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
DOC = ROOT / "docs" / "RESULTS.md"

SEED_SETS: dict[str, tuple[int, ...]] = {"tune": (100, 101), "report": (1, 2)}
#: Calm-heavy (02), level-1 cycles (09), level-1 gusts after a long rest (03, 10), level 3 (12).
DEFAULT_PRESETS = ("paper-02", "paper-09", "paper-03", "paper-10", "paper-12")
DEFAULT_HOURS = 1.0
FAST_HALF_FORCE_S = 0.5  # a gust is "fast" when it reaches half its force within this time

# The figures the detector must reach on the report set.
TARGET_TP_PCT = 99.0
TARGET_TN_MEAN_PCT = 98.0
TARGET_TN_CELL_PCT = 95.0
TARGET_FAST_LATENCY_S = 1.0


@dataclass(frozen=True)
class Cell:
    family: str
    preset: str
    seed: int

    @property
    def name(self) -> str:
        return f"{self.family} / {self.preset} / seed {self.seed}"


def _init_worker() -> None:
    # A pool worker is ours from start to end: one BLAS thread for good (the
    # detector's small products are slower multithreaded; docs in _threads).
    from gateway.detector._threads import limit_blas_threads_for_process

    limit_blas_threads_for_process()


def run_cell(cell: Cell, hours: float, methods: Sequence[str],
             overrides: dict[str, object]) -> list[dict]:
    """Simulate one cell and score every method on it: one row per method."""
    from dataclasses import replace

    from gateway.evaluate import evaluate_recording
    from plc_mock.scenarios import get_scenario
    from plc_mock.simulator import family_parameters, half_force_time_s, simulate

    started = time.perf_counter()
    preset = get_scenario(cell.preset)
    scenario = replace(preset, parameters=family_parameters(cell.family, preset.parameters))
    rec = simulate(scenario, seed=cell.seed, hours=hours)
    simulate_s = time.perf_counter() - started
    results = evaluate_recording(rec.time_s, rec.torque_nm, rec.calibration_s,
                                 list(rec.labels), methods, overrides)
    half_force_s = half_force_time_s(rec.parameters.fan_spin_up_s)
    fast = half_force_s <= FAST_HALF_FORCE_S
    # Every preset's first gust starts after the calibration, so the scored
    # anomaly time is the labels' length: the weight of this cell's TP.
    anomaly_s = float(sum(end - start for start, end in rec.labels))
    rows = []
    for result in results:
        score = result.score
        latencies = [e.latency_s for e in score.events if e.detected]
        rows.append({
            "family": cell.family, "preset": cell.preset, "seed": cell.seed,
            "method": result.method, "hours": rec.duration_s / 3600.0,
            "anomaly_s": anomaly_s, "events": len(score.events),
            "events_detected": len(latencies),
            "tp_pct": score.tp_pct, "tn_pct": score.tn_pct,
            "false_alarms_per_hour": score.false_alarms_per_hour,
            "latency_median_s": float(np.median(latencies)) if latencies else None,
            "latency_p90_s": float(np.percentile(latencies, 90)) if latencies else None,
            "latency_max_s": max(latencies) if latencies else None,
            "half_force_s": half_force_s, "fast_gusts": fast,
            "fast_gust_max_latency_s": (max(latencies) if fast and latencies else None),
            "refits": len(result.refit_indices), "fault": result.fault,
            "method_wall_s": round(result.wall_s, 3),
            "cell_wall_s": None, "simulate_s": round(simulate_s, 3),
        })
    cell_wall_s = round(time.perf_counter() - started, 3)
    for row in rows:
        row["cell_wall_s"] = cell_wall_s
    return rows


def _run_cell_args(args: tuple) -> list[dict]:
    return run_cell(*args)


def run(cells: Sequence[Cell], hours: float, methods: Sequence[str],
        overrides: dict[str, object] | None = None, workers: int = 2,
        progress: bool = False) -> list[dict]:
    """Rows (one per cell and method, in cell order) for ``cells``; ``workers``
    processes (1: in this process)."""
    overrides = dict(overrides or {})
    jobs = [(cell, hours, tuple(methods), overrides) for cell in cells]
    rows: list[dict] = []
    if workers <= 1:
        outputs = map(_run_cell_args, jobs)
        return _collect(outputs, cells, rows, progress)
    import multiprocessing

    context = multiprocessing.get_context("spawn")  # no fork of a process with BLAS threads
    with ProcessPoolExecutor(max_workers=workers, mp_context=context,
                             initializer=_init_worker) as pool:
        return _collect(pool.map(_run_cell_args, jobs), cells, rows, progress)


def _collect(outputs, cells: Sequence[Cell], rows: list[dict], progress: bool) -> list[dict]:
    for cell, cell_rows in zip(cells, outputs, strict=True):
        rows.extend(cell_rows)
        if progress:
            print(f"{cell.name}: {cell_rows[0]['cell_wall_s']:.1f} s: "
                  + ", ".join(f"{r['method']} {_f(r['tp_pct'])}/{_f(r['tn_pct'])}"
                              for r in cell_rows), flush=True)
    return rows


# ---------------------------------------------------------------- summary


def summarise(rows: Sequence[dict], method: str) -> dict:
    """Pooled figures of one method over all its cells, and the targets met or not."""
    mine = [r for r in rows if r["method"] == method]
    with_anomaly = [r for r in mine if r["tp_pct"] is not None and r["anomaly_s"] > 0]
    weight = sum(r["anomaly_s"] for r in with_anomaly)
    pooled_tp = (sum(r["tp_pct"] * r["anomaly_s"] for r in with_anomaly) / weight
                 if weight else None)
    tn = [r["tn_pct"] for r in mine if r["tn_pct"] is not None]
    worst = min((r for r in mine if r["tn_pct"] is not None), key=lambda r: r["tn_pct"],
                default=None)
    events = sum(r["events"] for r in mine)
    detected = sum(r["events_detected"] for r in mine)
    fast = [r for r in mine if r["fast_gusts"] and r["events"]]
    fast_missed = sum(r["events"] - r["events_detected"] for r in fast)
    fast_latency = max((r["fast_gust_max_latency_s"] for r in fast
                        if r["fast_gust_max_latency_s"] is not None), default=None)
    alarms = [r["false_alarms_per_hour"] for r in mine if r["false_alarms_per_hour"] is not None]
    tn_mean = float(np.mean(tn)) if tn else None
    targets = {
        "every event detected": detected == events,
        f"pooled TP >= {TARGET_TP_PCT:g} %": pooled_tp is not None and pooled_tp >= TARGET_TP_PCT,
        f"mean TN >= {TARGET_TN_MEAN_PCT:g} %": tn_mean is not None
        and tn_mean >= TARGET_TN_MEAN_PCT,
        f"TN >= {TARGET_TN_CELL_PCT:g} % in every cell": bool(tn)
        and min(tn) >= TARGET_TN_CELL_PCT,
        # None: no cell with fast gusts (spin-up-0.3 not in the grid), not judged.
        f"fast-gust latency <= {TARGET_FAST_LATENCY_S:g} s": None if not fast else (
            fast_missed == 0 and fast_latency is not None
            and fast_latency <= TARGET_FAST_LATENCY_S),
    }
    return {
        "method": method, "cells": len(mine), "pooled_tp_pct": pooled_tp,
        "mean_tn_pct": tn_mean, "worst_tn_pct": worst["tn_pct"] if worst else None,
        "worst_tn_cell": (f"{worst['family']} / {worst['preset']} / seed {worst['seed']}"
                          if worst else None),
        "events": events, "events_detected": detected,
        "fast_gust_cells": len(fast), "fast_gust_max_latency_s": fast_latency,
        "fast_gust_events_missed": fast_missed,
        "worst_false_alarms_per_hour": max(alarms) if alarms else None,
        "refits": sum(r["refits"] for r in mine),
        "faults": sum(r["fault"] is not None for r in mine),
        "targets": targets,
    }


def source_versions() -> dict[str, str]:
    """The git commit and digests of the simulator and detector sources (they
    may differ from the commit in a work tree). The docs quote the digests,
    the JSON also the commit."""
    from studies.results_table import simulator_version

    digest = hashlib.sha256()
    for path in sorted((ROOT / "gateway" / "detector").glob("*.py")) + [
            ROOT / "gateway" / "scoring.py", ROOT / "gateway" / "evaluate.py"]:
        digest.update(path.read_bytes())
    simulator = simulator_version()
    simulator_sha = re.search(r"sha256 (\w+)", simulator)

    def git(*args: str) -> str:
        try:
            return subprocess.run(["git", "-C", str(ROOT), *args], capture_output=True,
                                  text=True, timeout=10).stdout.strip()
        except OSError:
            return ""

    dirty = git("status", "--porcelain", "--", "plc_mock", "gateway")
    return {
        "commit": (git("rev-parse", "--short", "HEAD") or "?") + (" (modified)" if dirty else ""),
        "simulator": simulator,
        "simulator_sha256": simulator_sha.group(1) if simulator_sha else "?",
        "detector_sha256": digest.hexdigest()[:12],
    }


# ---------------------------------------------------------------- output


def _f(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def command_line(result: dict) -> str:
    parts = [".venv/bin/python -m studies.robustness", f"--seeds {result['seed_set']}",
             f"--hours {result['hours']:g}"]
    for option, key, default in (("--families", "families", None),
                                 ("--presets", "presets", list(DEFAULT_PRESETS)),
                                 ("--methods", "methods", None)):
        if default is not None and result[key] == default:
            continue
        if key == "families" and result.get("all_families"):
            continue
        if key == "methods" and result.get("all_methods"):
            continue
        parts.append(f"{option} {','.join(result[key])}")
    parts += [f"--set {k}={v}" for k, v in result["overrides"].items()]
    return " ".join(parts)


def markdown(result: dict) -> str:
    """The section of docs/RESULTS.md (also printed)."""
    rows, methods = result["rows"], result["methods"]
    lines = [
        f"Generated by `{command_line(result)} --write-docs` on {result['machine']}, "
        f"{result['measured_on']}, {result['workers']} workers, {result['wall_s']:.0f} s wall "
        f"({result['cell_wall_median_s']:.1f} s per cell, median). {len(result['cells'])} cells = "
        f"{len(result['families'])} families x {len(result['presets'])} presets x seeds "
        f"{', '.join(map(str, result['seeds']))} (the **{result['seed_set']}** set), "
        f"{result['hours']:g} h each. Sources: plc_mock/simulator.py + scenarios.py sha256 "
        f"{result['versions']['simulator_sha256']}, gateway/detector/*.py + scoring.py + "
        f"evaluate.py sha256 {result['versions']['detector_sha256']}"
        + (f"; overrides {result['overrides']}" if result["overrides"] else "") + ".",
        "",
        "| method | pooled TP % | mean TN % | worst TN % (cell) | events | fast-gust max "
        "latency s | worst false alarms/h | refits | targets met |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for s in result["summary"]:
        judged = [ok for ok in s["targets"].values() if ok is not None]
        lines.append(
            f"| {s['method']} | {_f(s['pooled_tp_pct'], 2)} | {_f(s['mean_tn_pct'], 2)} | "
            f"{_f(s['worst_tn_pct'], 1)} ({s['worst_tn_cell'] or '-'}) | "
            f"{s['events_detected']}/{s['events']} | {_f(s['fast_gust_max_latency_s'], 2)} | "
            f"{_f(s['worst_false_alarms_per_hour'])} | {s['refits']} | "
            f"{sum(judged)}/{len(judged)} |")
    lines += ["", "Targets (the detector must reach them on the report set):", ""]
    for s in result["summary"]:
        lines.append(f"* {s['method']}: " + "; ".join(
            f"{name}: {_verdict(ok)}" for name, ok in s["targets"].items()))
    lines += ["", "Per family, TP % pooled / TN % mean (worst cell) / events detected:", "",
              "| family | " + " | ".join(methods) + " |",
              "| --- | " + " | ".join("---" for _ in methods) + " |"]
    for family in result["families"]:
        cells = []
        for method in methods:
            s = summarise([r for r in rows if r["family"] == family], method)
            cells.append(f"{_f(s['pooled_tp_pct'])} / {_f(s['mean_tn_pct'])} "
                         f"({_f(s['worst_tn_pct'])}) / {s['events_detected']}/{s['events']}")
        lines.append(f"| {family} | " + " | ".join(cells) + " |")
    # Every cell of every method is in the JSON and on stdout; the docs keep the
    # default method's, the one the targets are for.
    default = "adaptive" if "adaptive" in methods else methods[0]
    lines += ["", f"<details><summary>Every cell of {default}</summary>", "",
              cell_table([r for r in rows if r["method"] == default]), "", "</details>"]
    return "\n".join(lines)


def _verdict(ok: bool | None) -> str:
    return "n/a (no fast-gust cell)" if ok is None else "met" if ok else "**not met**"


def cell_table(rows: Sequence[dict]) -> str:
    lines = ["| family | preset | seed | method | TP % | TN % | events | false alarms/h | "
             "latency median / p90 / max s | refits |",
             "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    for r in rows:
        lines.append(
            f"| {r['family']} | {r['preset']} | {r['seed']} | {r['method']} | "
            f"{_f(r['tp_pct'], 2)} | {_f(r['tn_pct'], 2)} | {r['events_detected']}/{r['events']} "
            f"| {_f(r['false_alarms_per_hour'])} | {_f(r['latency_median_s'], 2)} / "
            f"{_f(r['latency_p90_s'], 2)} / {_f(r['latency_max_s'], 2)} | {r['refits']} |")
    return "\n".join(lines)


def write_docs(result: dict) -> None:
    begin, end = "<!-- robustness -->", "<!-- /robustness -->"
    doc = DOC.read_text()
    block = f"{begin}\n{markdown(result)}\n{end}"
    pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
    if not pattern.search(doc):
        raise SystemExit(f"{DOC}: no {begin} ... {end} section to rewrite")
    DOC.write_text(pattern.sub(lambda _: block, doc))


def _names(option: str, text: str, known: Sequence[str]) -> list[str]:
    names = [n.strip() for n in text.split(",") if n.strip()]
    unknown = [n for n in names if n not in known]
    if not names or unknown:
        raise SystemExit(f"{option}: unknown {', '.join(unknown) or '(empty)'}; "
                         f"known: {', '.join(known)}")
    return names


def main(argv: list[str]) -> int:
    from gateway.detector import METHODS, params_for, parse_assignment
    from plc_mock.scenarios import SCENARIOS
    from plc_mock.simulator import FAMILIES
    from tools.machine import machine

    parser = argparse.ArgumentParser(
        description=__doc__.splitlines()[0],
        epilog="tune seeds are for choosing detector options, report seeds for the published "
               "table; never the other way round.")
    parser.add_argument("--seeds", choices=sorted(SEED_SETS), default="tune",
                        help="seed set: tune (100, 101) or report (1, 2); default tune")
    parser.add_argument("--families", default=",".join(FAMILIES))
    parser.add_argument("--presets", default=",".join(DEFAULT_PRESETS))
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--hours", type=float, default=DEFAULT_HOURS)
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="detector parameter override (all methods)")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--json", metavar="OUT", help="write every row and the summary here")
    parser.add_argument("--write-docs", action="store_true",
                        help="rewrite the robustness section of docs/RESULTS.md (report seeds)")
    args = parser.parse_args(argv)

    families = _names("--families", args.families, list(FAMILIES))
    presets = _names("--presets", args.presets, list(SCENARIOS))
    methods = _names("--methods", args.methods, list(METHODS))
    if not (args.hours > 0 and np.isfinite(args.hours)):
        raise SystemExit(f"--hours: must be a positive number, got {args.hours}")
    if args.write_docs and args.seeds != "report":
        raise SystemExit("--write-docs: the published table uses --seeds report (tune seeds "
                         "are for choosing options)")
    try:
        overrides = dict(parse_assignment(a) for a in args.set)
        for method in methods:  # check the values before hours of work
            params_for(method, **{"calibration_s": 10.0, **overrides})
    except ValueError as error:
        raise SystemExit(f"--set: {error}") from None

    seeds = SEED_SETS[args.seeds]
    cells = [Cell(f, p, s) for f in families for p in presets for s in seeds]
    print(f"{len(cells)} cells ({args.seeds} seeds {seeds}), {args.hours:g} h each, "
          f"methods {', '.join(methods)}, {args.workers} workers. Seed sets: tune for choosing "
          "detector options, report for the published table, never the other way round.",
          flush=True)
    versions = source_versions()  # before the run: the sources it ran, not later edits
    started = time.perf_counter()
    rows = run(cells, args.hours, methods, overrides, workers=args.workers, progress=True)
    wall_s = time.perf_counter() - started
    result = {
        "seed_set": args.seeds, "seeds": list(seeds), "hours": args.hours,
        "families": families, "presets": presets, "methods": methods,
        "all_families": families == list(FAMILIES), "all_methods": methods == list(METHODS),
        "overrides": overrides, "workers": args.workers, "wall_s": round(wall_s, 1),
        "cell_wall_median_s": float(np.median([r["cell_wall_s"] for r in rows])),
        "machine": machine(), "measured_on": time.strftime("%Y-%m-%d"),
        "versions": versions, "cells": [c.name for c in cells],
        "summary": [summarise(rows, m) for m in methods], "rows": rows,
    }
    print(cell_table(rows))
    print(markdown(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=1) + "\n")
    if args.write_docs:
        write_docs(result)
        print(f"wrote the robustness section of {DOC}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Detector and ``cdpr-gateway evaluate`` throughput on simulated recordings.

    .venv/bin/python -m benchmarks detector          (1 h)
    CDPR_BENCH_LONG=1 .venv/bin/python -m benchmarks detector   (1 h and 12 h)

For each recording (``cdpr-plc-mock simulate --scenario paper-09 --seed 11``):
parse time (text, and from the binary cache), detector-only and
detector+scoring time per method (samples/s, x real time), the wall time of
the whole ``cdpr-gateway evaluate REC --method all`` in a fresh process
(interpreter start, imports and parsing included; cold = ``--no-cache``,
warm = cached parse) with that process's peak memory. Medians of 3 runs.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

RUNS = 5
METHODS = ("adaptive", "paper", "no-update", "power")
BIN = Path(sys.executable).parent

_CHILD = """
import resource, sys, time
started = time.perf_counter()
from gateway.cli import main
import gateway.detector, gateway.recordings, gateway.scoring  # the imports evaluate makes
imported = time.perf_counter()
try:
    main(sys.argv[1:], standalone_mode=False)
finally:
    sys.stderr.write("%f %f %d\\n" % (imported - started, time.perf_counter() - imported,
                     resource.getrusage(resource.RUSAGE_SELF).ru_maxrss))
"""


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


def _timed(fn, runs: int = RUNS, best: list | None = None) -> tuple[float, object]:
    """Median time of ``runs`` calls (and the fastest, appended to ``best``)."""
    times, result = [], None
    for _ in range(runs):
        started = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - started)
    if best is not None:
        best.append(min(times))
    return _median(times), result


def _evaluate_process(path: Path, extra: list[str],
                      env: dict) -> tuple[float, float, float, float]:
    """(wall s of the whole process, import s, work s after the imports,
    peak RSS MiB) of one evaluate."""
    started = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-c", _CHILD, "evaluate", str(path), "--method", "all",
         "--json", os.devnull, *extra],
        capture_output=True, text=True, env=env, timeout=600, check=True,
    )
    wall = time.perf_counter() - started
    import_s, work_s, rss_kib = done.stderr.strip().splitlines()[-1].split()
    return wall, float(import_s), float(work_s), int(rss_kib) / 1024.0


def _one(hours: float, workdir: Path) -> dict:
    from gateway.detector import Detector, model, params_for
    from gateway.recordings import read_labels, read_recording
    from gateway.scoring import score_flags

    path = workdir / f"bench_{hours:g}h.csv"
    subprocess.run([str(BIN / "cdpr-plc-mock"), "simulate", "--scenario", "paper-09",
                    "--hours", str(hours), "--seed", "11", "--out", str(path)],
                   check=True, capture_output=True, timeout=1200)
    env = {**os.environ, "CDPR_CACHE_DIR": str(workdir / "cache")}
    os.environ["CDPR_CACHE_DIR"] = env["CDPR_CACHE_DIR"]
    parse_s, rec = _timed(lambda: read_recording(path, use_cache=False))
    cached_s, _ = _timed(lambda: read_recording(path, use_cache=True))
    labels = read_labels(path.with_suffix(".log"))
    n = rec.torque.shape[0]
    duration_s = n / 100.0
    methods = {}
    for method in METHODS:
        params = params_for(method, calibration_s=rec.calibration_s)

        def detect(params=params):
            model._FIT_CACHE.clear()  # time the calibration fit on every run
            detector = Detector(params, motor_contribution=False)
            return detector, detector.process(rec.torque)

        fastest: list[float] = []
        detect_s, (detector, verdicts) = _timed(detect, best=fastest)
        score_s, _ = _timed(lambda verdicts=verdicts: score_flags(
            rec.time_s, verdicts["anomaly"], labels, rec.calibration_s))
        methods[method] = {
            "detector_s": round(detect_s, 4),
            "detector_best_s": round(fastest[0], 4),
            "scoring_s": round(score_s, 4),
            "samples_per_s": round(n / detect_s),
            "x_real_time": round(duration_s / (detect_s + score_s)),
            "refits": detector.refits_,
        }
    def live_adaptive():
        model._FIT_CACHE.clear()
        params = params_for("adaptive", calibration_s=rec.calibration_s)
        return Detector(params, motor_contribution=True).process(rec.torque)

    share_s, _ = _timed(live_adaptive)
    cold = [_evaluate_process(path, ["--no-cache"], env) for _ in range(RUNS)]
    warm = [_evaluate_process(path, [], env) for _ in range(RUNS)]
    return {
        "hours": hours,
        "samples": n,
        "parse_s": round(parse_s, 3),
        "parse_cached_s": round(cached_s, 4),
        "methods": methods,
        "adaptive_with_motor_contribution_s": round(share_s, 4),
        "evaluate_all_cold_wall_s": round(_median([c[0] for c in cold]), 3),
        "evaluate_all_warm_wall_s": round(_median([w[0] for w in warm]), 3),
        "evaluate_all_imports_s": round(_median([w[1] for w in warm]), 3),
        "evaluate_all_cold_work_s": round(_median([c[2] for c in cold]), 3),
        "evaluate_all_warm_work_s": round(_median([w[2] for w in warm]), 3),
        "evaluate_all_peak_rss_mib": round(max(c[3] for c in cold + warm), 1),
    }


def run() -> dict:
    hours = [1.0] + ([12.0] if os.environ.get("CDPR_BENCH_LONG") == "1" else [])
    load_before = os.getloadavg()[0]
    with tempfile.TemporaryDirectory(prefix="cdpr-bench-detector-") as tmp:
        results = [_one(h, Path(tmp)) for h in hours]
    return {"recordings": results, "runs": RUNS,
            "load_average": [round(load_before, 1), round(os.getloadavg()[0], 1)]}


def markdown(result: dict) -> str:
    lines = [
        "## Detector and `cdpr-gateway evaluate`",
        "",
        f"Measured on {result.get('machine', '?')}, {result.get('measured_on', '?')}; "
        "`.venv/bin/python -m benchmarks detector` (`CDPR_BENCH_LONG=1` adds 12 h). "
        f"Simulated `paper-09` seed 11; medians of {result['runs']} runs (best in brackets). "
        "1-min load average "
        f"{result['load_average'][0]} at the start and {result['load_average'][1]} at the end "
        "on 2 cores"
        + (" (shared machine: figures pessimistic and noisy)"
           if max(result["load_average"]) > 1.5 else "")
        + ". The authors' script needs about 87 s per recorded hour (41 x real time).",
        "",
    ]
    for rec in result["recordings"]:
        lines += [
            f"### {rec['hours']:g} h recording ({rec['samples']} samples)",
            "",
            "| method | detector s | scoring s | samples/s | x real time (detector+scoring) "
            "| refits |",
            "| --- | --- | --- | --- | --- | --- |",
        ]
        for name, m in rec["methods"].items():
            lines.append(f"| {name} | {m['detector_s']:.3f} ({m['detector_best_s']:.3f}) | "
                         f"{m['scoring_s']:.3f} | "
                         f"{m['samples_per_s']:,} | {m['x_real_time']:,} | {m['refits']} |")
        lines += [
            "",
            f"- parse the text: {rec['parse_s']:.2f} s; from the binary cache: "
            f"{rec['parse_cached_s']:.3f} s",
            f"- adaptive with per-motor shares (the live configuration): "
            f"{rec['adaptive_with_motor_contribution_s']:.3f} s",
            f"- `cdpr-gateway evaluate REC --method all`, whole process: "
            f"{rec['evaluate_all_cold_wall_s']:.2f} s with `--no-cache`, "
            f"{rec['evaluate_all_warm_wall_s']:.2f} s with the cached parse; of which "
            f"imports (numpy, scipy, scikit-learn, ...) {rec['evaluate_all_imports_s']:.2f} s, "
            f"and the work after them (parse, 4 methods, scoring, JSON) "
            f"{rec['evaluate_all_cold_work_s']:.2f} s cold / "
            f"{rec['evaluate_all_warm_work_s']:.2f} s cached; "
            f"peak memory {rec['evaluate_all_peak_rss_mib']:.0f} MiB",
            "",
        ]
    return "\n".join(lines + _against_targets(result["recordings"]))


def _against_targets(recordings: list[dict]) -> list[str]:
    """The speed targets: 100 x the authors' 87 s per recorded hour
    (0.87 s), and detector + scoring at >= 5,000 x real time."""
    one = next(r for r in recordings if r["hours"] == 1.0)
    slowest = min(m["x_real_time"] for r in recordings for m in r["methods"].values())
    lines = [
        "### Against the targets",
        "",
        f"- detector + scoring, slowest method on any recording: {slowest:,} x real time "
        f"(target >= 5,000 x: {'met' if slowest >= 5000 else 'not met'})",
        f"- whole `evaluate --method all` process on the 1 h recording: "
        f"{one['evaluate_all_cold_wall_s']:.2f} s cold, {one['evaluate_all_warm_wall_s']:.2f} s "
        f"cached (target 0.9 s: {'met' if one['evaluate_all_warm_wall_s'] <= 0.9 else 'not met'}"
        f"); {one['evaluate_all_imports_s']:.2f} s of it is the interpreter importing numpy, "
        "scipy and scikit-learn, a fixed cost whatever the recording's length",
    ]
    for long in (r for r in recordings if r["hours"] > 1.0):
        span = long["hours"] - 1.0
        for label, key in (("cold", "evaluate_all_cold_wall_s"),
                           ("cached", "evaluate_all_warm_wall_s")):
            per_hour = (long[key] - one[key]) / span
            lines.append(
                f"- per recorded hour, {label} (({long['hours']:g} h - 1 h) / {span:g}): "
                f"{per_hour:.2f} s, {87.0 / per_hour:.0f} x faster than the authors' script "
                f"(target 100 x, 0.87 s: {'met' if per_hour <= 0.87 else 'not met'})")
    return lines + [""]


if __name__ == "__main__":
    print(json.dumps(run(), indent=1))

"""Speed of ``cdpr-gateway evaluate --method all`` against the authors' script.

    .venv/bin/python -m benchmarks.bench_evaluate_speed --authors-script PATH [--hours 3]
    CDPR_AUTHORS_SCRIPT=PATH .venv/bin/python -m benchmarks evaluate_speed

The recording is ``cdpr-plc-mock simulate --scenario paper-09 --hours 3
--seed 11``. Measured, each as the median of several runs:

* start-up: a fresh interpreter importing what ``evaluate`` imports
  (click, numpy, scipy, scikit-learn and the gateway's modules), and the bare
  interpreter;
* parsing the text (``read_recording(use_cache=False)``), in seconds per
  recorded hour, wall and CPU;
* each method's detector + scoring, in seconds per recorded hour, wall and CPU;
* the whole cold process ``cdpr-gateway evaluate REC --method all
  --no-cache`` (interpreter, imports, parsing, four methods), wall and CPU
  (user + system of the process and its children);
* the authors' published script (``cdpr_outlier_detector.py`` of
  github.com/javiervales/cdpr, the code the paper cites) on the same file,
  in the same run, interleaved with ours.

The authors' script is not part of this repository. Get it with
``git clone https://github.com/javiervales/cdpr`` and pass its path with
``--authors-script`` (or ``CDPR_AUTHORS_SCRIPT``); it needs pandas (< 3: it
relies on chained assignment, which pandas 3 turned into a no-op),
matplotlib, scikit-learn and scipy, in the interpreter given by
``--authors-python`` (default: this one). Without it the benchmark says so
and reports our figures only. It is run from a temporary copy with these
adaptations only, none in its algorithm: its hard-coded input file list
(``ficheros = {'experiment1.csv'}``) reads the file names from the command
line; ``MPLBACKEND=Agg`` (it selects Agg only after importing pyplot); the
recording is linked into the run directory under a relative name (it builds
its output paths from the name); and its pickle cache of the parsed file is
deleted before each run, so it parses the text every time, as we do with
``--no-cache``. A run counts only if it wrote its figure and its anomaly log.
"""

from __future__ import annotations

import argparse
import os
import resource
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import report

BIN = Path(sys.executable).parent
METHODS = ("adaptive", "paper", "no-update", "power")
AUTHORS_LIST = "    ficheros = {'experiment1.csv'}"
RUNS = 5  # ours
AUTHORS_RUNS = 3

_IMPORTS = ("import time; t = time.perf_counter(); from gateway.cli import main; "
            "import gateway.evaluate, gateway.detector, gateway.recordings, gateway.scoring, "
            "sklearn.mixture; print(time.perf_counter() - t)")


def _median(values: list[float]) -> float:
    return float(statistics.median(values))


def _children_cpu() -> float:
    usage = resource.getrusage(resource.RUSAGE_CHILDREN)
    return usage.ru_utime + usage.ru_stime


def _timed_process(argv: list[str], cwd: Path | None = None,
                   env: dict | None = None) -> tuple[float, float, subprocess.CompletedProcess]:
    """(wall s, CPU s of it and its children, result) of one subprocess."""
    cpu = _children_cpu()
    started = time.perf_counter()
    done = subprocess.run(argv, cwd=cwd, env=env, capture_output=True, text=True, timeout=7200)
    return time.perf_counter() - started, _children_cpu() - cpu, done


def _in_process(fn, runs: int = 3) -> tuple[float, float, object]:
    """Median wall and CPU (every thread of this process) of ``runs`` calls."""
    walls, cpus, result = [], [], None
    for _ in range(runs):
        cpu, started = time.process_time(), time.perf_counter()
        result = fn()
        walls.append(time.perf_counter() - started)
        cpus.append(time.process_time() - cpu)
    return _median(walls), _median(cpus), result


class Authors:
    """The authors' script, adapted to run headless on one file (see the module docstring)."""

    def __init__(self, script: Path, python: str, recording: Path, workdir: Path) -> None:
        source = script.read_text(encoding="utf-8")
        if AUTHORS_LIST not in source:
            raise SystemExit(f"{script}: its input file list ({AUTHORS_LIST.strip()!r}) is not "
                             "there: not the script this benchmark knows how to run")
        self.dir = workdir / "authors"
        self.dir.mkdir()
        adapted = source.replace(
            AUTHORS_LIST, "    import sys\n    ficheros = sys.argv[1:]  # adapted: from argv")
        (self.dir / "cdpr_outlier_detector.py").write_text(adapted, encoding="utf-8")
        self.name = recording.name
        (self.dir / self.name).symlink_to(recording)
        self.python = python

    def run(self) -> tuple[float, float]:
        base = self.dir / Path(self.name).stem
        shutil.rmtree(base, ignore_errors=True)  # its pickle cache: parse the text every time
        (self.dir / f"{self.name}-anomalias.log").unlink(missing_ok=True)
        env = {**os.environ, "MPLBACKEND": "Agg"}
        wall, cpu, done = _timed_process(
            [self.python, "cdpr_outlier_detector.py", self.name], cwd=self.dir, env=env)
        figure = base / f"{base.name}-SUBFIG.pdf"
        if done.returncode != 0 or "Tipo de excepci" in done.stdout or not figure.exists() \
                or not (self.dir / f"{self.name}-anomalias.log").exists():
            raise SystemExit(f"the authors' script failed (exit {done.returncode}):\n"
                             f"{done.stdout[-2000:]}\n{done.stderr[-2000:]}")
        return wall, cpu


def _ours(path: Path, env: dict) -> tuple[float, float]:
    wall, cpu, done = _timed_process(
        [str(BIN / "cdpr-gateway"), "evaluate", str(path), "--method", "all", "--no-cache",
         "--json", os.devnull], env=env)
    if done.returncode != 0:
        raise SystemExit(f"cdpr-gateway evaluate failed:\n{done.stderr[-2000:]}")
    return wall, cpu


def measure(hours: float, authors_script: Path | None, authors_python: str,
            runs: int = RUNS, authors_runs: int = AUTHORS_RUNS) -> dict:
    from gateway.detector import Detector, model, params_for
    from gateway.recordings import read_labels, read_recording
    from gateway.scoring import flag_intervals, score_flags

    with tempfile.TemporaryDirectory(prefix="cdpr-speed-") as tmp:
        workdir = Path(tmp)
        path = workdir / f"paper09_{hours:g}h.csv"
        subprocess.run([str(BIN / "cdpr-plc-mock"), "simulate", "--scenario", "paper-09",
                        "--hours", str(hours), "--seed", "11", "--out", str(path)],
                       check=True, capture_output=True, timeout=3600)
        env = {**os.environ, "CDPR_CACHE_DIR": str(workdir / "cache")}
        os.environ["CDPR_CACHE_DIR"] = env["CDPR_CACHE_DIR"]
        startup = [float(_timed_process([sys.executable, "-c", _IMPORTS])[2].stdout)
                   for _ in range(runs)]
        bare = [_timed_process([sys.executable, "-c", "pass"])[0] for _ in range(runs)]
        print(f"start-up {_median(bare):.3f} s + imports {_median(startup):.3f} s", flush=True)
        parse_wall, parse_cpu, rec = _in_process(lambda: read_recording(path, use_cache=False))
        labels = read_labels(path.with_suffix(".log"))
        recorded_h = rec.torque.shape[0] / 100.0 / 3600.0
        methods = {}
        for method in METHODS:
            params = params_for(method, calibration_s=rec.calibration_s)

            def one(params=params):
                model._FIT_CACHE.clear()  # every run fits its calibration
                detector = Detector(params, motor_contribution=False)
                anomaly = detector.process(rec.torque)["anomaly"]
                score_flags(rec.time_s, anomaly, labels, params.calibration_s)
                flag_intervals(rec.time_s, anomaly)
                return detector.refits_

            wall, cpu, refits = _in_process(one)
            print(f"{method}: {wall:.2f} s wall, {cpu:.2f} s CPU", flush=True)
            methods[method] = {"wall_s_per_h": round(wall / recorded_h, 3),
                               "cpu_s_per_h": round(cpu / recorded_h, 3), "refits": refits}
        authors = None
        if authors_script is not None:
            authors = Authors(authors_script, authors_python, path, workdir)
        ours, theirs = [], []
        for i in range(max(runs, authors_runs)):  # interleaved: the load falls on both
            if authors is not None and i < authors_runs:
                theirs.append(authors.run())
                print(f"authors' script: {theirs[-1][0]:.1f} s wall, {theirs[-1][1]:.1f} s CPU",
                      flush=True)
            if i < runs:
                ours.append(_ours(path, env))
                print(f"evaluate: {ours[-1][0]:.2f} s wall, {ours[-1][1]:.2f} s CPU", flush=True)
    result = {
        "hours": hours,
        "recording": f"cdpr-plc-mock simulate --scenario paper-09 --hours {hours:g} --seed 11",
        "samples": int(rec.torque.shape[0]),
        "runs": runs,
        "startup_imports_s": round(_median(startup), 3),
        "interpreter_s": round(_median(bare), 3),
        "parse_wall_s_per_h": round(parse_wall / recorded_h, 3),
        "parse_cpu_s_per_h": round(parse_cpu / recorded_h, 3),
        "methods": methods,
        "evaluate_wall_s": round(_median([w for w, _ in ours]), 2),
        "evaluate_cpu_s": round(_median([c for _, c in ours]), 2),
        "evaluate_walls_s": [round(w, 2) for w, _ in ours],
        "load_average": os.getloadavg()[0],
        "authors": None,
    }
    if theirs:
        wall, cpu = _median([w for w, _ in theirs]), _median([c for _, c in theirs])
        result["authors"] = {
            "runs": len(theirs),
            "wall_s": round(wall, 1),
            "cpu_s": round(cpu, 1),
            "walls_s": [round(w, 1) for w, _ in theirs],
            "ratio_wall": round(wall / result["evaluate_wall_s"], 1),
            "ratio_cpu": round(cpu / result["evaluate_cpu_s"], 1),
        }
    return result


def run() -> dict:
    script = os.environ.get("CDPR_AUTHORS_SCRIPT")
    return measure(float(os.environ.get("CDPR_SPEED_HOURS", "3")),
                   Path(script) if script else None,
                   os.environ.get("CDPR_AUTHORS_PYTHON", sys.executable))


def markdown(r: dict) -> str:
    h = r["hours"]
    lines = [
        "## `cdpr-gateway evaluate --method all` against the authors' script",
        "",
        f"Recording: `{r['recording']}` ({r['samples']:,} samples, the authors' text format "
        f"with Position and Velocity). Machine: {r.get('machine', '?')}, measured "
        f"{r.get('measured_on', '?')}, shared with other work (load average "
        f"{r['load_average']:.1f} at the end): medians of {r['runs']} runs, and CPU time "
        "(user + system, every thread and child process) beside wall time.",
        "",
    ]
    a = r["authors"]
    if a is None:
        lines += ["The authors' script was not given (`--authors-script`): our figures only.", ""]
    lines += [
        "| whole cold process, parsing the text | wall s | CPU s |",
        "| --- | ---: | ---: |",
        f"| `cdpr-gateway evaluate REC --method all --no-cache` | {r['evaluate_wall_s']:.2f} "
        f"| {r['evaluate_cpu_s']:.2f} |",
    ]
    if a is not None:
        lines += [
            f"| the authors' `cdpr_outlier_detector.py` on the same file ({a['runs']} runs, "
            f"interleaved with ours) | {a['wall_s']:.1f} | {a['cpu_s']:.1f} |",
            "",
            f"**Ratio: {a['ratio_wall']:.0f} x faster in wall time, {a['ratio_cpu']:.0f} x in CPU "
            "time** (the target is 100 x).",
        ]
    lines += [
        "",
        "Where our time goes (in this process, one thread unless said):",
        "",
        "| part | wall | CPU |",
        "| --- | ---: | ---: |",
        f"| start-up: interpreter + imports (click, numpy, scipy, scikit-learn, gateway) | "
        f"{r['interpreter_s'] + r['startup_imports_s']:.2f} s | |",
        f"| of which the imports | {r['startup_imports_s']:.2f} s | |",
        f"| parsing the text | {r['parse_wall_s_per_h']:.2f} s/h "
        f"| {r['parse_cpu_s_per_h']:.2f} s/h |",
    ]
    for method, m in r["methods"].items():
        lines.append(f"| {method}: detector + scoring ({m['refits']} refits) | "
                     f"{m['wall_s_per_h']:.2f} s/h | {m['cpu_s_per_h']:.2f} s/h |")
    lines += [
        "",
        f"s/h = seconds per recorded hour ({h:g} h here). The whole process is about start-up "
        "+ parsing + the four methods, one after the other.",
        "",
        "Why it is not 100 x: what is left is numpy passes over every sample, none of them "
        "large alone: parsing the text (the vectorised reader, `gateway/recordings/_fast.py`), "
        "the detector's per-sample work in each method (windowed distances, moving averages, "
        "run lengths, the adaptive method's calm and onset tests, scoring), the paper "
        "method's refits (scikit-learn's `GaussianMixture`) and start-up, scikit-learn's "
        "import included. The authors' script spends its time in the Python interpreter (a "
        "regex and `ast.literal_eval` per line, a scipy call per sample per model).",
        "",
        "Reproduce: `.venv/bin/python -m benchmarks.bench_evaluate_speed --authors-script "
        "PATH/cdpr_outlier_detector.py --authors-python PYTHON` (see the module docstring for "
        "how to get the script and what it needs).",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--authors-script", type=Path,
                        default=os.environ.get("CDPR_AUTHORS_SCRIPT") or None,
                        help="cdpr_outlier_detector.py of github.com/javiervales/cdpr")
    parser.add_argument("--authors-python", default=os.environ.get("CDPR_AUTHORS_PYTHON",
                                                                  sys.executable),
                        help="interpreter with pandas<3, matplotlib, scikit-learn, scipy")
    parser.add_argument("--hours", type=float, default=3.0)
    parser.add_argument("--runs", type=int, default=RUNS)
    parser.add_argument("--authors-runs", type=int, default=AUTHORS_RUNS)
    parser.add_argument("--write", action="store_true",
                        help="store the figures in benchmarks/results.json and docs/PERFORMANCE.md")
    args = parser.parse_args(argv)
    if args.authors_script is None:
        print("no --authors-script: reporting our figures only", flush=True)
    elif not args.authors_script.is_file():
        parser.error(f"--authors-script {args.authors_script}: no such file")
    started = time.perf_counter()
    result = measure(args.hours, args.authors_script, args.authors_python, args.runs,
                     args.authors_runs)
    if args.write:  # as `python -m benchmarks evaluate_speed` stores them
        report.store("evaluate_speed", sys.modules[__name__], result,
                     time.perf_counter() - started)
    print(markdown(result))
    return 0


if __name__ == "__main__":
    sys.exit(main())

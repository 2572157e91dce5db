"""Regenerate the results table of docs/RESULTS.md: every method on the
simulated paper-01 ... paper-14 presets, beside the paper's Table 1.

    .venv/bin/python -m studies.results_table [--hours H] [--seed N]

Recordings are simulated in memory (``plc_mock.simulator.simulate``; the
same arrays ``cdpr-plc-mock simulate`` writes) and evaluated with
``gateway.evaluate.evaluate_recording``, the code behind ``cdpr-gateway
evaluate``. Default: each preset's full length, seed 1. With ``--methods``/``--set``
(ablations, e.g. ``--hours 2 --seed 100 --methods adaptive --set
drift_confirm_s=0``) it only prints a summary line per method. The adaptive
method's parameters were tuned on seed 100 at 2 h (docs/DETECTOR.md), so
seed 1 is data it was not tuned on. Writes studies/results_table.json and
the section between the ``<!-- results:table -->`` markers of docs/RESULTS.md.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import time
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
DOC = HERE.parent / "docs" / "RESULTS.md"
JSON_OUT = HERE / "results_table.json"

#: Table 1 of the paper: (power TP, TN), (no updates TP, TN), (updates TP, TN).
PAPER_TABLE_1 = {
    1: (0.0, 99.7, 100, 98.6, 100, 98.6),
    2: (100, 5.0, 100, 15.1, 100, 100),
    3: (0.0, 98.8, 100, 72.3, 100, 99.5),
    4: (95.3, 4.8, 100, 58.3, 100, 97.9),
    5: (71.4, 24.3, 100, 17.1, 100, 100),
    6: (32.2, 17.1, 100, 36.9, 100, 99.4),
    7: (58.1, 11.8, 100, 81.2, 100, 92.9),
    8: (0.0, 90.0, 100, 100, 100, 100),
    9: (4.7, 95.2, 100, 85.2, 100, 100),
    10: (24.2, 72.8, 100, 96.3, 100, 100),
    11: (27.3, 68.1, 100, 0.2, 100, 99.7),
    12: (1.5, 99.2, 100, 18.7, 100, 99.4),
    13: (0.0, 59.9, 100, 23.7, 100, 76.0),
    14: (0.0, 95.5, 100, 50.0, 100, 72.7),
}
METHODS = ("power", "no-update", "paper", "adaptive")


def run(hours: float | None, seed: int, tests: list[int], methods: tuple[str, ...] = METHODS,
        overrides: dict | None = None) -> dict:
    from gateway.evaluate import evaluate_recording
    from plc_mock.simulator import simulate

    rows = []
    for test in tests:
        started = time.perf_counter()
        rec = simulate(f"paper-{test:02d}", seed=seed, hours=hours)
        results = evaluate_recording(rec.time_s, rec.torque_nm, rec.calibration_s,
                                     list(rec.labels), methods, overrides)
        row = {"test": test, "hours": rec.duration_s / 3600.0, "events": len(rec.labels),
               "methods": {}}
        for r in results:
            s = r.score
            detected = [e for e in s.events if e.detected]
            row["methods"][r.method] = {
                "tp_pct": s.tp_pct,
                "tn_pct": s.tn_pct,
                "events_detected": len(detected),
                "max_latency_s": max((e.latency_s for e in detected), default=None),
                "events_within_1s": sum(e.latency_s <= 1.0 for e in detected),
                "false_alarms_per_hour": s.false_alarms_per_hour,
                "refits": len(r.refit_indices),
                "wall_s": round(r.wall_s, 3),
            }
        rows.append(row)
        print(f"paper-{test:02d}: {rec.duration_s / 3600:.2f} h in "
              f"{time.perf_counter() - started:.1f} s: "
              + ", ".join(f"{m} {v['tp_pct']}/{v['tn_pct']}" for m, v in row["methods"].items()),
              flush=True)
        del rec, results
    return {"seed": seed, "hours": hours, "rows": rows, "overrides": overrides or {},
            "simulator": simulator_version()}


def simulator_version() -> str:
    """Which simulator made the recordings: a digest of its sources."""
    import hashlib

    digest = hashlib.sha256()
    for name in ("simulator.py", "scenarios.py"):
        digest.update((HERE.parent / "plc_mock" / name).read_bytes())
    return f"plc_mock/simulator.py + scenarios.py sha256 {digest.hexdigest()[:12]}"


def summary(result: dict, method: str) -> str:
    """One line: TP avg (min), TN avg (min), worst latency, refits, events."""
    rows = [r["methods"][method] for r in result["rows"]]
    tp = [r["tp_pct"] for r in rows if r["tp_pct"] is not None]
    tn = [r["tn_pct"] for r in rows if r["tn_pct"] is not None]
    latency = max((r["max_latency_s"] for r in rows if r["max_latency_s"] is not None),
                  default=None)
    detected = sum(r["events_detected"] for r in rows)
    within = sum(r.get("events_within_1s", 0) for r in rows)
    alarms = max((r["false_alarms_per_hour"] for r in rows
                  if r["false_alarms_per_hour"] is not None), default=None)
    events = sum(r["events"] for r in result["rows"])
    return (f"{method} {result['overrides']}: TP {np.mean(tp):.2f} ({min(tp):.2f}) "
            f"TN {np.mean(tn):.2f} ({min(tn):.2f}) worst latency {_f(latency, 2)} s "
            f"refits {sum(r['refits'] for r in rows)} events {detected}/{events} "
            f"(within 1.0 s: {within}) "
            f"worst false alarms/h {_f(alarms)} [{result.get('simulator', '')}]")


def _f(value: float | None, digits: int = 1) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def markdown(result: dict) -> str:
    hours = "each preset's full length" if result["hours"] is None else f"{result['hours']} h"
    lines = [
        f"Simulated presets, seed {result['seed']}, {hours}; generated by "
        "`.venv/bin/python -m studies.results_table"
        + ("" if result["hours"] is None else f" --hours {result['hours']}")
        + f" --seed {result['seed']}` ({result.get('simulator', 'simulator version not recorded')})"
        ". Cells are TP % / TN %; the paper's Table 1 in brackets.",
        "",
        "| test | h | events | power | no-update | paper (updates) | adaptive | adaptive events "
        "(max latency s) | refits paper / adaptive |",
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    sums = {m: ([], []) for m in METHODS}
    for row in result["rows"]:
        paper = PAPER_TABLE_1[row["test"]]
        ref = {"power": paper[0:2], "no-update": paper[2:4], "paper": paper[4:6]}
        cells = []
        for m in METHODS:
            v = row["methods"][m]
            if v["tp_pct"] is not None:
                sums[m][0].append(v["tp_pct"])
            if v["tn_pct"] is not None:
                sums[m][1].append(v["tn_pct"])
            cell = f"{_f(v['tp_pct'])} / {_f(v['tn_pct'])}"
            if m in ref:
                cell += f" ({_f(ref[m][0])} / {_f(ref[m][1])})"
            cells.append(cell)
        a = row["methods"]["adaptive"]
        lines.append(
            f"| #{row['test']} | {row['hours']:.2f} | {row['events']} | " + " | ".join(cells)
            + f" | {a['events_detected']}/{row['events']} ({_f(a['max_latency_s'], 2)}) | "
            f"{row['methods']['paper']['refits']} / {a['refits']} |"
        )
    avg = []
    for m in METHODS:
        tp, tn = sums[m]
        avg.append(f"**{_f(np.mean(tp) if tp else None)} / {_f(np.mean(tn) if tn else None)}**")
    avg[0] += " (29.6 / 60.2)"
    avg[1] += " (100 / 53.8)"
    avg[2] += " (100 / 95.4)"
    tn_min = min(r["methods"]["adaptive"]["tn_pct"] for r in result["rows"]
                 if r["methods"]["adaptive"]["tn_pct"] is not None)
    lines.append("| average | | | " + " | ".join(avg) + f" | min adaptive TN {tn_min:.1f} | |")
    return "\n".join(lines)


def write(result: dict) -> None:
    JSON_OUT.write_text(json.dumps(result, indent=1) + "\n")
    begin, end = "<!-- results:table -->", "<!-- /results:table -->"
    doc = DOC.read_text() if DOC.exists() else "# Results\n"
    block = f"{begin}\n{markdown(result)}\n{end}"
    pattern = re.compile(re.escape(begin) + ".*?" + re.escape(end), re.S)
    doc = pattern.sub(lambda _: block, doc) if pattern.search(doc) else doc.rstrip() + \
        "\n\n" + block + "\n"
    DOC.write_text(doc)


def main(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=None)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--tests", default="1-14", help="e.g. 1-14 or 2,5,7")
    parser.add_argument("--methods", default=",".join(METHODS))
    parser.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                        help="detector parameter override (ablations)")
    parser.add_argument("--print-only", action="store_true",
                        help="print a summary; do not write docs/RESULTS.md")
    args = parser.parse_args(argv)
    from gateway.detector import parse_assignment

    overrides = dict(parse_assignment(a) for a in args.set)
    methods = tuple(args.methods.split(","))
    if "-" in args.tests:
        a, b = args.tests.split("-")
        tests = list(range(int(a), int(b) + 1))
    else:
        tests = [int(t) for t in args.tests.split(",")]
    result = run(args.hours, args.seed, tests, methods, overrides)
    if args.print_only or methods != METHODS or overrides:
        for method in methods:
            print(summary(result, method))
        return 0
    write(result)
    print(markdown(result))
    for method in methods:
        print(summary(result, method))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

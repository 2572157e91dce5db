"""The paper's hyperparameter study (section 5: M = 1..20, gamma) with ``cdpr-gateway sweep``.

    .venv/bin/python -m studies.paper_study [--hours 2] [--workers 2] [--method paper]
                                               [--M 1,2,...] [--gamma 0.5,...] [--plot-only]

Simulates the presets in ``PRESETS`` (seed 1, cut to ``--hours``), runs
``cdpr-gateway sweep`` over them in a fresh process (the command itself, on
its local Dask cluster) with the grid ``M`` x ``gamma`` below, writes the
rows' scores to ``studies/paper_study_<method>.json`` and the figures
``docs/figures/sweep_<method>_{tn_vs_M,tn_vs_gamma,refits_vs_M}.png``.
The discussion lives in docs/RESULTS.md (section "sweep-study").
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
FIGURES = HERE.parent / "docs" / "figures"
BIN = Path(sys.executable).parent

PRESETS = ("paper-04", "paper-09", "paper-12")
SEED = 1
M_VALUES = (1, 2, 3, 5, 8, 10, 15, 20)
#: The range 0.5-0.95 asked of the study, plus the nominal 0.25 and 0.05: the paper's
#: sentence ("the model updating threshold 1 - gamma ... between 0.5 and
#: 0.95") can also be read as gamma = 0.05-0.5.
GAMMA_VALUES = (0.05, 0.25, 0.5, 0.65, 0.8, 0.95)
KEEP = ("tp_pct", "tn_pct", "event_recall_pct", "false_alarms_per_hour", "refits", "wall_s")


def simulate(folder: Path, hours: float) -> list[Path]:
    paths = []
    for preset in PRESETS:
        out = folder / f"{preset}.csv"
        subprocess.run([str(BIN / "cdpr-plc-mock"), "simulate", "--scenario", preset,
                        "--hours", str(hours), "--seed", str(SEED), "--out", str(out)],
                       check=True, capture_output=True, timeout=1800)
        paths.append(out)
    return paths


def run_sweep(paths: list[Path], method: str, workers: int, m_values: tuple[int, ...],
              gamma_values: tuple[float, ...]) -> tuple[list[dict], float]:
    """Rows of ``cdpr-gateway sweep --json`` (scores only) and its wall time."""
    with tempfile.TemporaryDirectory() as tmp:
        report = Path(tmp) / "sweep.json"
        started = time.perf_counter()
        subprocess.run([str(BIN / "cdpr-gateway"), "sweep", *map(str, paths), "--method", method,
                        "--workers", str(workers),
                        "--param", "M=" + ",".join(map(str, m_values)),
                        "--param", "gamma=" + ",".join(map(str, gamma_values)),
                        "--json", str(report)], check=True, stdout=subprocess.DEVNULL,
                       timeout=4 * 3600)
        wall_s = time.perf_counter() - started
        document = json.loads(report.read_text())
    rows = []
    for row in document["results"]:
        detected = [e for e in row.get("events", ()) if e["detected"]]
        rows.append({
            "preset": Path(row["recording"]).stem,
            **row["params"],
            **{k: row.get(k) for k in KEEP},
            "max_latency_s": max((e["latency_s"] for e in detected), default=None),
            "fault": row.get("fault"),
        })
    return rows, wall_s


def _series(rows: list[dict], preset: str, key: str, along: str, fixed: str, value) -> tuple:
    chosen = sorted((r for r in rows if r["preset"] == preset and r[fixed] == value),
                    key=lambda r: r[along])
    return [r[along] for r in chosen], [r[key] if r[key] is not None else float("nan")
                                         for r in chosen]


def plot(rows: list[dict], method: str, hours: float, m_values: tuple[int, ...],
         gamma_values: tuple[float, ...]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    FIGURES.mkdir(parents=True, exist_ok=True)
    presets = list(dict.fromkeys(r["preset"] for r in rows))
    written = []
    figures = (
        ("tn_vs_M", "M", "gamma", gamma_values, (("tn_pct", "TN %"), ("tp_pct", "TP %"))),
        ("tn_vs_gamma", "gamma", "M", m_values, (("tn_pct", "TN %"), ("tp_pct", "TP %"))),
        ("refits_vs_M", "M", "gamma", gamma_values,
         (("refits", "model updates"), ("wall_s", "evaluation wall s"))),
    )
    for name, along, fixed, values, keys in figures:
        fig, axes = plt.subplots(len(keys), len(presets), figsize=(4.2 * len(presets), 6.4),
                                 sharex=True, squeeze=False)
        for col, preset in enumerate(presets):
            for row_index, (key, label) in enumerate(keys):
                ax = axes[row_index, col]
                colours = plt.cm.viridis([i / max(1, len(values) - 1)
                                          for i in range(len(values))])
                for value, colour in zip(values, colours, strict=True):
                    x, y = _series(rows, preset, key, along, fixed, value)
                    ax.plot(x, y, "o-", ms=3, lw=1, color=colour, label=f"{fixed}={value}")
                ax.set_ylabel(label)
                if row_index == 0:
                    ax.set_title(f"{preset} ({hours:g} h, seed {SEED})", fontsize=9)
                if row_index == len(keys) - 1:
                    ax.set_xlabel(along)
                ax.grid(alpha=0.3)
        axes[0, -1].legend(fontsize=6, loc="lower right" if "tn" in name else "upper left")
        fig.suptitle(f"method {method}: {name.replace('_', ' ')} (cdpr-gateway sweep)",
                     fontsize=10)
        fig.tight_layout()
        path = FIGURES / f"sweep_{method}_{name}.png"
        fig.savefig(path, dpi=100)
        plt.close(fig)
        written.append(path)
    return written


def summary_markdown(rows: list[dict], method: str, hours: float, m_values: tuple[int, ...],
                     gamma_values: tuple[float, ...]) -> str:
    """Per preset and M: TP % (refits) at each gamma; TN % and worst latency over gamma."""
    presets = list(dict.fromkeys(r["preset"] for r in rows))
    lines = [f"Method `{method}`, {', '.join(f'`{p}`' for p in presets)} at {hours:g} h "
             f"(seed {SEED}). Cells: TP % (model updates) at each gamma; then the lowest TN % "
             "and the worst detection latency over all gammas.", "",
             "| preset | M | " + " | ".join(f"gamma {g}" for g in gamma_values)
             + " | TN % min | worst latency s |",
             "| --- | --- |" + " --- |" * (len(gamma_values) + 2)]
    for preset in presets:
        for m in m_values:
            chosen = {r["gamma"]: r for r in rows if r["preset"] == preset and r["M"] == m}
            cells = []
            for g in gamma_values:
                r = chosen[g]
                cells.append("FAULT" if r["fault"] else
                             f"{r['tp_pct']:.1f} ({r['refits']})" if r["tp_pct"] is not None
                             else f"- ({r['refits']})")
            tn = [r["tn_pct"] for r in chosen.values() if r["tn_pct"] is not None]
            latency = [r["max_latency_s"] for r in chosen.values()
                       if r["max_latency_s"] is not None]
            cells.append(f"{min(tn):.1f}" if tn else "-")
            cells.append(f"{max(latency):.2f}" if latency else "-")
            lines.append(f"| {preset} | {m} | {' | '.join(cells)} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--hours", type=float, default=2.0)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--method", default="paper")
    parser.add_argument("--M", default=",".join(map(str, M_VALUES)), help="M values")
    parser.add_argument("--gamma", default=",".join(map(str, GAMMA_VALUES)), help="gamma values")
    parser.add_argument("--plot-only", action="store_true",
                        help="redraw the figures from the stored JSON")
    args = parser.parse_args(argv)
    store = HERE / f"paper_study_{args.method}.json"
    m_values = tuple(int(v) for v in args.M.split(","))
    gamma_values = tuple(float(v) for v in args.gamma.split(","))
    if args.plot_only:
        stored = json.loads(store.read_text())
        rows, hours = stored["rows"], stored["hours"]
        m_values, gamma_values = tuple(stored["M"]), tuple(stored["gamma"])
    else:
        from studies.results_table import simulator_version

        versions = {"simulator": simulator_version(), "commit": subprocess.run(
            ["git", "-C", str(HERE.parent), "describe", "--always", "--dirty"],
            capture_output=True, text=True, timeout=10).stdout.strip()}
        with tempfile.TemporaryDirectory() as tmp:
            paths = simulate(Path(tmp), args.hours)
            rows, wall_s = run_sweep(paths, args.method, args.workers, m_values, gamma_values)
        hours = args.hours
        store.write_text(json.dumps({
            "method": args.method, "presets": list(PRESETS), "seed": SEED, "hours": hours,
            "M": list(m_values), "gamma": list(gamma_values), "workers": args.workers,
            "sweep_wall_s": round(wall_s, 1), **versions, "rows": rows}, indent=1) + "\n")
        print(f"sweep: {len(rows)} evaluations, {len(rows) * hours:g} recording-h in "
              f"{wall_s:.0f} s", flush=True)
    for path in plot(rows, args.method, hours, m_values, gamma_values):
        print(path, flush=True)
    print(summary_markdown(rows, args.method, hours, m_values, gamma_values))
    return 0


if __name__ == "__main__":
    sys.exit(main())

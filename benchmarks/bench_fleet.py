"""Fleet scale: ONE ``cdpr-gateway run`` process serving N mock PLCs at 100 Hz.

    .venv/bin/python -m benchmarks fleet

Each robot is a ``cdpr-plc-mock serve --scenario gust-cycles --hours 0.04
--loop --no-program`` process (its own seed; 144 s of simulated torques with
a gust at about 33-55 s and another from about 88 s, replayed in a loop at
1x, i.e. 100 samples/s) on its own loopback address, 127.0.0.201 and up; the
gateway (OPC-UA None read-only, metrics endpoint) binds 127.0.0.200. The
gateway's models live in ``build/bench-fleet/models`` and are kept between
runs, so later runs reload them (probation) instead of calibrating.

One measurement at N robots (:func:`tools.fleet.measure`): start the mocks, start the
gateway, wait until every robot is MONITORING, then for ``window_s``:

- CPU seconds of the gateway process (``/proc/<pid>/stat`` utime + stime),
  of its fit worker process, and of all mocks together, over wall seconds;
- from the gateway's Prometheus endpoint (difference of two scrapes):
  samples processed and lost per robot, the ``cdpr_sample_to_write_seconds``
  and ``cdpr_verdict_change_latency_seconds`` histograms (quantiles are
  given as the upper bound of the bucket that holds them: honest, coarse);
- an independent check (:class:`tools.fleet.Watcher`, its own pyads connections; the status
  bytes taken apart with the layout's raw struct): a thread reads ``stGateway``
  then ``nSampleCount`` of a few robots every ~2 ms; at each new heartbeat, the written verdict's
  age is ``(nSampleCount - 1 - nEvaluatedSeq) x 10 ms``: how far the newest
  sample the PLC has is ahead of the newest the verdict covers. It is
  quantised to 10 ms and includes the watcher's own delay, so it is an upper
  bound of sample-to-write latency (and the one the PLC's stale check sees);
- the gateway's warnings about its own lateness (``write_late``,
  ``slow_step``) in its log, and the 1-minute load average.

Targets: at most 5 % of one core per robot, 16 robots with
nothing lost, a verdict change written within 75 ms p99. The breaking
point: N is raised (``BREAK_NS``) until a robot loses samples, falls behind
(processed < 97 % of what its PLC produced) or the latencies' p99 passes
75 ms. Past 30 loopback addresses, each mock runs at ``--speed 2`` with
the gateway at ``--speed 2`` (every poll, write and sample twice as often:
a robot at 2x loads the gateway like two at 1x).

The fleet and its measurement (:mod:`tools.fleet`) are shared with
``tests/gateway/test_fleet.py`` and ``bench_refit``.
"""

from __future__ import annotations

import os
import statistics
import subprocess
import sys

from tools.fleet import WORK_DIR, measure, verdict_changes_text
from tools.recordings import switching_recording

CPU_NS = (1, 8, 16)
RUNS = 3
WINDOW_S = 20.0
BREAK_NS = (20, 24, 30)
SWITCHING_ROBOTS = 16
LATENCY_TARGET_S = 0.075
CORE_SHARE_TARGET = 0.05


def switching_latency(n_robots: int = SWITCHING_ROBOTS, window_s: float = 40.0) -> dict:
    """N robots whose verdict flips every 2 s: the torques of ``bench_runtime`` (130 s:
    calm, then the tension shift of :data:`tools.recordings.TENSION_SHIFT_NM` switched on
    and off every 2 s from 50 s on), method ``no-update`` (so the verdict follows the
    torques), looped on every mock."""
    folder = WORK_DIR / "switching"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / "switching.csv"
    if not path.exists():
        path = switching_recording(folder, 130.0, switch_from_s=50.0, switch_period_s=4.0)
    return measure(n_robots, window_s=window_s, run_label="-switching",
                   detector_extra='method = "no-update"', recording=path,
                   models_dir=WORK_DIR / "models-no-update")


def _keeps_up(row: dict) -> bool:
    p99 = row["sample_to_write_s"]["p99"]
    return (row["lost_total"] == 0 and row["processed_min_share"] >= 0.97
            and p99 is not None and p99 <= LATENCY_TARGET_S)


def _median_row(rows: list[dict]) -> dict:
    """Per-field medians of several runs of the same N (latencies: median of each quantile)."""
    def med(values):
        values = [v for v in values if v is not None]
        return statistics.median(values) if values else None

    out = dict(rows[0])
    for key in ("gateway_core_share", "per_robot_core_share", "fit_worker_core_share",
                "mocks_core_share", "processed_min_share", "window_s", "ready_s"):
        out[key] = med([r[key] for r in rows])
    out["lost_total"] = sum(r["lost_total"] for r in rows)
    out["verdict_changes"] = sum(r["verdict_changes"] for r in rows)
    out["verdict_change_ms"] = [ms for r in rows for ms in r.get("verdict_change_ms", [])]
    for key in ("sample_to_write_s", "verdict_change_s", "watcher_age_ms"):
        out[key] = {q: med([r[key][q] for r in rows]) for q in rows[0][key]}
    out["warnings"] = {k: sum(r["warnings"][k] for r in rows) for k in rows[0]["warnings"]}
    out["load_average_1min"] = [r["load_average_1min"] for r in rows]
    out["runs"] = len(rows)
    return out


def run() -> dict:
    env_runs = int(os.environ.get("CDPR_BENCH_FLEET_RUNS", RUNS))
    window_s = float(os.environ.get("CDPR_BENCH_FLEET_WINDOW_S", WINDOW_S))
    WORK_DIR.mkdir(parents=True, exist_ok=True)
    measure(1, window_s=2.0, run_label="-warm")  # calibrates robot01 once (models kept)
    raw: dict[str, list[dict]] = {}
    for run_index in range(env_runs):  # interleaved: a load change hits every N alike
        for n in CPU_NS:
            row = measure(n, window_s=window_s, run_label=f"-r{run_index}")
            raw.setdefault(str(n), []).append(row)
            print(f"fleet N={n} run {run_index}: {_brief(row)}", flush=True)
    scaling = [_median_row(raw[str(n)]) for n in CPU_NS]
    breaking = []
    for n in BREAK_NS:
        row = measure(n, window_s=window_s, run_label="-break")
        print(f"fleet N={n}: {_brief(row)}", flush=True)
        breaking.append(row)
        if not _keeps_up(row):
            break
    else:
        for n in (20, 30):  # every robot at 2x: twice the polls, writes and samples
            row = measure(n, window_s=window_s, speed=2.0, run_label="-break2x")
            print(f"fleet N={n} at 2x: {_brief(row)}", flush=True)
            breaking.append(row)
            if not _keeps_up(row):
                break
    switching = [switching_latency() for _ in range(2)]
    for row in switching:
        print(f"fleet switching N={SWITCHING_ROBOTS}: {_brief(row)}", flush=True)
    return {"scaling": scaling, "breaking": breaking, "raw": raw, "switching": switching[0],
            "switching_more": switching[1:],
            "uptime": subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()}


def _brief(row: dict) -> str:
    s2w, age = row["sample_to_write_s"], row["watcher_age_ms"]
    return (f"gateway {100 * row['gateway_core_share']:.1f} % of a core "
            f"({100 * row['per_robot_core_share']:.2f} %/robot), "
            f"fit worker {100 * row['fit_worker_core_share']:.1f} %, "
            f"loop thread on CPU {100 * row.get('loop_on_cpu_share', 0):.1f} % / waiting for "
            f"a CPU {100 * row.get('loop_runqueue_wait_share', 0):.1f} %, "
            f"mocks {100 * row['mocks_core_share']:.0f} %, "
            f"processed min {100 * row['processed_min_share']:.1f} %, "
            f"lost {row['lost_total']:.0f}, "
            f"s2w p50/p99/max <= {_ms(s2w['p50'])}/{_ms(s2w['p99'])}/{_ms(s2w['max'])} ms, "
            f"watcher age p50/p99/max {age['p50']}/{age['p99']}/{age['max']} ms, "
            f"changes {verdict_changes_text(row)}, "
            f"warnings {row['warnings']}, load {row['load_average_1min']}")


def _ms(value_s: float | None) -> str:
    if value_s is None:
        return "-"
    return "inf" if value_s == float("inf") else f"{1000 * value_s:.0f}"


def _pct(share: float | None) -> str:
    return "-" if share is None else f"{100 * share:.1f} %"


def markdown(result: dict) -> str:
    def row_md(r: dict) -> str:
        s2w, age = r["sample_to_write_s"], r["watcher_age_ms"]
        loads = r["load_average_1min"]
        load = (", ".join(f"{a:.1f}" for a, _ in loads) if isinstance(loads[0], list)
                else f"{loads[0]:.1f}")
        speed = "" if r["speed"] == 1.0 else f" at {r['speed']:g}x"
        return (f"| {r['robots']}{speed} | {_pct(r['gateway_core_share'])} | "
                f"{100 * r['per_robot_core_share']:.2f} % | {_pct(r['fit_worker_core_share'])} | "
                f"{_pct(r['mocks_core_share'])} | {100 * r['processed_min_share']:.1f} % | "
                f"{r['lost_total']:.0f} | {_ms(s2w['p50'])} / {_ms(s2w['p99'])} / "
                f"{_ms(s2w['p999'])} / {_ms(s2w['max'])} | "
                f"{_fmt(age['p50'])} / {_fmt(age['p99'])} / {_fmt(age['p999'])} / "
                f"{_fmt(age['max'])} | {verdict_changes_text(r)} | "
                f"{sum(r['warnings'][k] for k in ('write_late', 'slow_step'))} | {load} |"
                + (f" {_pct(r.get('loop_on_cpu_share'))} / "
                   f"{_pct(r.get('loop_runqueue_wait_share'))} |" if with_sched else ""))

    rows = [*result["scaling"], *result["breaking"]]
    with_sched = any("loop_runqueue_wait_share" in r for r in rows)
    header = ("| robots | gateway CPU (one core) | per robot | fit worker | all mocks | "
              "processed (worst robot) | lost | sample-to-write p50 / p99 / p99.9 / max, "
              "histogram bucket bound (ms) | verdict age at the PLC p50 / p99 / p99.9 / max, "
              "watcher (ms) | verdict changes, count: p50 / p99 / max of written_after_ms (ms) | "
              "late-write warnings | "
              "load average |" + (" loop thread: on a CPU / waiting for one |" if with_sched
                                   else "")
              + "\n| ---: | ---: | ---: | ---: | ---: | ---: | ---: | --- | --- | --- | ---: "
              "| --- |"
              + (" --- |" if with_sched else ""))
    scaling = "\n".join(row_md(r) for r in result["scaling"])
    breaking = "\n".join(row_md(r) for r in result["breaking"])
    runs = result["scaling"][0].get("runs", 1)
    by_n = {r["robots"]: r for r in result["scaling"]}
    sixteen = by_n.get(16)
    verdict = ""
    if sixteen is not None:
        verdict = (f"At 16 robots: {100 * sixteen['per_robot_core_share']:.2f} % of one core per "
                   f"robot (target at most 5 %), {sixteen['lost_total']:.0f} samples lost over "
                   f"{runs} runs; verdict changes (count: p50 / p99 / max ms) "
                   f"{verdict_changes_text(sixteen)} (target p99 <= 75 ms).")
    return f"""## Fleet: one gateway process, N robots at 100 Hz (`bench_fleet`)

One `cdpr-gateway run` with N `[[robots]]`, each a `cdpr-plc-mock serve --scenario
gust-cycles --hours 0.04 --loop --no-program` on its own loopback address, at 1x
(100 samples/s each). Measured over {result['scaling'][0]['window_s']:.0f} s once
every robot is MONITORING; medians of {runs} runs interleaved across N (load
averages listed per run). CPU is `/proc/<pid>/stat` utime + stime over wall time.
Latency: the gateway's own histograms (the upper bound of the bucket holding the
quantile) and an independent pyads watcher on {result['scaling'][-1]['watcher_robots']}
robots (1 at N = 1): at each new heartbeat, `(nSampleCount - 1 - nEvaluatedSeq) x 10 ms` (an upper
bound, quantised to 10 ms). Method: docs/FLEET.md and the module docstring.
Machine: {result.get('machine', '?')}, {result.get('measured_on', '?')}; `uptime` at the end:
`{result.get('uptime', '?')}`.

{header}
{scaling}

{verdict}

{_switching_md(result.get("switching"), result.get("switching_more", []))}

Breaking point search (one run each; past 30 loopback addresses every mock and the
gateway run at 2x, so one robot loads the gateway like two):

{header}
{breaking}

Reproduce: `.venv/bin/python -m benchmarks fleet` (`CDPR_BENCH_FLEET_RUNS`,
`CDPR_BENCH_FLEET_WINDOW_S` to change {RUNS} runs of {WINDOW_S:.0f} s).
"""


def _switching_md(row: dict | None, more: list[dict]) -> str:
    """The switching-verdict runs (``switching_latency``), one sentence each."""
    if row is None:
        return "Verdict changes under load: not measured."
    runs = "; ".join(
        f"{verdict_changes_text(r)} ms, gateway {_pct(r['gateway_core_share'])} of one core, "
        f"{r['lost_total']:.0f} lost, load average {r['load_average_1min'][0]:.0f}-"
        f"{r['load_average_1min'][1]:.0f}" for r in (row, *more))
    return (f"**Verdict changes at {row['robots']} robots, every robot's verdict flipping "
            f"every second** (the torques of `bench_runtime`, method `no-update`, looped; "
            f"{row['window_s']:.0f} s runs), count: p50 / p99 / max of `written_after_ms` "
            f"(target p99 <= 75 ms): {runs}.")


def _fmt(value: float | None) -> str:
    return "-" if value is None else f"{value:.0f}"


if __name__ == "__main__":
    import json

    n = int(sys.argv[1]) if len(sys.argv) > 1 else 4
    print(json.dumps(measure(n, window_s=float(sys.argv[2]) if len(sys.argv) > 2 else 15.0),
                     indent=1))

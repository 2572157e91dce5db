"""Soak test behind ``make soak``: the mock PLC and ``cdpr-gateway run`` for an hour at 100 Hz.

``python -m benchmarks.soak [--duration-s 3600] [--interval-s 60] [--json PATH]`` starts a
mock PLC (ST program, a calm simulated recording replayed with ``--loop``, 1x) and a
gateway on 127.0.0.166, and every interval reports, per process, resident memory (RSS;
the gateway's fit worker counted with it) and CPU share, and, as the PLC sees it through
an independent pyads client, the verdict's lag behind the newest sample (``nSampleCount
- nEvaluatedSeq``, in ms of PLC time), the longest time it saw one heartbeat value, and the
gateway's SamplesProcessed / SamplesLost (OPC-UA). At the end it checks the run: no
sample lost, every unsafe-to-safe change of the verdict made on fresh evidence
(MONITORING/UPDATING, lag within the gate's 50 samples), and the RSS growth after
warm-up. ``tests/reliability/test_soak_short.py`` runs the same :func:`run` for two
minutes in ``make test``.

The processes and observers come from the shared harness (``tools/``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import tempfile
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from plc_mock.process import start_mock
from tools import REPO
from tools.gateway_process import GatewayProcess, opcua_endpoint_of, write_gateway_config
from tools.opcua_flags import FlagPoller
from tools.plc_watcher import PlcWatcher, lag_samples, proceed_after_reset
from tools.process_usage import child_pids, cpu_s, rss_kib
from tools.recordings import calm_recording

__all__ = ["Interval", "markdown", "run"]

SAMPLE_MS = 10.0
MAX_SEQ_LAG = 50  # FB_AnomalyGate nMaxSeqLag


@dataclass(frozen=True)
class Interval:
    """One reporting interval of the soak."""

    elapsed_s: float
    gateway_rss_mib: float
    worker_rss_mib: float
    mock_rss_mib: float
    gateway_cpu_pct: float
    mock_cpu_pct: float
    lag_p50_ms: float
    lag_p99_ms: float
    lag_max_ms: float
    heartbeat_gap_max_ms: float
    samples_processed: int
    samples_lost: int
    safe_share_pct: float
    watcher_errors: int  # failed reads of the observing pyads client (cumulative)


def _rss_mib(pids: list[int]) -> float:
    total = 0
    for pid in pids:
        try:
            total += rss_kib(pid)
        except (ProcessLookupError, FileNotFoundError):
            pass
    return total / 1024


def _interval_figures(views) -> dict:
    lags = np.array([max(0, lag_samples(v)) for v in views
                     if v.heartbeat and v.state in (2, 3)], dtype=float) * SAMPLE_MS
    # The longest time the watcher kept seeing one heartbeat value: a lower bound of the
    # gateway's longest write gap that a stalled observer cannot inflate (a starved
    # watcher just takes fewer looks).
    longest_s, first = 0.0, None
    for previous, view in zip(views, views[1:], strict=False):
        if first is None or view.heartbeat != previous.heartbeat:
            first = view
        else:
            longest_s = max(longest_s, view.wall_s - first.wall_s)
    gap_ms = longest_s * 1000 if len(views) > 1 else float("nan")
    safe = np.mean([v.safe for v in views]) * 100 if views else 0.0
    return dict(lag_p50_ms=float(np.median(lags)) if lags.size else float("nan"),
                lag_p99_ms=float(np.percentile(lags, 99)) if lags.size else float("nan"),
                lag_max_ms=float(lags.max()) if lags.size else float("nan"),
                heartbeat_gap_max_ms=gap_ms, safe_share_pct=float(safe))


def _unsafe_to_safe_without_evidence(views) -> list[str]:
    """Every change from not safe to safe must come with a judged, fresh verdict."""
    bad = []
    for before, after in zip(views, views[1:], strict=False):
        if after.safe and not before.safe:
            if after.state not in (2, 3) or lag_samples(after) > MAX_SEQ_LAG:
                bad.append(f"{after}")
    return bad


def run(duration_s: float = 3600.0, interval_s: float = 60.0, ip: str = "127.0.0.166",
        report=print) -> dict:
    """Soak for ``duration_s`` (after the gateway first says safe); see the module docstring.

    ``report(line)`` gets one line per interval as it happens.
    """
    with tempfile.TemporaryDirectory(prefix="cdpr-soak-") as folder_name:
        folder = Path(folder_name)
        recording = calm_recording(folder, 600, seed=11)
        config = write_gateway_config(folder, plc_ip=ip, ams_net_id=f"{ip}.1.1", opcua_ip=ip)
        intervals: list[Interval] = []
        with GatewayProcess("--config", str(config)) as gateway, \
                start_mock(["--recording", str(recording), "--ip", ip, "--loop"]) as mock, \
                PlcWatcher(mock.ams_net_id, ip, period_s=0.01) as plc, \
                FlagPoller(opcua_endpoint_of(config), period_s=1.0) as flags:
            proceed_after_reset(plc, 120)
            started_s = time.monotonic()
            lost_at_start = flags.samples[-1][1]["SamplesLost"] if flags.samples else 0
            mock_pid = mock.process.pid
            last_s = started_s
            cpu_last = {gateway.pid: cpu_s(gateway.pid), mock_pid: cpu_s(mock_pid)}
            mark = len(plc.views)
            report(f"soak: {duration_s:.0f} s at 1x (100 samples/s), report every "
                   f"{interval_s:.0f} s; gateway pid {gateway.pid}, mock pid {mock_pid}")
            while last_s - started_s < duration_s - 1e-6:
                next_s = min(last_s + interval_s, started_s + duration_s)
                time.sleep(max(0.0, next_s - time.monotonic()))
                now_s = time.monotonic()
                views = plc.views[mark:]
                mark += len(views)
                cpu = {pid: cpu_s(pid) for pid in cpu_last}
                workers = child_pids(gateway.pid)
                latest = flags.samples[-1][1] if flags.samples else {}
                interval = Interval(
                    elapsed_s=round(now_s - started_s, 1),
                    gateway_rss_mib=_rss_mib([gateway.pid]),
                    worker_rss_mib=_rss_mib(workers),
                    mock_rss_mib=_rss_mib([mock_pid]),
                    gateway_cpu_pct=100 * (cpu[gateway.pid] - cpu_last[gateway.pid])
                    / (now_s - last_s),
                    mock_cpu_pct=100 * (cpu[mock_pid] - cpu_last[mock_pid]) / (now_s - last_s),
                    samples_processed=int(latest.get("SamplesProcessed", 0)),
                    samples_lost=int(latest.get("SamplesLost", 0)),
                    watcher_errors=plc.errors,
                    **_interval_figures(views))
                intervals.append(interval)
                cpu_last, last_s = cpu, now_s
                report(" ".join(f"{k}={v:.1f}" if isinstance(v, float) else f"{k}={v}"
                                for k, v in asdict(interval).items()))
            all_views = [v for v in plc.views if v.wall_s >= started_s]
            alive = gateway.process.poll() is None and mock.process.poll() is None
            gateway_warnings = [line for line in gateway.lines
                                if "level=WARNING" in line or "level=ERROR" in line]
        warm = intervals[0]
        last = intervals[-1]
        return {
            "duration_s": duration_s,
            "interval_s": interval_s,
            "intervals": [asdict(i) for i in intervals],
            "samples_lost": last.samples_lost - lost_at_start,
            "unsafe_to_safe_without_evidence": _unsafe_to_safe_without_evidence(all_views),
            "safe_to_unsafe_changes": sum(1 for a, b in zip(all_views, all_views[1:],
                                                             strict=False)
                                          if a.safe and not b.safe),
            "gateway_rss_growth_mib": last.gateway_rss_mib - warm.gateway_rss_mib,
            "worker_rss_growth_mib": last.worker_rss_mib - warm.worker_rss_mib,
            "mock_rss_growth_mib": last.mock_rss_mib - warm.mock_rss_mib,
            "lag_p99_ms_worst_interval": max(i.lag_p99_ms for i in intervals),
            "lag_max_ms": max(i.lag_max_ms for i in intervals),
            "heartbeat_gap_max_ms": max(i.heartbeat_gap_max_ms for i in intervals),
            "processes_alive": alive,
            "gateway_warnings": gateway_warnings[-200:],
            "gateway_warning_count": len(gateway_warnings),
        }


def markdown(result: dict) -> str:
    rows = ["| t (s) | gateway RSS (MiB) | fit worker RSS | mock RSS | gateway CPU % | mock CPU % "
            "| lag p50 / p99 / max (ms) | heartbeat unchanged max (ms) | processed | lost |",
            "| ---: | ---: | ---: | ---: | ---: | ---: | --- | ---: | ---: | ---: |"]
    for i in result["intervals"]:
        rows.append(f"| {i['elapsed_s']:.0f} | {i['gateway_rss_mib']:.1f} | "
                    f"{i['worker_rss_mib']:.1f} | {i['mock_rss_mib']:.1f} | "
                    f"{i['gateway_cpu_pct']:.1f} | {i['mock_cpu_pct']:.1f} | "
                    f"{i['lag_p50_ms']:.0f} / {i['lag_p99_ms']:.0f} / {i['lag_max_ms']:.0f} | "
                    f"{i['heartbeat_gap_max_ms']:.0f} | {i['samples_processed']} | "
                    f"{i['samples_lost']} |")
    rows.append("")
    rows.append(f"Samples lost: {result['samples_lost']}; unsafe-to-safe changes without fresh "
                f"evidence: {len(result['unsafe_to_safe_without_evidence'])}; safe-to-unsafe "
                f"changes (false alarms on calm data): {result['safe_to_unsafe_changes']}; RSS "
                f"growth after the first interval: gateway {result['gateway_rss_growth_mib']:+.1f}"
                f" MiB, fit worker {result['worker_rss_growth_mib']:+.1f} MiB, mock "
                f"{result['mock_rss_growth_mib']:+.1f} MiB. Gateway log warnings/errors: "
                f"{result['gateway_warning_count']}.")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__)
    parser.add_argument("--duration-s", type=float,
                        default=float(os.environ.get("CDPR_SOAK_S", 3600)))
    parser.add_argument("--interval-s", type=float, default=60.0)
    parser.add_argument("--json", type=Path, default=REPO / "build" / "soak.json")
    args = parser.parse_args(argv)

    def interrupted(signum, frame):  # SIGTERM: stop the gateway and the mock on the way out
        raise KeyboardInterrupt

    signal.signal(signal.SIGTERM, interrupted)
    result = run(args.duration_s, args.interval_s, report=lambda line: print(line, flush=True))
    args.json.parent.mkdir(parents=True, exist_ok=True)
    args.json.write_text(json.dumps(result, indent=1))
    print(markdown(result))
    ok = (result["samples_lost"] == 0 and not result["unsafe_to_safe_without_evidence"]
          and result["processes_alive"])
    print(f"soak {'passed' if ok else 'FAILED'}; figures in {args.json}")
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

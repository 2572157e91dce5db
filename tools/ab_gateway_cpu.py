"""A/B of one robot's CPU share: ``cdpr-gateway run`` from two source trees, interleaved.

    git worktree add ../before <commit>
    .venv/bin/python -m tools.ab_gateway_cpu ../before . [--runs 3]

Each run starts the gateway of one tree (that tree first on ``sys.path``, the
editable install's finder dropped, so its ``gateway`` package is the one
imported, also in the fit worker) with the default method, then a fresh
``cdpr-plc-mock serve`` (ST program, 1x, robot at rest), and measures the
gateway's and its fit worker's CPU over 25 s after 15 s of monitoring. The mock
replays the recording of ``bench_runtime`` (calm, then a tension shift switched every
2 s from 50 s on). Runs alternate between the trees, so a machine that
slows down during the comparison slows both. Prints each run and the medians.
Not part of ``make bench``: it compares versions, it does not measure one.
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
from pathlib import Path

from tools.addresses import free_port
from tools.gateway_process import GATEWAY_MAIN, GatewayProcess, write_gateway_config
from tools.process_usage import cpu_share_pct
from tools.recordings import switching_recording

IP = "127.0.0.129"
WARM_UP_S, WINDOW_S = 15.0, 25.0


def _one_run(tree: Path, config: Path, recording: Path, folder: Path) -> float:
    from plc_mock.process import start_mock

    # This tree first on sys.path and the editable install's finder dropped, so the
    # `gateway` imported (also in the fit worker, which inherits sys.path) is the tree's.
    main_code = (f"import sys; sys.path.insert(0, {str(tree)!r}); "
                 "sys.meta_path[:] = [f for f in sys.meta_path "
                 "if '__editable__' not in repr(f)]; "
                 f"import gateway; assert gateway.__file__.startswith({str(tree)!r}), "
                 f"gateway.__file__; {GATEWAY_MAIN}")
    with GatewayProcess("--config", str(config), command=(sys.executable, "-c", main_code),
                        log_path=folder / "gateway.log") as gateway:
        gateway.wait_for_line("event=robot_start", timeout_s=90)
        with start_mock(["--recording", str(recording), "--ip", IP]):
            share = cpu_share_pct(gateway.pid, WARM_UP_S, WINDOW_S)
    if "state=MONITORING" not in gateway.log:
        raise RuntimeError(f"{tree}: the gateway did not reach MONITORING")
    return share


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--runs", type=int, default=3)
    args = parser.parse_args(argv)
    trees = {"before": args.before.resolve(), "after": args.after.resolve()}
    shares: dict[str, list[float]] = {name: [] for name in trees}
    with tempfile.TemporaryDirectory(prefix="ab-gateway-cpu-") as tmp:
        folder = Path(tmp)
        recording = switching_recording(folder, 130.0, switch_from_s=50.0,
                                        switch_period_s=4.0)
        config = write_gateway_config(folder, plc_ip=IP, opcua_ip=IP,
                                      metrics_port=free_port(IP), calibration_s=None,
                                      detector_extra='method = "adaptive"')
        for _ in range(args.runs):
            for name, tree in trees.items():
                shares[name].append(_one_run(tree, config, recording, folder))
                print(f"{name} ({tree}): {shares[name][-1]:.2f} %", flush=True)
    for name, values in shares.items():
        print(f"{name}: median {statistics.median(values):.2f} % of one core "
              f"(runs {', '.join(f'{v:.2f}' for v in values)})")


if __name__ == "__main__":
    main()

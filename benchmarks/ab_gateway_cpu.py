"""A/B of one robot's CPU share: ``cdpr-gateway run`` from two source trees, interleaved.

    git worktree add ../before <commit>
    .venv/bin/python -m benchmarks.ab_gateway_cpu ../before . [--runs 3]

Each run starts the gateway of one tree (that tree first on ``sys.path``, the
editable install's finder dropped, so its ``gateway`` package is the one
imported, also in the fit worker) with the default method, then a fresh
``cdpr-plc-mock serve`` (ST program, 1x, robot at rest), and measures the
gateway's and its fit worker's CPU over 25 s after 15 s of monitoring, as
``bench_poll_paths`` does. Runs alternate between the trees, so a machine that
slows down during the comparison slows both. Prints each run and the medians.
Not part of ``make bench``: it compares versions, it does not measure one.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from benchmarks import bench_runtime

WARM_UP_S = 15.0
WINDOW_S = 25.0


def _start(tree: Path, config: Path, log_path: Path) -> subprocess.Popen:
    code = (f"import sys; sys.path.insert(0, {str(tree)!r}); "
            "sys.meta_path[:] = [f for f in sys.meta_path if '__editable__' not in repr(f)]; "
            f"import gateway; assert gateway.__file__.startswith({str(tree)!r}), gateway.__file__; "
            "from gateway.cli import main; main()")
    with log_path.open("w") as log:
        gateway = subprocess.Popen([sys.executable, "-c", code, "run", "--config", str(config)],
                                   stdout=subprocess.DEVNULL, stderr=log)
    deadline = time.monotonic() + 90
    while "event=robot_start" not in log_path.read_text():
        if gateway.poll() is not None or time.monotonic() > deadline:
            gateway.kill()
            raise RuntimeError(f"{tree}: gateway did not start:\n{log_path.read_text()[-2000:]}")
        time.sleep(0.1)
    return gateway


def _one_run(tree: Path, config: Path, recording: Path, folder: Path) -> float:
    from plc_mock.process import start_mock

    log_path = folder / "gateway.log"
    gateway = _start(tree, config, log_path)
    try:
        with start_mock(["--recording", str(recording), "--ip", bench_runtime.IP]):
            time.sleep(WARM_UP_S)
            cpu0, wall0 = bench_runtime._cpu_s(gateway.pid), time.monotonic()
            time.sleep(WINDOW_S)
            share = 100 * (bench_runtime._cpu_s(gateway.pid) - cpu0) / (time.monotonic() - wall0)
    finally:
        gateway.terminate()
        gateway.wait(30)
    if "state=MONITORING" not in log_path.read_text():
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
        recording = bench_runtime._recording(folder)
        config = bench_runtime._config(folder, bench_runtime._free_port(), "adaptive")
        for _ in range(args.runs):
            for name, tree in trees.items():
                shares[name].append(_one_run(tree, config, recording, folder))
                print(f"{name} ({tree}): {shares[name][-1]:.2f} %", flush=True)
    for name, values in shares.items():
        print(f"{name}: median {statistics.median(values):.2f} % of one core "
              f"(runs {', '.join(f'{v:.2f}' for v in values)})")


if __name__ == "__main__":
    main()

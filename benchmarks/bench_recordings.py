"""Recording reader and writer: speed against the authors' per-line parser, cache, memory.

Writes a 1-hour recording (360,000 lines, with Position and Velocity like the
authors' files; random torques) with ``write_recording``, then times
(medians of several runs, wall and CPU): the reference parser (per line, a
regular expression pulls the fields and ``ast.literal_eval`` reads the
tuple, as the authors did), ``read_recording`` without cache, and with a
warm cache; and checks that both give identical arrays. Peak memory is
measured in a fresh subprocess (its high-water RSS, VmHWM, less that of a
process that only imported the package). With ``CDPR_BENCH_LONG=1`` it also writes and reads a
12-hour file (4.32 million lines).

Run: ``make bench`` or ``.venv/bin/python -m benchmarks recordings``.
"""

from __future__ import annotations

import ast
import datetime as dt
import hashlib
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from gateway.recordings import read_recording, write_recording

SAMPLES_PER_HOUR = 360_000
_REFERENCE_RECORD = re.compile(r"starttime:\s*([-+\d.eE]+)\s*s,\s*Data:\s*(\([^)]*\))")


def reference_parse(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """The authors' way: for each record line a regex, then ast.literal_eval of the tuple."""
    times, torques = [], []
    with open(path, encoding="utf-8", errors="replace") as handle:
        for line in handle:
            if not line.startswith("#"):
                continue
            match = _REFERENCE_RECORD.search(line)
            times.append(float(match.group(1)))
            torques.append(ast.literal_eval(match.group(2)))
    return np.array(times), np.array(torques, dtype=np.float64)


def synthetic_recording(path: Path, hours: float, seed: int = 0) -> dict:
    """Write ``hours`` of random torques like the authors' files; return the write's
    wall and CPU seconds."""
    n = int(round(hours * SAMPLES_PER_HOUR))
    rng = np.random.default_rng(seed)
    time_s = np.arange(n) / 100
    torque = np.round(0.6 + 0.05 * rng.standard_normal((n, 4)), 4)
    position = 1180.7 + 0.001 * rng.standard_normal((n, 4))
    velocity = 0.01 * rng.standard_normal((n, 4))
    cpu_started, wall_started = time.process_time(), time.perf_counter()
    write_recording(path, time_s, torque, 10.0, start_datetime=dt.datetime(2025, 3, 14, 8),
                    position=position, velocity=velocity)
    return {"wall_s": time.perf_counter() - wall_started,
            "cpu_s": time.process_time() - cpu_started}


def timed(function, runs: int) -> dict:
    """Median wall and CPU seconds of ``runs`` calls, and the last result."""
    wall, cpu = [], []
    for _ in range(runs):
        cpu_started, wall_started = time.process_time(), time.perf_counter()
        result = function()
        wall.append(time.perf_counter() - wall_started)
        cpu.append(time.process_time() - cpu_started)
    return {"wall_s": statistics.median(wall), "cpu_s": statistics.median(cpu),
            "runs": runs, "result": result}


def peak_rss_mb(path: Path, cache_dir: Path) -> dict:
    """Peak RSS of a fresh process reading ``path`` (no cache), less an import-only one."""
    # VmHWM, not ru_maxrss: Linux carries ru_maxrss over from the parent through exec.
    probe = (
        "import sys\n"
        "import gateway.recordings as r\n"
        "if sys.argv[1] == 'read':\n"
        "    rec = r.read_recording(sys.argv[2], use_cache=False)\n"
        "status = open('/proc/self/status').read().split('VmHWM:')[1]\n"
        "print(int(status.split()[0]))\n"
    )
    env = {**os.environ, "CDPR_CACHE_DIR": str(cache_dir)}

    def maxrss_kb(mode: str) -> int:
        done = subprocess.run([sys.executable, "-c", probe, mode, str(path)], env=env,
                              capture_output=True, text=True, check=True, timeout=600)
        return int(done.stdout.strip())

    base, read = maxrss_kb("import"), maxrss_kb("read")
    return {"import_only_mb": base / 1024, "read_mb": read / 1024,
            "added_mb": (read - base) / 1024}


def hash_speeds(path: Path) -> dict:
    data = path.read_bytes()
    speeds = {}
    for name in ("sha256", "sha1", "blake2b", "md5"):
        seconds = timed(lambda name=name: hashlib.new(name, data).digest(), 3)["wall_s"]
        speeds[name] = len(data) / seconds / 1e6
    return speeds


def measure_file(path: Path, cache_dir: Path, reference_runs: int, reader_runs: int) -> dict:
    figures: dict = {"bytes": path.stat().st_size}
    recording = read_recording(path, use_cache=False)  # warms the page cache, fills the cache
    figures["samples"] = recording.samples
    output_mb = (recording.time_s.nbytes + recording.torque.nbytes) / 1e6
    figures["output_arrays_mb"] = output_mb
    cold = timed(lambda: read_recording(path, use_cache=False), reader_runs)
    warm = timed(lambda: read_recording(path), reader_runs)
    figures["reader_no_cache"] = {k: v for k, v in cold.items() if k != "result"}
    figures["reader_warm_cache"] = {k: v for k, v in warm.items() if k != "result"}
    figures["peak_rss"] = peak_rss_mb(path, cache_dir)
    if reference_runs:
        reference = timed(lambda: reference_parse(path), reference_runs)
        time_s, torque = reference.pop("result")
        figures["reference"] = reference
        figures["identical_to_reference"] = bool(
            np.array_equal(time_s, recording.time_s) and np.array_equal(torque, recording.torque)
        )
        figures["speedup_wall"] = reference["wall_s"] / cold["wall_s"]
        figures["speedup_cpu"] = reference["cpu_s"] / cold["cpu_s"]
    return figures


def run() -> dict:
    saved = os.environ.get("CDPR_CACHE_DIR")
    with tempfile.TemporaryDirectory(prefix="bench-recordings-") as scratch:
        scratch = Path(scratch)
        os.environ["CDPR_CACHE_DIR"] = str(scratch / "cache")
        try:
            one_hour = scratch / "one_hour.csv"
            result: dict = {"write_1h": synthetic_recording(one_hour, 1.0)}
            result["one_hour"] = measure_file(one_hour, scratch / "cache", 3, 5)
            result["hash_mb_per_s"] = hash_speeds(one_hour)
            if os.environ.get("CDPR_BENCH_LONG") == "1":
                twelve = scratch / "twelve_hours.csv"
                result["write_12h"] = synthetic_recording(twelve, 12.0)
                one_hour.unlink()
                result["twelve_hours"] = measure_file(twelve, scratch / "cache", 0, 3)
        finally:
            if saved is None:
                os.environ.pop("CDPR_CACHE_DIR", None)
            else:
                os.environ["CDPR_CACHE_DIR"] = saved
    return result


def markdown(result: dict) -> str:
    one = result["one_hour"]
    lines = [
        "## Recordings: reading and writing the authors' text format",
        "",
        f"{one['samples']:,} lines ({one['bytes'] / 1e6:.0f} MB, 1 h at 100 Hz, with Position "
        "and Velocity like the authors' files). Wall and CPU seconds are medians "
        f"({one['reference']['runs']} runs of the reference, "
        f"{one['reader_no_cache']['runs']} of the reader). "
        f"Measured {result.get('measured_on', '?')} on {result.get('machine', '?')}; "
        "the machine was shared, so CPU time is the steadier figure.",
        "",
        "| what | wall s | CPU s | speed-up (wall / CPU) |",
        "| --- | ---: | ---: | ---: |",
        f"| reference: per-line regex + `ast.literal_eval` | {one['reference']['wall_s']:.2f} "
        f"| {one['reference']['cpu_s']:.2f} | 1 |",
        f"| `read_recording(use_cache=False)` | {one['reader_no_cache']['wall_s']:.3f} "
        f"| {one['reader_no_cache']['cpu_s']:.3f} "
        f"| {one['speedup_wall']:.0f}x / {one['speedup_cpu']:.0f}x |",
        f"| `read_recording()` warm cache | {one['reader_warm_cache']['wall_s']:.3f} "
        f"| {one['reader_warm_cache']['cpu_s']:.3f} "
        f"| {one['reference']['wall_s'] / one['reader_warm_cache']['wall_s']:.0f}x / "
        f"{one['reference']['cpu_s'] / one['reader_warm_cache']['cpu_s']:.0f}x |",
        f"| `write_recording` (1 h, all fields) | {result['write_1h']['wall_s']:.2f} "
        f"| {result['write_1h']['cpu_s']:.2f} | |",
        "",
        f"Reader and reference give identical arrays: **{one['identical_to_reference']}**. "
        f"Peak RSS of a process reading the file: {one['peak_rss']['read_mb']:.0f} MB, "
        f"{one['peak_rss']['added_mb']:.0f} MB above an import-only process, for "
        f"{one['output_arrays_mb']:.0f} MB of output arrays.",
        "",
        "Content hash (the cache key) over the file: "
        + ", ".join(f"{name} {speed:.0f} MB/s" for name, speed in
                    result["hash_mb_per_s"].items())
        + ". The cache uses SHA-256.",
    ]
    if "twelve_hours" in result:
        twelve = result["twelve_hours"]
        lines += [
            "",
            f"12 h file ({twelve['samples']:,} lines, {twelve['bytes'] / 1e6:.0f} MB, "
            "`CDPR_BENCH_LONG=1`): "
            f"write {result['write_12h']['wall_s']:.1f} s wall / "
            f"{result['write_12h']['cpu_s']:.1f} s CPU; read without cache "
            f"{twelve['reader_no_cache']['wall_s']:.2f} s wall / "
            f"{twelve['reader_no_cache']['cpu_s']:.2f} s CPU; warm cache "
            f"{twelve['reader_warm_cache']['wall_s']:.2f} s; peak RSS "
            f"{twelve['peak_rss']['read_mb']:.0f} MB ({twelve['peak_rss']['added_mb']:.0f} MB "
            f"above import-only) for {twelve['output_arrays_mb']:.0f} MB of output arrays.",
        ]
    lines += ["", "Reproduce: `.venv/bin/python -m benchmarks recordings` "
              "(`CDPR_BENCH_LONG=1` adds the 12 h file)."]
    return "\n".join(lines)

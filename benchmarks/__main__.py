"""Run the benchmarks; see benchmarks/__init__.py."""

from __future__ import annotations

import importlib
import sys
import time
from pathlib import Path

from benchmarks import report

HERE = Path(__file__).resolve().parent


def main(argv: list[str]) -> int:
    known = sorted(p.stem.removeprefix("bench_") for p in HERE.glob("bench_*.py"))
    if argv[:1] in (["-h"], ["--help"], ["--list"]):
        print("usage: python -m benchmarks [NAME ...]  (from the repository root; no NAME: "
              "all of them)\nbenchmarks: " + " ".join(known))
        return 0
    unknown = [name for name in argv if name not in known]
    if unknown:
        print(f"python -m benchmarks: unknown benchmark {unknown[0]!r}; one of: "
              + " ".join(known), file=sys.stderr)
        return 2
    for name in argv or known:
        module = importlib.import_module(f"benchmarks.bench_{name}")
        print(f"== benchmark {name}", flush=True)
        started = time.perf_counter()
        result = module.run()
        report.store(name, module, result, time.perf_counter() - started)
        print(module.markdown(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

"""Run the benchmarks; see benchmarks/__init__.py."""

from __future__ import annotations

import importlib
import json
import os
import platform
import re
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results.json"
DOC = HERE.parent / "docs" / "PERFORMANCE.md"


def machine() -> str:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()} cores, {cpu}, Python {platform.python_version()}, {platform.system()}"


def replace_section(doc: str, name: str, body: str) -> str:
    begin, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    block = f"{begin}\n{body.strip()}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if pattern.search(doc):
        return pattern.sub(lambda _: block, doc)
    return doc.rstrip() + "\n\n" + block + "\n"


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
    names = argv or known
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    doc = DOC.read_text() if DOC.exists() else "# Performance\n"
    for name in names:
        module = importlib.import_module(f"benchmarks.bench_{name}")
        print(f"== benchmark {name}", flush=True)
        started = time.perf_counter()
        result = module.run()
        result["machine"] = machine()
        result["measured_on"] = time.strftime("%Y-%m-%d")
        result["bench_wall_s"] = round(time.perf_counter() - started, 1)
        # Re-read both files: a benchmark runs for minutes while others write theirs.
        results = json.loads(RESULTS.read_text()) if RESULTS.exists() else results
        results[name] = result
        RESULTS.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
        # A benchmark may name the document its figures belong in (DOC, under docs/).
        target = DOC.parent / module.DOC if hasattr(module, "DOC") else DOC
        doc = replace_section(target.read_text() if target.exists() else doc, name,
                              module.markdown(result))
        target.parent.mkdir(exist_ok=True)
        target.write_text(doc)
        print(module.markdown(result), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

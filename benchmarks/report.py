"""Where benchmark results go: ``benchmarks/results.json`` and a marked section of the
document the benchmark names (``docs/PERFORMANCE.md`` unless its module sets ``DOC``).

Every benchmark module has ``run() -> dict`` and ``markdown(result) -> str``;
:func:`store` stamps a result with the machine and the date and writes both places.
"""

from __future__ import annotations

import json
import re
import time
from pathlib import Path
from types import ModuleType

from tools.machine import machine

HERE = Path(__file__).resolve().parent
RESULTS = HERE / "results.json"
DOC = HERE.parent / "docs" / "PERFORMANCE.md"

__all__ = ["DOC", "RESULTS", "machine", "replace_section", "store"]


def replace_section(doc: str, name: str, body: str) -> str:
    """``doc`` with the section between ``<!-- bench:name -->`` and its end mark replaced
    by ``body`` (appended when the marks are missing)."""
    begin, end = f"<!-- bench:{name} -->", f"<!-- /bench:{name} -->"
    block = f"{begin}\n{body.strip()}\n{end}"
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if pattern.search(doc):
        return pattern.sub(lambda _: block, doc)
    return doc.rstrip() + "\n\n" + block + "\n"


def store(name: str, module: ModuleType, result: dict, wall_s: float) -> None:
    """Stamp ``result`` (machine, date, the benchmark's wall time) and write it to
    results.json and to its document's section, rendered by ``module.markdown``."""
    result["machine"] = machine()
    result["measured_on"] = time.strftime("%Y-%m-%d")
    result["bench_wall_s"] = round(wall_s, 1)
    # Read both files afresh: a benchmark runs for minutes while others write theirs.
    results = json.loads(RESULTS.read_text()) if RESULTS.exists() else {}
    results[name] = result
    RESULTS.write_text(json.dumps(results, indent=2, sort_keys=True) + "\n")
    target = DOC.parent / module.DOC if hasattr(module, "DOC") else DOC
    doc = target.read_text() if target.exists() else "# Performance\n"
    target.parent.mkdir(exist_ok=True)
    target.write_text(replace_section(doc, name, module.markdown(result)))

"""Benchmarks behind ``make bench``: they measure the product as it ships.

Each ``benchmarks/bench_*.py`` module defines ``run() -> dict`` (the figures,
JSON-serialisable) and ``markdown(result: dict) -> str`` (its section of
docs/PERFORMANCE.md, or of the document its ``DOC`` names). ``python -m benchmarks
[NAME ...]`` runs them and :mod:`benchmarks.report` writes ``benchmarks/results.json``
and each module's section between its ``<!-- bench:NAME -->`` markers. ``soak`` (the
1-hour run of ``make soak``) follows the same protocol. A benchmark imports the shared
harness (:mod:`tools`), never another benchmark.

Research studies of the detector live in :mod:`studies`; developer tools such as the
A/B of two source trees (:mod:`tools.ab_gateway_cpu`) in :mod:`tools`.
"""

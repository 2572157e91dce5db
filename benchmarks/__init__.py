"""Benchmarks behind ``make bench``.

Each ``benchmarks/bench_*.py`` module defines ``run() -> dict`` (the figures,
JSON-serialisable) and ``markdown(result: dict) -> str`` (its section of
docs/PERFORMANCE.md). ``python -m benchmarks [NAME ...]`` runs them, writes
``benchmarks/results.json`` and replaces each module's section in
docs/PERFORMANCE.md between its ``<!-- bench:NAME -->`` markers.
"""

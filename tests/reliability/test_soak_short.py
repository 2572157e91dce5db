"""The 2-minute version of ``make soak`` (benchmarks/soak.py, the same code), at 1x.

Asserts what must hold however loaded the machine is: no sample lost, no
change from not safe to safe without a judged, fresh verdict, both processes
alive, and RSS growth after the first interval bounded generously (a leak of
the order of the ring per poll, ~14 KiB x 20/s, would be ~30 MiB a minute).
"""

from __future__ import annotations

import pytest

from benchmarks.soak import markdown, run

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]


def test_two_minutes_at_100_hz() -> None:
    result = run(duration_s=120.0, interval_s=20.0, ip="127.0.0.167", report=lambda line: None)
    print("\n" + markdown(result))
    assert result["processes_alive"]
    assert result["samples_lost"] == 0
    assert result["unsafe_to_safe_without_evidence"] == []
    assert result["intervals"][-1]["samples_processed"] > 100 * 100
    assert result["gateway_rss_growth_mib"] < 40
    assert result["mock_rss_growth_mib"] < 40

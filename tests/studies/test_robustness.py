"""studies.robustness on a tiny grid: one row per cell and method, sane fields, the
docs section rewritten in place (no detector performance figures asserted)."""

from __future__ import annotations

import math
from pathlib import Path

import pytest

from gateway.detector import METHODS
from studies import robustness

HOURS = 0.05  # 3 min: paper-09 compressed to two gusts, each followed by calm


@pytest.fixture(scope="module")
def tiny() -> tuple[list[robustness.Cell], list[dict]]:
    cells = [robustness.Cell(family, "paper-09", seed)
             for family in ("baseline", "spin-up-0.3") for seed in (100,)]
    return cells, robustness.run(cells, HOURS, METHODS, workers=1)


def test_one_row_per_cell_and_method_with_sane_fields(tiny) -> None:
    cells, rows = tiny
    assert [(r["family"], r["preset"], r["seed"], r["method"]) for r in rows] == [
        (c.family, c.preset, c.seed, m) for c in cells for m in METHODS]
    for row in rows:
        assert row["hours"] == pytest.approx(HOURS)
        assert row["events"] == 2 and 0 <= row["events_detected"] <= row["events"]
        assert 0.0 <= row["tp_pct"] <= 100.0 and 0.0 <= row["tn_pct"] <= 100.0
        assert row["false_alarms_per_hour"] >= 0.0 and row["refits"] >= 0
        assert row["anomaly_s"] > 0 and row["fault"] is None
        latencies = (row["latency_median_s"], row["latency_p90_s"], row["latency_max_s"])
        if row["events_detected"]:
            assert 0.0 <= latencies[0] <= latencies[1] <= latencies[2]
        else:
            assert latencies == (None, None, None)


def test_fast_gusts_are_the_cells_whose_fan_reaches_half_force_within_half_a_second(tiny) -> None:
    _, rows = tiny
    for row in rows:
        tau_s = 0.3 if row["family"] == "spin-up-0.3" else 1.5
        assert row["half_force_s"] == pytest.approx(-tau_s * math.log(1 - 2**-0.5))
        assert row["fast_gusts"] is (row["family"] == "spin-up-0.3")
        if not row["fast_gusts"]:
            assert row["fast_gust_max_latency_s"] is None
        elif row["events_detected"]:
            assert row["fast_gust_max_latency_s"] == row["latency_max_s"]


def test_summary_pools_every_cell_and_judges_each_target(tiny) -> None:
    _, rows = tiny
    for method in METHODS:
        summary = robustness.summarise(rows, method)
        mine = [r for r in rows if r["method"] == method]
        assert summary["cells"] == 2 and summary["events"] == 4
        assert min(r["tp_pct"] for r in mine) <= summary["pooled_tp_pct"] <= \
            max(r["tp_pct"] for r in mine)
        assert summary["worst_tn_pct"] == min(r["tn_pct"] for r in mine)
        assert set(summary["targets"]) == {
            "every event detected", "pooled TP >= 99 %", "mean TN >= 98 %",
            "TN >= 95 % in every cell", "fast-gust latency <= 1 s"}
        assert all(isinstance(ok, bool) for ok in summary["targets"].values())
    baseline_only = [r for r in rows if r["family"] == "baseline"]
    assert robustness.summarise(baseline_only, "adaptive")["targets"][
        "fast-gust latency <= 1 s"] is None  # no fast gust in the grid: not judged


def test_process_pool_gives_the_same_rows_as_one_process(tiny) -> None:
    cells, rows = tiny
    pooled = robustness.run(cells, HOURS, METHODS, workers=2)
    timing = ("method_wall_s", "cell_wall_s", "simulate_s")
    assert [{k: v for k, v in r.items() if k not in timing} for r in pooled] == \
        [{k: v for k, v in r.items() if k not in timing} for r in rows]


def test_main_writes_json_and_the_marked_docs_section_only(tmp_path: Path, monkeypatch,
                                                           capsys) -> None:
    import json

    doc = tmp_path / "RESULTS.md"
    doc.write_text("# Results\n\nbefore\n\n<!-- robustness -->\nold\n<!-- /robustness -->\n"
                   "\nafter\n")
    monkeypatch.setattr(robustness, "DOC", doc)
    out = tmp_path / "r.json"
    assert robustness.main(["--seeds", "report", "--hours", str(HOURS), "--families",
                            "baseline", "--presets", "paper-09", "--methods", "adaptive,power",
                            "--workers", "1", "--json", str(out), "--write-docs"]) == 0
    result = json.loads(out.read_text())
    assert len(result["rows"]) == 2 * 2  # two report seeds x two methods
    assert result["seeds"] == [1, 2] and result["versions"]["commit"]
    text = doc.read_text()
    assert text.startswith("# Results\n\nbefore\n") and text.endswith("\nafter\n")
    assert "old" not in text and "--seeds report" in text
    assert text.count("| baseline | paper-09 |") == 2  # the docs: one row per adaptive cell
    assert capsys.readouterr().out.count("| baseline | paper-09 |") == 4 + 2  # stdout: all, too


@pytest.mark.parametrize("args, message", [
    (["--seeds", "tune", "--write-docs"], "--seeds report"),
    (["--families", "windy"], "--families: unknown windy"),
    (["--set", "gamma=2"], "--set"),
])
def test_main_refuses_bad_arguments_before_any_work(args: list[str], message: str) -> None:
    with pytest.raises(SystemExit, match=message.replace("-", r"\-")):
        robustness.main(args)

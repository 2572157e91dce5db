"""Scenario presets (the paper's Table 1 and demos) and the `simulate` command."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from plc_mock.cli import main
from plc_mock.scenarios import SCENARIOS, UnknownScenarioError, get_scenario
from plc_mock.simulator import fan_on_intervals, simulate

# Native durations of the paper's tests (Table 1: 12 h unless noted).
PAPER_HOURS = {7: 6.0, 8: 0.75, 10: 2.0, 11: 10.0, 13: 20.0, 14: 3.0}


def test_every_paper_test_and_the_demos_have_a_preset() -> None:
    expected = {f"paper-{k:02d}" for k in range(1, 15)} | {"calm", "gust-cycles", "drift-only"}
    assert set(SCENARIOS) == expected
    for k in range(1, 15):
        scenario = SCENARIOS[f"paper-{k:02d}"]
        assert scenario.paper_test == k
        assert scenario.duration_h == PAPER_HOURS.get(k, 12.0)
        assert scenario.calibration_s == 10.0


@pytest.mark.parametrize("name", sorted(SCENARIOS))
def test_every_preset_generates_and_its_labels_match_its_schedule(name: str) -> None:
    recording = simulate(name, seed=11, hours=0.05)
    assert recording.torque_nm.shape == (18000, 4)
    assert np.all(np.isfinite(recording.torque_nm))
    assert recording.labels == fan_on_intervals(recording.schedule)
    inside = np.zeros(len(recording.time_s), dtype=bool)
    for start_s, end_s in recording.labels:
        inside |= (recording.time_s >= start_s) & (recording.time_s < end_s)
    np.testing.assert_array_equal(recording.fan_level > 0, inside)
    assert all(start_s >= recording.calibration_s for start_s, _ in recording.labels)
    windy = name not in {"paper-02", "calm", "drift-only"}
    assert bool(recording.labels) == windy


def test_type_1_cycles_follow_table_1() -> None:
    run = get_scenario("paper-09").build(seed=0)
    assert run.duration_s == 12 * 3600
    assert len(run.schedule) == 36
    assert all(i.level == 1 and i.end_s - i.start_s == 600 for i in run.schedule)
    assert [i.start_s for i in run.schedule[:3]] == [600, 1800, 3000]  # 10 min on every 20 min
    hourly = get_scenario("paper-06").build(seed=0).schedule
    assert [(i.start_s, i.end_s, i.level) for i in hourly[:2]] == [
        (3600, 7200, 3), (10800, 14400, 3)]  # 1 h on every 2 h, rest first (Fig. 6a)
    alternating = get_scenario("paper-14").build(seed=0).schedule
    assert [i.level for i in alternating] == [1, 3, 1, 3, 1]
    assert all(i.end_s - i.start_s == 1200 for i in alternating)


def test_type_2_rests_then_cycles_in_the_final_block() -> None:
    run = get_scenario("paper-03").build(seed=0)
    assert run.schedule[0].start_s == 10 * 3600  # the last 2 hours
    assert len(run.schedule) == 6 and all(i.level == 1 for i in run.schedule)
    longer = get_scenario("paper-03").build(seed=0, hours=14)
    assert longer.schedule[0].start_s == 12 * 3600  # the block keeps its length, rest grows
    short = get_scenario("paper-03").build(seed=0, hours=1)
    assert short.schedule[0].start_s == 1800  # block = second half, same six gusts
    assert len(short.schedule) == 6
    assert short.schedule[-1].end_s <= 3600


def test_type_3_random_schedules_come_from_the_seed() -> None:
    scenario = get_scenario("paper-13")
    first, again, other = (scenario.build(seed=s).schedule for s in (4, 4, 5))
    assert first == again and first != other
    assert first[0].start_s == 10 * 3600  # variable anomalies in the last 10 hours
    assert {i.level for i in first} <= {1, 2, 3} and len({i.level for i in first}) == 3
    for interval in first[:-1]:
        assert 60 <= interval.end_s - interval.start_s
    only_three = get_scenario("paper-08").build(seed=4).schedule
    assert {i.level for i in only_three} == {3}
    assert only_three[0].start_s == 1800  # anomalies in the last 15 of 45 min


def test_short_hours_compress_type_1_so_gusts_remain() -> None:
    schedule = get_scenario("paper-04").build(seed=0, hours=0.1).schedule
    assert len(schedule) == 2
    assert schedule[-1].end_s < 360  # calm after the last gust


def test_unknown_scenario_and_bad_hours_are_refused() -> None:
    with pytest.raises(UnknownScenarioError, match="known scenarios: paper-01"):
        get_scenario("paper-99")
    for hours in (0, -1.0, float("nan"), float("inf")):
        with pytest.raises(ValueError, match="hours"):
            get_scenario("calm").build(hours=hours)
    with pytest.raises(ValueError, match="calibration"):
        get_scenario("calm").build(hours=5 / 3600)
    with pytest.raises(ValueError, match="inside the 10.0 s calibration"):
        get_scenario("paper-13").build(hours=15 / 3600)


def _cli(*args: str, cwd: Path) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "plc_mock", *args], cwd=cwd, capture_output=True, text=True,
        timeout=120,
    )


def test_simulate_command_writes_a_recording_and_labels_the_reader_accepts(tmp_path: Path) -> None:
    from gateway.recordings import read_labels, read_recording

    result = _cli("simulate", "--scenario", "paper-04", "--out", "x.csv", "--hours", "0.1",
                  cwd=tmp_path)
    assert result.returncode == 0, result.stderr
    assert "paper-04" in result.stdout and "36000 samples" in result.stdout
    recording = read_recording(tmp_path / "x.csv")
    labels = read_labels(tmp_path / "x.log")
    expected = simulate("paper-04", seed=0, hours=0.1)
    np.testing.assert_array_equal(recording.torque, expected.torque_nm)
    np.testing.assert_allclose(recording.time_s, expected.time_s, atol=1e-9)
    assert recording.calibration_s == 10.0
    assert recording.duration_s == 360.0
    assert labels == [tuple(i) for i in expected.labels] and len(labels) == 2


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scenario", "nope", "--out", "x.csv"], "known scenarios"),
        (["--scenario", "calm", "--out", "x.csv", "--hours", "0"], "--hours"),
        (["--scenario", "calm", "--out", "missing/x.csv", "--hours", "0.01"], "missing"),
        (["--scenario", "calm", "--out", "x.log", "--hours", "0.01"], "label log"),
    ],
)
def test_simulate_command_refuses_bad_arguments_clearly(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, args: list[str], message: str
) -> None:
    # In-process through click (the subprocess path is exercised above): fast.
    monkeypatch.chdir(tmp_path)
    result = CliRunner().invoke(main, ["simulate", *args])
    assert result.exit_code == 2
    assert message in result.stderr
    assert not any(tmp_path.iterdir())  # nothing half-written

"""Scoring on hand-made flag sequences whose answers are known."""

import numpy as np
import pytest

from gateway.scoring import flag_intervals, score_flags

PERIOD_S = 0.01


def timeline(duration_s: float) -> np.ndarray:
    return np.arange(int(round(duration_s / PERIOD_S))) * PERIOD_S


def flags_between(time_s, *intervals):
    flags = np.zeros(time_s.shape, dtype=bool)
    for a, b in intervals:
        flags |= (time_s >= a - 1e-9) & (time_s < b - 1e-9)
    return flags


def test_perfect_detector_scores_full_marks():
    t = timeline(600.0)
    labels = [(100.0, 200.0), (300.0, 400.0)]
    score = score_flags(t, flags_between(t, *labels), labels, calibration_s=10.0)
    assert score.tp_pct == pytest.approx(100.0)
    assert score.tn_pct == pytest.approx(100.0)
    assert score.event_recall_pct == pytest.approx(100.0)
    assert score.false_alarms_per_hour == 0.0
    assert [e.latency_s for e in score.events] == pytest.approx([0.0, 0.0])


def test_half_of_anomaly_flagged_gives_half_tp_and_latency():
    t = timeline(600.0)
    labels = [(100.0, 200.0)]
    score = score_flags(t, flags_between(t, (150.0, 200.0)), labels, calibration_s=10.0)
    assert score.tp_pct == pytest.approx(50.0)
    assert score.tn_pct == pytest.approx(100.0)
    assert score.events[0].detected
    assert score.events[0].latency_s == pytest.approx(50.0)


def test_guard_after_anomaly_and_calibration_are_not_scored():
    t = timeline(600.0)
    labels = [(100.0, 200.0)]
    # Flags during calibration and during the 30 s guard only: TN stays perfect.
    flags = flags_between(t, (0.0, 10.0), (100.0, 230.0))
    score = score_flags(t, flags, labels, calibration_s=10.0)
    assert score.tn_pct == pytest.approx(100.0)
    assert score.false_alarms_per_hour == 0.0
    # One more second past the guard counts as false positive time and a false alarm.
    flags = flags_between(t, (100.0, 231.0))
    score = score_flags(t, flags, labels, calibration_s=10.0)
    normal_s = 600.0 - 10.0 - 100.0 - 30.0
    assert score.tn_pct == pytest.approx(100.0 * (normal_s - 1.0) / normal_s)


def test_false_alarms_are_rising_edges_per_hour_of_normal_time():
    t = timeline(3610.0)
    flags = flags_between(t, (100.0, 101.0), (500.0, 502.0), (900.0, 900.5))
    score = score_flags(t, flags, [], calibration_s=10.0)
    assert score.false_alarms_per_hour == pytest.approx(3.0)
    assert score.tp_pct is None and score.event_recall_pct is None
    assert score.tn_pct == pytest.approx(100.0 * (3600.0 - 3.5) / 3600.0)


def test_missed_event_has_no_latency_and_lowers_recall():
    t = timeline(600.0)
    labels = [(100.0, 150.0), (300.0, 350.0)]
    score = score_flags(t, flags_between(t, (300.5, 350.0)), labels, calibration_s=10.0)
    assert score.event_recall_pct == pytest.approx(50.0)
    assert not score.events[0].detected and score.events[0].latency_s is None
    assert score.events[1].latency_s == pytest.approx(0.5)


def test_flag_raised_before_onset_counts_as_zero_latency():
    t = timeline(300.0)
    labels = [(100.0, 150.0)]
    score = score_flags(t, flags_between(t, (90.0, 150.0)), labels, calibration_s=10.0)
    assert score.events[0].latency_s == pytest.approx(0.0)


def test_flag_intervals_are_closed_and_sample_exact():
    t = timeline(10.0)
    flags = flags_between(t, (1.0, 2.0), (5.0, 5.03))
    assert np.allclose(flag_intervals(t, flags), [(1.0, 1.99), (5.0, 5.02)])
    assert flag_intervals(t, np.zeros_like(flags)) == []
    assert np.allclose(flag_intervals(t, np.ones_like(flags)), [(0.0, 9.99)])


def test_mismatched_shapes_and_inverted_labels_are_refused():
    t = timeline(10.0)
    with pytest.raises(ValueError, match="equally long"):
        score_flags(t, np.zeros(3, dtype=bool), [], calibration_s=0.0)
    with pytest.raises(ValueError, match="does not end after"):
        score_flags(t, np.zeros_like(t, dtype=bool), [(5.0, 4.0)], calibration_s=0.0)

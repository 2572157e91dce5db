"""Which models a RobotPipeline keeps: probation on fresh data, the save policy, the refit
bound and Recalibrate (docs/RUNTIME.md, "Which models are kept"). No network.

Torques come from the simulator (plc_mock.simulator, the physics the mock PLC replays),
model files are real, fits run inline (conftest.InlineExecutor) so a test knows when
each is done.
"""

from __future__ import annotations

import dataclasses
import logging
from functools import cache

import numpy as np
import pytest

from gateway.detector import RefitRequest, load_detector, save_detector
from gateway.detector.model import windows
from gateway.errors import RecalibrationRefused
from gateway.runtime.models import model_path
from gateway.runtime.pipeline import RobotPipeline
from gateway.status import DetectorState
from plc_mock.simulator import FanInterval, simulate_schedule
from tools.noise import coloured

from .conftest import BATCH, PARAMS, Feeder, InlineExecutor

RATE = 100  # samples per second
OFFSET = np.array([0.08, -0.08, 0.08, -0.08])  # tension moved between cables, N·m


@cache
def recording(schedule: tuple[FanInterval, ...], duration_s: float, seed: int) -> np.ndarray:
    return simulate_schedule(list(schedule), duration_s, PARAMS.calibration_s,
                             seed=seed).torque_nm


def span(torque: np.ndarray, start_s: float, length_s: float) -> np.ndarray:
    return torque[int(start_s * RATE): int((start_s + length_s) * RATE)]


class Run:
    """A pipeline fed in chunks, with the signal time of every output."""

    def __init__(self, pipeline: RobotPipeline, torque: np.ndarray) -> None:
        self.pipeline, self.torque = pipeline, torque
        self.feeder = Feeder(pipeline)
        self.position_s = 0.0
        self.times: list[float] = []

    def until(self, end_s: float, step_s: float = 0.5, stop_id: int = 1, shift=0.0,
              every=None) -> list:
        outputs = []
        while self.position_s < end_s - 1e-9:
            length = min(step_s, end_s - self.position_s)
            part = span(self.torque, self.position_s, length) + shift
            out = self.feeder.feed(part, stop_id=stop_id)
            self.times += [self.position_s + i * BATCH / RATE for i in range(len(out))]
            outputs += out
            self.position_s += length
            if every is not None:
                every(self.position_s)
        return outputs

    def outputs_between(self, start_s: float, end_s: float) -> list:
        return [o for t, o in zip(self.times, self.feeder.outputs, strict=True)
                if start_s <= t < end_s]


@pytest.fixture
def make(tmp_path):
    def make(**kwargs) -> RobotPipeline:
        return RobotPipeline("cdpr1", PARAMS, InlineExecutor(), tmp_path / "models", **kwargs)
    return make


def saved_model_file(make, torque: np.ndarray, tmp_path) -> bytes:
    """Calibrate stop 1 on the first seconds of ``torque`` and return its saved file."""
    run = Run(make(), torque)
    run.until(12.0)
    path = model_path(tmp_path / "models", "cdpr1", 1)
    assert path.is_file(), "a calm stop's model was not saved"
    return path.read_bytes()


# ------------------------------------------------------------------------------ probation

CALM = ()


@pytest.mark.parametrize("factor", [2.0, 5.0])
def test_a_model_whose_threshold_is_too_high_fails_probation(make, tmp_path, caplog, factor):
    """Thresholds the model file's plausibility bound lets through (x 1e6 is refused
    on load: tests/gateway/detector/test_modelfile.py) are caught on fresh data."""
    torque = recording(CALM, 70.0, 11)
    saved_model_file(make, torque, tmp_path)
    path = model_path(tmp_path / "models", "cdpr1", 1)
    detector = load_detector(path, PARAMS)  # resume: a saveable state
    detector.model_ = dataclasses.replace(detector.model_,
                                          threshold=detector.model_.threshold * factor)
    save_detector(detector, path)

    caplog.set_level(logging.INFO, logger="gateway.runtime")
    restarted = make()
    assert restarted.load_models() == [1]
    run = Run(restarted, torque)
    run.position_s = 15.0
    outputs = run.until(30.0)
    # Everything looks calm to a threshold too high: only the check on its calibration's
    # distances refuses it.
    assert not any(o.status.anomaly for o in outputs)
    assert "event=model_check_failed robot=cdpr1 stop=1 reason='threshold" in caplog.text
    assert not any(o.status.safe_to_proceed for o in outputs)
    # The refused model's wind tests find the stop calm: it calibrates afresh after guard_s.
    later = run.until(60.0)
    assert restarted.model_updates == 1
    assert later[-1].status.safe_to_proceed
    assert restarted.stops[1].detector.threshold_ < 2.0 * detector.model_.threshold / factor


def test_a_model_too_wide_for_its_stop_fails_probation(make, tmp_path, caplog):
    torque = recording(CALM, 40.0, 12)
    saved_model_file(make, torque, tmp_path)
    path = model_path(tmp_path / "models", "cdpr1", 1)
    detector = load_detector(path, PARAMS)  # resume: a saveable state
    detector.model_ = dataclasses.replace(detector.model_, scale=detector.model_.scale * 3.0)
    save_detector(detector, path)

    caplog.set_level(logging.INFO, logger="gateway.runtime")
    restarted = make()
    restarted.load_models()
    run = Run(restarted, torque)
    run.position_s = 15.0
    outputs = run.until(30.0)
    assert "event=model_check_failed robot=cdpr1 stop=1 reason='median window distance" \
        in caplog.text
    assert not any(o.status.safe_to_proceed for o in outputs)


@pytest.mark.parametrize("noise", ["drive", "ar1"])
@pytest.mark.parametrize("seed", [21, 22, 23, 24])
def test_a_correct_model_passes_probation_on_fresh_calm_data(make, tmp_path, caplog, seed,
                                                             noise):
    torque = recording(CALM, 80.0, seed)
    if noise == "ar1":
        torque = coloured(torque, seed)
    saved_model_file(make, torque, tmp_path)
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    restarted = make()
    restarted.load_models()
    run = Run(restarted, torque)
    run.position_s = 60.0  # fresh data, long after the calibration
    outputs = run.until(80.0)
    assert "event=model_trusted robot=cdpr1 stop=1" in caplog.text, caplog.text
    assert restarted.model_updates == 0
    assert outputs[-1].status.safe_to_proceed


# ------------------------------------------------------------------------------ saving

def test_a_new_model_is_saved_only_after_a_stretch_calm_by_every_test(make, tmp_path):
    gust = FanInterval(PARAMS.calibration_s + 0.2, 30.0, 2)  # right after the calibration
    torque = recording((gust,), 90.0, 31)
    path = model_path(tmp_path / "models", "cdpr1", 1)
    run = Run(make(), torque)
    saved_at = []
    run.until(90.0, every=lambda t: saved_at.append(t) if path.is_file() else None)
    assert saved_at, "never saved"
    guard_s = PARAMS.guard_s
    # not from the gust, nor from the guard time after its last anomaly
    flagged = [t for t, o in zip(run.times, run.feeder.outputs, strict=True) if o.status.anomaly]
    probation_s = run.pipeline.probation_samples / RATE
    assert flagged and flagged[0] < PARAMS.calibration_s + probation_s  # before any calm stretch
    assert saved_at[0] > flagged[-1] + guard_s


def inject_refit(run: Run, threshold_scale: float) -> None:
    """Post a drift refit on the stop's last calibration_s of samples, as the detector
    would, with ``threshold_scale`` standing in for data that gives a larger threshold."""
    recent = span(run.torque, run.position_s - PARAMS.calibration_s, PARAMS.calibration_s)
    detector = run.pipeline.stops[1].detector
    params = dataclasses.replace(PARAMS, threshold_scale=threshold_scale)
    detector.pending_refit = RefitRequest(detector.n_seen_ - 1, "drift",
                                          windows(recent, PARAMS.M).copy(), params)
    detector.state_ = DetectorState.UPDATING


def test_a_refit_above_the_bound_is_discarded_and_one_within_it_is_saved_once_confirmed(
        make, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    torque = recording(CALM, 60.0, 41)
    pipeline = make()
    run = Run(pipeline, torque)
    run.until(12.0)
    path = model_path(tmp_path / "models", "cdpr1", 1)
    original = path.read_bytes()
    threshold = pipeline.stops[1].detector.threshold_

    inject_refit(run, threshold_scale=3.0)
    run.until(24.0)
    assert "event=refit_discarded robot=cdpr1 stop=1 kind=drift" in caplog.text
    assert pipeline.stops[1].detector.threshold_ == threshold
    assert pipeline.stops[1].detector.refits_ == 0

    inject_refit(run, threshold_scale=1.0)
    run.until(24.1)
    assert pipeline.stops[1].detector.refits_ == 1
    assert path.read_bytes() == original  # installed, not saved yet
    run.until(40.0)
    assert path.read_bytes() != original
    assert load_detector(path, PARAMS).refits_ == 1


# ------------------------------------------------------------------------------ Recalibrate

def test_recalibrate_before_any_stop_is_refused(make):
    with pytest.raises(RecalibrationRefused, match="no stop visited"):
        make().request_recalibration("op")


def test_recalibrate_on_a_calm_stop_keeps_the_old_model_until_the_new_one_passes(
        make, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    torque = recording(CALM, 60.0, 51)
    pipeline = make()
    run = Run(pipeline, torque)
    run.until(20.0)
    path = model_path(tmp_path / "models", "cdpr1", 1)
    old_file = path.read_bytes()
    answer = pipeline.request_recalibration("op")
    assert answer.startswith("accepted:"), answer
    before_pass = []
    run.until(40.0, step_s=0.1, every=lambda t: before_pass.append(path.read_bytes() == old_file)
              if "event=recalibrated " not in caplog.text else None)
    assert "event=recalibration_requested robot=cdpr1 stop=1 user=op" in caplog.text
    assert "event=recalibration_check robot=cdpr1 stop=1 user=op" in caplog.text
    assert "event=recalibrated robot=cdpr1 stop=1" in caplog.text
    assert before_pass and all(before_pass)  # the old file stayed through the new one's check
    assert path.read_bytes() != old_file  # then the new model was saved
    checking = [o for o in run.outputs_between(20.0, 40.0)
                if o.status.state == DetectorState.CALIBRATING]
    # never safe while checked (the batch that completes the check is judged by it)
    assert (len(checking) + 1) * BATCH >= pipeline.probation_samples
    assert not any(o.status.safe_to_proceed for o in checking)
    assert run.feeder.outputs[-1].status.safe_to_proceed


def test_a_recalibrated_model_that_fails_its_check_gives_the_old_model_back(
        make, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    torque = recording(CALM, 60.0, 52)
    pipeline = make()
    run = Run(pipeline, torque)
    run.until(20.0)
    path = model_path(tmp_path / "models", "cdpr1", 1)
    old_file = path.read_bytes()
    old_model = pipeline.stops[1].detector.model_
    pipeline.request_recalibration("op")
    while "event=recalibration_check" not in caplog.text:
        assert run.position_s < 40.0, "the recalibration never started"
        run.until(run.position_s + 0.05)
    run.until(run.position_s + 3.0, shift=OFFSET)  # the new model meets data it does not fit
    assert "action=kept_old_model" in caplog.text
    assert pipeline.stops[1].detector.model_ is old_model
    assert path.read_bytes() == old_file


# Calm, a gust (the operator calls 3 s into it), calm, a second gust.
FIRST_GUST, SECOND_GUST = FanInterval(20.0, 45.0, 2), FanInterval(110.0, 135.0, 2)


def test_recalibrate_in_a_gust_waits_for_calm_and_the_next_gust_is_flagged(make, caplog):
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    torque = recording((FIRST_GUST, SECOND_GUST), 150.0, 61)
    pipeline = make()
    run = Run(pipeline, torque)
    run.until(FIRST_GUST.start_s + 3.0)
    answer = pipeline.request_recalibration("op")
    assert answer.startswith("deferred:"), answer
    fit_at = []
    run.until(150.0, every=lambda t: fit_at.append(t) if not fit_at
              and "event=recalibration_fit" in caplog.text else None)
    assert fit_at and fit_at[0] > FIRST_GUST.end_s + PARAMS.guard_s
    assert "event=recalibrated robot=cdpr1 stop=1" in caplog.text
    inside = run.outputs_between(SECOND_GUST.start_s + 1.0, SECOND_GUST.end_s)
    assert any(o.status.anomaly for o in inside)
    assert not any(o.status.safe_to_proceed for o in inside)


def test_a_deferred_recalibrate_expires_if_the_stop_never_calms(make, tmp_path, caplog):
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    torque = recording((FIRST_GUST, SECOND_GUST), 150.0, 61)
    pipeline = make(recalibrate_timeout_s=15.0)
    run = Run(pipeline, torque)
    run.until(FIRST_GUST.start_s + 3.0)
    path = model_path(tmp_path / "models", "cdpr1", 1)
    old_file = path.read_bytes()
    old_model = pipeline.stops[1].detector.model_
    assert pipeline.request_recalibration("op").startswith("deferred:")
    run.until(FIRST_GUST.end_s)
    assert "event=recalibration_expired robot=cdpr1 stop=1 user=op" in caplog.text
    assert "event=recalibration_fit" not in caplog.text
    assert pipeline.stops[1].detector.model_ is old_model
    assert path.read_bytes() == old_file


# A gateway restarted while the wind blows: the loaded model meets the gust.
EARLY_GUST, LATE_GUST = FanInterval(0.5, 32.0, 2), FanInterval(92.0, 112.0, 2)


def test_a_model_refused_in_a_gust_is_checked_again_once_calm_not_replaced_by_wind(
        make, tmp_path, caplog):
    saved_model_file(make, recording(CALM, 20.0, 71), tmp_path)
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    restarted = make()
    restarted.load_models()
    run = Run(restarted, recording((EARLY_GUST, LATE_GUST), 115.0, 72))
    run.until(115.0)
    assert "action=recalibrate_when_calm_or_check_again" in caplog.text
    assert "event=model_check_again robot=cdpr1 stop=1" in caplog.text
    assert "event=model_trusted robot=cdpr1 stop=1" in caplog.text
    assert restarted.model_updates == 0  # nothing was fitted on the gust
    for gust in (EARLY_GUST, LATE_GUST):
        assert not any(o.status.safe_to_proceed
                       for o in run.outputs_between(gust.start_s + 2.0, gust.end_s))
    assert any(o.status.anomaly for o in run.outputs_between(LATE_GUST.start_s, LATE_GUST.end_s))

"""FittedState: everything a detector fitted, carried whole to a new stream and a model file."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from gateway.detector import (
    METHODS,
    Detector,
    DetectorError,
    DetectorState,
    FittedState,
    load_detector,
    params_for,
    save_detector,
)
from gateway.detector.engine import FITTED_ATTRIBUTES

from .conftest import make_signal

STEP_AT_S = 20.0
CALIBRATION = make_signal(8.0, seed=5)
# a permanent shift of 1 mN·m between opposite cables: the onset test flags it, the
# moving average does not (test_the_step_is_seen_by_the_onset_test_only)
STEPPED = make_signal(30.0, seed=6, offsets=((STEP_AT_S, 0.001),))
# one of each kind of fitted part: adaptive (calm and onset tests), paper (clean
# windows), power (norm model), and the onset test on another method
VARIANTS = [("adaptive", {}), ("paper", {}), ("no-update", {}), ("power", {}),
            ("paper", {"onset_threshold": 5.0})]


def calibrated(method: str = "adaptive", **kw) -> Detector:
    detector = Detector(params_for(method, calibration_s=4.0, **kw))
    detector.process(CALIBRATION)
    assert detector.state_ == DetectorState.MONITORING
    return detector


def flagged_s(verdicts: np.ndarray) -> float | None:
    rows = np.flatnonzero(verdicts["anomaly"])
    return rows[0] / 100 if rows.size else None


def same(a: object, b: object) -> bool:
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        return isinstance(a, np.ndarray) and isinstance(b, np.ndarray) and \
            a.shape == b.shape and np.array_equal(a, b)
    return a is b or a == b


@pytest.mark.parametrize(("method", "kw"), VARIANTS)
def test_every_part_calibration_fits_is_in_the_fitted_state(method, kw):
    """A part added to the calibration but not to FittedState would be lost on a
    gap, a re-arrival and a restart: this fails first."""
    assert set(FITTED_ATTRIBUTES) == {f.name for f in dataclasses.fields(FittedState)}
    detector = Detector(params_for(method, calibration_s=4.0, **kw))
    before = dict(vars(detector))
    detector._fit_calibration(CALIBRATION[:400])
    fitted = {name for name, value in vars(detector).items()
              if name not in before or not same(value, before[name])}
    assert fitted, "calibration set nothing"
    assert fitted <= set(FITTED_ATTRIBUTES.values()), fitted - set(FITTED_ATTRIBUTES.values())
    # and nothing model-like hides anywhere else after a whole run with refits
    detector = calibrated(method, **kw)
    detector.process(make_signal(40.0, seed=2, drift_nm_per_h=1.0))
    for name, value in vars(detector).items():
        if dataclasses.is_dataclass(value) and name not in ("params", "pending_refit"):
            assert name in FITTED_ATTRIBUTES.values(), name


def test_the_step_is_seen_by_the_onset_test_only():
    """Control for the tests below: they show the onset test is there by this step."""
    assert STEP_AT_S <= flagged_s(calibrated().process(STEPPED)) <= STEP_AT_S + 0.75
    assert flagged_s(calibrated(onset_threshold=0.0).process(STEPPED)) is None


@pytest.mark.parametrize("carry", ["from_fitted", "save_and_load"])
def test_a_new_stream_keeps_every_sub_test(carry, tmp_path):
    old = calibrated()
    if carry == "from_fitted":
        new = Detector.from_fitted(old.params, old.fitted_state(), refit="async")
        assert new.refit == "async"
        for attribute in FITTED_ATTRIBUTES.values():
            assert getattr(new, attribute) is getattr(old, attribute), attribute
    else:
        save_detector(old, tmp_path / "m.npz")
        new = load_detector(tmp_path / "m.npz", old.params, resume=False)
    assert new.model_ is not None and new.roughness_ is not None and new.onset_ is not None
    verdicts = new.process(STEPPED)
    refill = new._history_needed
    assert (verdicts["state"][:refill] == DetectorState.CALIBRATING).all()
    assert not verdicts["safe"][:refill].any()
    assert verdicts["safe"][refill:int(STEP_AT_S * 100)].all()
    assert STEP_AT_S <= flagged_s(verdicts) <= STEP_AT_S + 0.75


@pytest.mark.parametrize("carry", ["from_fitted", "save_and_load"])
def test_the_paper_methods_refit_data_is_carried(carry, tmp_path):
    old = calibrated("paper")
    old.process(make_signal(3.0, seed=8))
    assert old._clean_windows.shape[0] == old._clean_capacity()
    if carry == "from_fitted":
        new = Detector.from_fitted(old.params, old.fitted_state())
    else:
        save_detector(old, tmp_path / "m.npz")
        new = load_detector(tmp_path / "m.npz", resume=False)
    np.testing.assert_array_equal(new._clean_windows, old._clean_windows)
    assert new.refits_ == old.refits_


def test_from_fitted_refuses_a_state_that_does_not_fit_the_parameters():
    adaptive, paper = calibrated("adaptive"), calibrated("paper")
    with pytest.raises(DetectorError, match="calm test .* has one"):
        Detector.from_fitted(paper.params, adaptive.fitted_state())
    with pytest.raises(DetectorError, match="calm test .* has none"):
        Detector.from_fitted(adaptive.params, paper.fitted_state())
    with pytest.raises(DetectorError, match="needs a NormModel"):
        Detector.from_fitted(params_for("power", calibration_s=4.0), paper.fitted_state())
    with pytest.raises(DetectorError, match="not calibrated"):
        Detector(adaptive.params).fitted_state()
    unfitted = FittedState.unfitted(adaptive.params)
    with pytest.raises(DetectorError, match="needs a GmmModel, the state has NoneType"):
        Detector.from_fitted(adaptive.params, unfitted)


def test_reset_forgets_every_fitted_part():
    detector = calibrated()
    detector.reset()
    unfitted = FittedState.unfitted(detector.params)
    for name, attribute in FITTED_ATTRIBUTES.items():
        assert same(getattr(detector, attribute), getattr(unfitted, name)), attribute
    assert detector.state_ == DetectorState.CALIBRATING
    with pytest.raises(DetectorError):
        detector.fitted_state()


def test_every_method_round_trips_its_fitted_state(tmp_path):
    for method in METHODS:
        old = calibrated(method)
        save_detector(old, tmp_path / f"{method}.npz")
        new = load_detector(tmp_path / f"{method}.npz", old.params, resume=False)
        a, b = old.fitted_state(), new.fitted_state()
        for field in dataclasses.fields(FittedState):
            x, y = getattr(a, field.name), getattr(b, field.name)
            if dataclasses.is_dataclass(x):
                assert type(x) is type(y)
                for sub in dataclasses.fields(x):
                    assert same(getattr(x, sub.name), getattr(y, sub.name)), (method, sub.name)
            else:
                assert same(x, y), (method, field.name)

"""The contract every detector method keeps: streaming == batch, causal,
seeded, save/load round trip, FAULT (never safe) on degenerate input."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from gateway.detector import (
    METHODS,
    CalibrationError,
    Detector,
    DetectorState,
    ModelFileError,
    load_detector,
    params_for,
    save_detector,
)

from .conftest import make_signal

# short calibration and hold-offs so that refits and re-baselines happen in
# a 60-s signal; K_max/max_iter small to keep the suite fast
FAST = dict(calibration_s=4.0, K_max=2, max_iter=30, refit_holdoff_s=3.0,
            rebaseline_calm_s=6.0, guard_s=3.0)
SIGNAL = make_signal(60.0, seed=3, drift_nm_per_h=0.5, winds=((20.0, 30.0, 2.0),),
                     offsets=((30.0, 0.004),))


def detector(method: str, **kw) -> Detector:
    return Detector(params_for(method, **{**FAST, **kw}))


def assert_same(a: np.ndarray, b: np.ndarray) -> None:
    for name in ("index", "anomaly", "safe", "state", "refits"):
        np.testing.assert_array_equal(a[name], b[name], err_msg=name)
    np.testing.assert_allclose(a["relative_distance"], b["relative_distance"], rtol=1e-12,
                               equal_nan=True)
    np.testing.assert_allclose(a["motor_contribution"], b["motor_contribution"], rtol=1e-5,
                               atol=1e-6, equal_nan=True)


@pytest.fixture(scope="module")
def batch_verdicts():
    return {m: detector(m).process(SIGNAL) for m in METHODS}


@pytest.mark.parametrize("method", METHODS)
@settings(max_examples=8, deadline=None,
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(cuts=st.lists(st.integers(min_value=1, max_value=SIGNAL.shape[0] - 1), max_size=12))
def test_streaming_equals_batch(method, cuts, batch_verdicts):
    d = detector(method)
    bounds = [0, *sorted(set(cuts)), SIGNAL.shape[0]]
    parts = [d.process(SIGNAL[a:b]) for a, b in zip(bounds[:-1], bounds[1:], strict=True)]
    assert_same(np.concatenate(parts), batch_verdicts[method])


@pytest.mark.parametrize("method", METHODS)
def test_one_sample_at_a_time_equals_batch(method, batch_verdicts):
    d = detector(method)
    stop = 1500  # past calibration and into monitoring, one call per sample
    rows = [d.process(SIGNAL[k]) for k in range(stop)]
    rows.append(d.process(SIGNAL[stop:]))
    assert_same(np.concatenate(rows), batch_verdicts[method])
    verdict = detector(method).process_one(SIGNAL[0])
    assert verdict.state == DetectorState.CALIBRATING and not verdict.safe


@pytest.mark.parametrize("method", METHODS)
def test_causal_future_samples_never_change_past_verdicts(method, batch_verdicts):
    cut = 2500
    changed = SIGNAL.copy()
    changed[cut:] += np.random.default_rng(9).normal(0.0, 0.05, changed[cut:].shape)
    verdicts = detector(method).process(changed)
    assert_same(verdicts[:cut], batch_verdicts[method][:cut])
    assert not np.array_equal(verdicts["relative_distance"][cut:],
                              batch_verdicts[method]["relative_distance"][cut:])


@pytest.mark.parametrize("method", METHODS)
def test_seeded_reproducibility(method, batch_verdicts):
    assert_same(detector(method).process(SIGNAL), batch_verdicts[method])


@pytest.mark.parametrize("method", METHODS)
def test_save_load_round_trip_resumes_exactly(method, batch_verdicts, tmp_path):
    d = detector(method)
    head = d.process(SIGNAL[:1800])
    save_detector(d, tmp_path / "model.npz")
    loaded = load_detector(tmp_path / "model.npz", params=d.params)
    tail = loaded.process(SIGNAL[1800:])
    assert_same(np.concatenate((head, tail)), batch_verdicts[method])


@pytest.mark.parametrize("method", METHODS)
def test_load_refuses_other_parameters_and_versions(method, tmp_path):
    d = detector(method)
    d.process(SIGNAL[:600])
    path = tmp_path / "model.npz"
    save_detector(d, path)
    with pytest.raises(ModelFileError, match="model.npz.*S: file 100 vs wanted 50"):
        load_detector(path, params=params_for(method, **{**FAST, "S": 50}))
    content = dict(np.load(path))
    content["format_version"] = np.array(99)
    np.savez(tmp_path / "future.npz", **content)
    with pytest.raises(ModelFileError, match="future.npz: model format version 99"):
        load_detector(tmp_path / "future.npz")
    with pytest.raises(ModelFileError, match="not calibrated"):
        save_detector(detector(method), path)


@pytest.mark.parametrize("method", METHODS)
def test_model_only_load_refills_history_before_it_is_safe(method, tmp_path):
    d = detector(method, refit_holdoff_s=30.0, rebaseline_calm_s=30.0)
    d.process(SIGNAL[:600])
    save_detector(d, tmp_path / "m.npz")
    fresh = load_detector(tmp_path / "m.npz", resume=False)
    v = fresh.process(SIGNAL[600:3000])
    calibrating = v["state"] == DetectorState.CALIBRATING
    assert calibrating[0] and not v["safe"][calibrating].any()
    assert (v["state"][~calibrating] != DetectorState.CALIBRATING).all()
    assert calibrating.sum() == fresh._history_needed  # not the onset test's longer span
    # once the history is refilled (and the onset test's span, which sits out
    # until then), the model gives the verdicts the saved detector would have
    # given, until either refits
    saved_refits = d.refits_
    original = d.process(SIGNAL[600:3000])
    onset_span = fresh.onset_.span if fresh.onset_ is not None else 0
    refilled = np.arange(v.shape[0]) >= max(calibrating.sum(), onset_span)
    same_model = refilled & (v["refits"] == 0) & (original["refits"] == saved_refits)
    assert same_model.sum() > 100
    np.testing.assert_allclose(v["relative_distance"][same_model],
                               original["relative_distance"][same_model], rtol=1e-9)


@pytest.mark.parametrize("method", METHODS)
def test_non_finite_samples_give_fault_and_never_safe(method):
    x = SIGNAL[:2500].copy()
    x[1200, 2] = np.nan
    x[1500] = np.inf
    v = detector(method).process(x)
    assert v["safe"][:400].sum() == 0  # calibrating
    assert v["safe"][400:1200].any()
    for k in (1200, 1500):
        assert v["state"][k] == DetectorState.FAULT
        assert v["anomaly"][k] and not v["safe"][k]
    fault = v["state"] == DetectorState.FAULT
    assert not v["safe"][fault].any()
    assert fault[1500:1600].all()
    assert not fault[-100:].any()  # recovers once the bad samples left every window
    if not detector(method).params.updates:  # same verdicts as without the bad samples
        clean = detector(method).process(SIGNAL[:2500])
        assert_same(v[-100:], clean[-100:])


@pytest.mark.parametrize("method", METHODS)
def test_frozen_feed_is_a_fault(method):
    x = SIGNAL[:2500].copy()
    x[1200:1500] = x[1199]
    v = detector(method).process(x)
    assert (v["state"][1300:1500] == DetectorState.FAULT).all()
    assert not v["safe"][1300:1500].any()


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize(
    ("damage", "message"),
    [
        ("nan", "non-finite"),
        ("constant", "motor 2 torque is constant"),
        ("short", "lengthen calibration_s"),
    ],
)
def test_degenerate_calibration_latches_fault_with_a_clear_error(method, damage, message):
    x = SIGNAL[:2000].copy()
    kw = {}
    if damage == "nan":
        x[100, 0] = np.nan
    elif damage == "constant":
        x[:, 1] = 0.5
    else:
        kw = {"calibration_s": 0.5}
    d = detector(method, **kw)
    v = d.process(x)
    assert isinstance(d.fault_, CalibrationError)
    assert message in str(d.fault_)
    assert not v["safe"].any()
    assert (v["state"][-500:] == DetectorState.FAULT).all() and v["anomaly"][-500:].all()


@pytest.mark.parametrize("method", METHODS)
def test_verdict_detail(method, batch_verdicts):
    v = batch_verdicts[method]
    np.testing.assert_array_equal(v["index"], np.arange(SIGNAL.shape[0]))
    monitoring = v["state"] == DetectorState.MONITORING
    share = v["motor_contribution"][monitoring]
    np.testing.assert_allclose(share.sum(axis=1), 1.0, rtol=1e-5)
    assert (share >= 0).all()
    # safe exactly when monitoring and not anomalous
    np.testing.assert_array_equal(v["safe"], monitoring & ~v["anomaly"])
    np.testing.assert_array_equal(v["anomaly"][monitoring], v["relative_distance"][monitoring] > 1)
    assert not v["safe"][v["state"] == DetectorState.CALIBRATING].any()


@pytest.mark.parametrize("method", ["adaptive", "paper"])
def test_the_contract_signal_exercises_refits(method, batch_verdicts):
    """Streaming/causality/save-load above cover refits (and, for adaptive,
    a re-baseline) only because the signal triggers them."""
    assert batch_verdicts[method]["refits"][-1] >= 3
    assert (batch_verdicts[method]["state"] == DetectorState.UPDATING).sum() >= 3

"""Method-specific behaviour: the paper's threshold and update band, the
baselines, and what the adaptive method adds."""

from __future__ import annotations

import numpy as np
import pytest
from numpy.lib.stride_tricks import sliding_window_view
from sklearn.mixture import GaussianMixture

from gateway.detector import (
    Detector,
    DetectorError,
    DetectorState,
    params_for,
)
from gateway.detector.model import onset_steps

from .conftest import WIND_DIRECTION, make_signal

RATE = 100


def run(method: str, x: np.ndarray, **kw):
    d = Detector(params_for(method, **kw))
    return d, d.process(x)


def test_paper_threshold_is_the_max_calibration_distance():
    """Re-derive the paper's d_th independently: sklearn fit with BIC on the raw
    windows, Mahalanobis distance by an explicit solve, max over calibration."""
    x = make_signal(15.0, seed=4)
    d, _ = run("paper", x, calibration_s=10.0)
    assert d.refits_ == 0
    calibration = x[:1000]
    w = sliding_window_view(calibration, (5, 4))[:, 0].reshape(-1, 20)
    fits = [GaussianMixture(k, covariance_type="full", random_state=0, init_params="k-means++",
                            reg_covar=1e-6 * w.var(axis=0).mean()).fit(w) for k in (1, 2, 3)]
    best = min(fits, key=lambda g: g.bic(w))
    assert best.n_components == d.model_.n_components
    distances = []
    for mu, cov in zip(best.means_, best.covariances_, strict=True):
        diff = w - mu
        distances.append(np.sqrt(np.einsum("nd,nd->n", diff, np.linalg.solve(cov, diff.T).T)))
    expected = np.min(distances, axis=0).max()
    assert d.threshold_ == pytest.approx(expected, rel=2e-3)


def test_paper_refits_in_the_update_band_only():
    x = make_signal(300.0, seed=5, drift_nm_per_h=0.15)
    d, v = run("paper", x, refit_holdoff_s=10.0)
    assert d.refits_ >= 2
    assert len(d.refit_log_) == d.refits_
    for index, kind in d.refit_log_:
        assert kind == "drift"
        assert 0.75 < v["relative_distance"][index] < 1.0
        assert v["state"][index] == DetectorState.UPDATING and not v["safe"][index]
        assert v["refits"][index + 1] == v["refits"][index] + 1
    gaps = np.diff([i for i, _ in d.refit_log_])
    assert (gaps >= 10 * RATE).all()  # hold-off between refits
    # without updates the same drift raises false anomalies
    _, no_update = run("no-update", x)
    assert no_update["anomaly"][-3000:].mean() > 0.5
    assert v["anomaly"][2000:].mean() < 0.05


@pytest.mark.parametrize("method", ["paper", "no-update", "adaptive"])
def test_wind_is_flagged_and_never_safe(method):
    """Fails if the anomaly logic is removed: every sample of a strong wind
    after the first 2 s is flagged and unsafe."""
    x = make_signal(90.0, seed=6, winds=((40.0, 70.0, 2.0),))
    _, v = run(method, x)
    wind = slice(42 * RATE, 70 * RATE)
    assert v["anomaly"][wind].all()
    assert not v["safe"][wind].any()
    assert v["anomaly"][40 * RATE : 42 * RATE].any()  # detected within 2 s of onset
    assert v["safe"][15 * RATE : 40 * RATE].all()


def test_power_method_misses_a_disturbance_that_moves_tension_between_cables():
    x = make_signal(90.0, seed=6, winds=((40.0, 70.0, 2.0),))
    d, v = run("power", x)
    assert d.refits_ == 0
    assert v["anomaly"][42 * RATE : 70 * RATE].mean() < 0.5  # the paper's weakness


def test_adaptive_re_baselines_after_a_permanent_offset_once_calm():
    # a gust, then the platform rests with another tension split (no turbulence)
    x = make_signal(150.0, seed=7, winds=((40.0, 50.0, 2.0),), offsets=((50.0, 0.006),))
    d, v = run("adaptive", x)
    assert v["anomaly"][41 * RATE : 50 * RATE].all()
    kinds = [kind for _, kind in d.refit_log_]
    assert "rebaseline" in kinds
    at = next(i for i, kind in d.refit_log_ if kind == "rebaseline")
    assert 70 * RATE <= at <= 100 * RATE  # >= 20 s calm after the gust, not during it
    assert v["safe"][at + 1 :].all()
    for method in ("paper", "no-update"):  # the paper's methods stay stuck above 1
        _, stuck = run(method, x)
        assert stuck["anomaly"][-20 * RATE :].all()


def test_adaptive_does_not_re_baseline_during_wind():
    x = make_signal(160.0, seed=8, winds=((30.0, 150.0, 1.0),))
    d, v = run("adaptive", x)
    assert all(kind != "rebaseline" for _, kind in d.refit_log_)
    assert v["anomaly"][33 * RATE : 150 * RATE].all()


def test_async_refit_protocol():
    x = make_signal(300.0, seed=5, drift_nm_per_h=0.15)
    d = Detector(params_for("paper", refit_holdoff_s=10.0), refit="async")
    seen = []
    request = None
    for start in range(0, x.shape[0], 50):
        v = d.process(x[start : start + 50])
        seen.append(v)
        if d.pending_refit is not None and request is None:
            request = d.pending_refit
            pending_from = start + 50
        elif request is not None and start >= pending_from + 200:  # the worker took 2 s
            break
    assert request is not None and d.refits_ == 0
    v = np.concatenate(seen)
    waiting = v[pending_from:]
    assert (waiting["state"] == DetectorState.UPDATING).all() and not waiting["safe"].any()
    model = request.fit()
    d.install(model, request)
    assert d.refits_ == 1 and d.pending_refit is None and d.model_ is model
    after = d.process(x[start + 50 : start + 150])
    assert (after["state"] == DetectorState.MONITORING).any()
    with pytest.raises(DetectorError, match="not the pending one"):
        d.install(model, request)


def _fan_onset(x: np.ndarray, at_s: float, amplitude_nm: float, direction: np.ndarray) -> None:
    """Add a fan switched on at ``at_s``: first-order spin-up (1.5 s), force ~ speed^2."""
    t = np.arange(x.shape[0]) / RATE
    on = t >= at_s
    x[on] += (amplitude_nm * (1 - np.exp(-(t[on] - at_s) / 1.5)) ** 2)[:, None] * direction


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_adaptive_onset_test_flags_a_spinning_up_fan_within_a_second(seed):
    """Fails if the onset test is removed: the moving averages alone need
    1.5-1.9 s for this weak gust; with the onset test it is flagged within 1 s,
    and the calm minute before it stays safe."""
    x = make_signal(60.0, seed=seed)
    _fan_onset(x, 30.0, 0.004, WIND_DIRECTION)
    _, v = run("adaptive", x)
    _, without = run("adaptive", x, onset_threshold=0.0)
    first = np.flatnonzero(v["anomaly"][30 * RATE :])[0] / RATE
    first_without = np.flatnonzero(without["anomaly"][30 * RATE :])[0] / RATE
    assert first <= 1.0 < first_without
    flagged = 30 * RATE + int(first * RATE)
    assert v["relative_distance"][flagged] > 1.0 and not v["safe"][flagged]
    assert v["safe"][11 * RATE : 30 * RATE].all()


def test_onset_test_ignores_the_common_mode_and_looks_at_the_last_seconds_only():
    """A step common to all four drives (supply) does not move the onset test;
    the same step along a cable pair does, and the test forgets it once the
    step has left its reference window (a new equilibrium is not an onset)."""
    p = params_for("adaptive")
    calm = make_signal(40.0, seed=4)
    d = Detector(p)
    d.process(calm[: p.calibration_samples])
    model = d.onset_
    step = calm.copy()
    step[2000:] += 0.01 * np.ones(4)
    assert onset_steps(model, step).max() < 1.0
    pair = calm.copy()
    pair[2000:] += 0.002 * WIND_DIRECTION
    steps = onset_steps(model, pair)
    at = 2000 - model.span + 1  # steps[k] is the value at sample k + span - 1
    # flagged from 0.4 s after the step until its reference is a third full
    assert steps[at + 40 : at + model.short + model.reference // 3].min() > 1.0
    assert steps[at + model.span :].max() < 1.0  # once the reference holds it: forgotten

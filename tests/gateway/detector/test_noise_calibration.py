"""The adaptive method's statistics calibrate themselves on the noise that is
really there: white, or autocorrelated and shared between the drives with
unequal gains (low-pass filtered drive current, a common supply)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import signal

from gateway.detector import Detector, params_for
from gateway.detector.model import (
    _differential_basis,
    filtered_noise_covariance,
    high_pass,
    onset_steps,
    quantise,
    roughness_power,
    sliding_mean,
    step_weights,
)

from .conftest import BASE_NM, WIND_DIRECTION

RATE = 100
UNEQUAL_GAINS = np.array([1.0, 0.6, 1.4, 0.8])


def ar1(rng: np.random.Generator, n: int, rho: float, std: float, channels: int) -> np.ndarray:
    """Stationary AR(1) noise with per-sample standard deviation ``std``."""
    innovation = rng.normal(0.0, std * np.sqrt(1.0 - rho * rho), (n, channels))
    innovation[0] /= np.sqrt(1.0 - rho * rho)  # start in the stationary distribution
    return signal.lfilter([1.0], [1.0, -rho], innovation, axis=0)


def coloured_calm(seconds: float, rho: float, seed: int) -> np.ndarray:
    """Calm torques whose noise is AR(1) per drive plus an AR(1) part shared by
    the drives with unequal gains (it does not cancel in the differences)."""
    rng = np.random.default_rng(seed)
    n = int(seconds * RATE)
    torque = BASE_NM + ar1(rng, n, rho, 0.5e-3, 4) + ar1(rng, n, rho, 0.75e-3, 1) * UNEQUAL_GAINS
    return np.round(torque / 1e-4) * 1e-4


def ar1_filtered_variance(rho: float, weights: np.ndarray) -> float:
    """Exact variance of sum_t w_t x_t for unit-variance AR(1) x."""
    lags = np.abs(np.subtract.outer(np.arange(weights.size), np.arange(weights.size)))
    return float(weights @ (rho ** lags) @ weights)


@pytest.mark.parametrize("rho", [0.0, 0.9, 0.98])
def test_the_step_variance_includes_the_autocorrelation(rho):
    """From 10 s of noise the estimate lands within a factor 2.5 of the exact
    variance of the onset step (median over 20 calibrations), where the
    white-noise formula is off by up to 30 x."""
    weights = step_weights(75, 1000)
    exact = ar1_filtered_variance(rho, weights)
    rng = np.random.default_rng(7)
    ratios = [float(filtered_noise_covariance(ar1(rng, 1000, rho, 1.0, 1), weights)[0][0, 0])
              / exact for _ in range(20)]
    assert 0.4 < np.median(ratios) < 2.5
    if rho >= 0.9:
        assert np.var(ar1(rng, 100_000, rho, 1.0, 1)) * (weights @ weights) < exact / 5


def test_fewer_independent_looks_for_correlated_noise():
    weights = step_weights(75, 1000)
    rng = np.random.default_rng(3)
    _, white = filtered_noise_covariance(ar1(rng, 1000, 0.0, 1.0, 3), weights)
    _, correlated = filtered_noise_covariance(ar1(rng, 1000, 0.98, 1.0, 3), weights)
    assert white > 100 and correlated < 10


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_onset_test_stays_quiet_in_calm_coloured_noise(seed):
    """30 min of calm AR(1) noise (rho 0.98, shared with unequal gains): the
    onset test flags under 0.1 % of the time. Whitened as white noise (the
    per-sample covariance x (1/short + 1/reference)) the same data flags
    most of the time: the data is a real test of the estimator."""
    x = coloured_calm(1800.0, 0.98, seed)
    p = params_for("adaptive")
    d = Detector(p)
    v = d.process(x)
    model = d.onset_
    assert (onset_steps(model, x[p.calibration_samples :]) > 1.0).mean() < 1e-3
    assert v["anomaly"][2 * p.calibration_samples :].mean() < 0.02
    basis = _differential_basis()
    deviation = high_pass(x[: p.calibration_samples] @ basis, RATE)
    white = np.cov(deviation, rowvar=False) * (1 / model.short + 1 / model.reference)
    white_chol = np.linalg.cholesky(np.linalg.inv(white))
    sums = np.cumsum(np.vstack((np.zeros((1, 4)), x[p.calibration_samples :])), axis=0)
    span = model.span
    step = ((sums[span:] - sums[span - model.short : -model.short]) / model.short
            - (sums[span - model.short : -model.short] - sums[: -span]) / model.reference)
    whitened = step @ basis @ white_chol
    raw = np.sqrt((whitened * whitened).sum(axis=1))
    assert (raw > model.threshold).mean() > 0.3


def test_onset_test_still_flags_a_gust_in_coloured_noise():
    """The bound costs sensitivity, not detection: a level-1-like gust (4 mN·m
    along a cable pair, 0.3-s spin-up) in rho 0.98 noise is flagged within 1 s."""
    x = coloured_calm(60.0, 0.98, 11)
    t = np.arange(x.shape[0]) / RATE
    on = t >= 30.0
    x[on] += (0.004 * (1 - np.exp(-(t[on] - 30.0) / 0.3)) ** 2)[:, None] * WIND_DIRECTION
    v = Detector(params_for("adaptive")).process(x)
    assert v["safe"][15 * RATE : 30 * RATE].all()
    assert v["anomaly"][30 * RATE : 31 * RATE].any()


@pytest.mark.parametrize("rho", [0.0, 0.98])
def test_calm_test_calls_calm_noise_calm(rho):
    """The roughness of calm noise, white or coloured, stays under the calm
    limit nearly all the time (the limit is its calibrated 1e-3 tail)."""
    x = coloured_calm(1200.0, rho, 5)
    p = params_for("adaptive")
    d = Detector(p)
    d.process(x[: p.calibration_samples])
    rough = d.roughness_
    power = roughness_power(high_pass(rough.standardise(x), RATE), rough.precision_cholesky)
    roughness = sliding_mean(quantise(power), 2 * RATE)
    assert (roughness > rough.threshold).mean() < 0.03

"""Fitted models of the calm robot: the windowed GMM, the torque norm, and
the roughness (calm test) and onset test of the adaptive method.

Pure numpy / scikit-learn. Every model is a frozen dataclass of arrays so it
can be built in a worker thread, handed over whole (an atomic swap), saved
to an ``.npz`` file and compared. scikit-learn is imported by the first fit, not
with this module: the gateway fits in its worker process, so its main process
(which only scores) does not load it.

Coordinates: torques are first standardised per motor with the calibration
mean and standard deviation (``center``, ``scale``), so the covariance
regularisation ``reg_covar`` is relative to the data variance and the
numerics do not depend on the torque units. A window ending at sample k is
``(z[k-M+1], ..., z[k])`` flattened sample-major (motor fastest), 4M values.
Distances use the precision Cholesky factors of scikit-learn
(``(x - mu) @ P`` is whitened), never an explicit inverse.
"""

from __future__ import annotations

import functools
import hashlib
import math
import warnings
from collections import OrderedDict
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
from scipy import linalg, special

from gateway.detector._threads import one_blas_thread
from gateway.detector.errors import CalibrationError

if TYPE_CHECKING:  # scikit-learn is imported where a model is fitted (module docstring)
    from sklearn.mixture import GaussianMixture

__all__ = [
    "GmmModel",
    "NormModel",
    "RoughnessModel",
    "OnsetModel",
    "fit_gmm",
    "fit_norm",
    "fit_roughness",
    "fit_onset",
    "onset_steps",
    "standardiser",
    "windows",
    "quantise",
    "sliding_mean",
    "high_pass",
    "roughness_power",
]

N_MOTORS = 4
#: The high quantile of the calibration's window distances kept in GmmModel.calm_high.
CALM_HIGH_QUANTILE = 0.99


def standardiser(torque: np.ndarray, what: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-motor mean and standard deviation of ``torque`` (n x 4).

    Raises CalibrationError for non-finite or constant signals, naming the motor.
    """
    if not np.isfinite(torque).all():
        bad = np.flatnonzero(~np.isfinite(torque).all(axis=1))
        raise CalibrationError(
            f"{what} holds {bad.size} non-finite sample(s) (first at sample {bad[0]}); "
            "calibrate on a clean stretch of data"
        )
    center = torque.mean(axis=0)
    scale = torque.std(axis=0)
    tiny = 1e-9 * np.maximum(np.abs(center), 1.0)
    for motor in np.flatnonzero(scale <= tiny):
        raise CalibrationError(
            f"motor {motor + 1} torque is constant over the {what} "
            f"(value {center[motor]:.6g}, std {scale[motor]:.3g}): the feed looks frozen or "
            "the drive is off; the detector needs the live signal to model its noise"
        )
    return center, scale


def windows(z: np.ndarray, m: int) -> np.ndarray:
    """All windows of ``m`` consecutive rows of ``z`` (n x 4), as (n-m+1) x 4m,
    the window ending at row k at position k-m+1."""
    rows = z.shape[0] - m + 1
    if rows < 1:
        return np.empty((0, z.shape[1] * m))
    # block i of a window is its i-th sample: one copy per sample offset
    # (cheaper than a strided view for the live path's few rows)
    return np.hstack([z[i : i + rows] for i in range(m)])


@dataclass(frozen=True, eq=False)
class GmmModel:
    """Gaussian mixture over windows of standardised torques, with threshold."""

    center: np.ndarray  # (4,) per-motor calibration mean, N·m
    scale: np.ndarray  # (4,) per-motor calibration std, N·m
    weights: np.ndarray  # (K,)
    means: np.ndarray  # (K, 4M)
    precision_cholesky: np.ndarray  # (K, 4M, 4M): (x - mu) @ P is whitened
    threshold: float  # d_th, in distance units
    bic: np.ndarray  # (K_max,) BIC of each K tried (inf where not tried)
    # The distribution of the window distances over the windows it was fitted
    # on (distance units): fresh calm data at the same stop should sit near it,
    # so a model that is too wide (or a threshold too high) shows. NaN: unknown.
    calm_median: float = math.nan
    calm_high: float = math.nan  # the CALM_HIGH_QUANTILE quantile

    @property
    def n_components(self) -> int:
        return int(self.weights.shape[0])

    @property
    def window(self) -> int:
        return int(self.means.shape[1] // N_MOTORS)

    @functools.cached_property
    def _whitening(self) -> tuple[np.ndarray, np.ndarray]:
        """All components in one product: windows @ stacked - offsets is
        (n, K*dim), each component's whitened offsets side by side."""
        dim = self.means.shape[1]
        stacked = self.precision_cholesky.transpose(1, 0, 2).reshape(dim, -1)
        offsets = np.einsum("kd,kde->ke", self.means, self.precision_cholesky).reshape(-1)
        return stacked, offsets

    def standardise(self, torque: np.ndarray) -> np.ndarray:
        return (torque - self.center) / self.scale

    def distances(self, z: np.ndarray, with_share: bool = True) -> tuple[np.ndarray, np.ndarray]:
        """Distance to the nearest component of every window of ``z``
        (standardised samples, n x 4), and each motor's share of its
        squared distance ((n-M+1) x 4, rows sum to 1).

        The share splits ``(x-mu)' Sigma^-1 (x-mu)`` into the terms of each
        motor's coordinates; negative terms (possible through correlations)
        are clipped to 0 before normalising.
        """
        return self.window_distances(windows(z, self.window), with_share)

    def window_distances(
        self, x: np.ndarray, with_share: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """As :meth:`distances`, for standardised windows ``x`` (n x 4M)."""
        n, dim = x.shape
        k = self.n_components
        stacked, offsets = self._whitening
        y = (x @ stacked - offsets).reshape(n, k, dim)
        squared = np.einsum("nkd,nkd->nk", y, y)
        nearest = squared.argmin(axis=1) if k > 1 else np.zeros(n, dtype=np.intp)
        d2 = squared[np.arange(n), nearest]
        distance = np.sqrt(d2)
        if not with_share:
            return distance, np.empty((n, 0))
        share = np.empty((n, N_MOTORS))
        for comp in range(k):
            rows = np.flatnonzero(nearest == comp)
            if rows.size == 0:
                continue
            centred = x[rows] - self.means[comp]
            # Sigma^-1 (x - mu) = P (P' (x - mu)) = P y
            solved = y[rows, comp] @ self.precision_cholesky[comp].T
            terms = np.maximum(centred * solved, 0.0)
            share[rows] = terms.reshape(rows.size, -1, N_MOTORS).sum(axis=1)
        total = share.sum(axis=1, keepdims=True)
        share = np.divide(share, total, out=np.full_like(share, 0.25), where=total > 0)
        return distance, share


@dataclass(frozen=True, eq=False)
class NormModel:
    """The paper's power method: distance = 2-norm of the torque vector."""

    threshold: float  # max 2-norm over the calibration, N·m

    window = 1

    def standardise(self, torque: np.ndarray) -> np.ndarray:
        return torque

    def distances(self, z: np.ndarray, with_share: bool = True) -> tuple[np.ndarray, np.ndarray]:
        squared = z * z
        d2 = squared.sum(axis=1)
        distance = np.sqrt(d2)
        if not with_share:
            return distance, np.empty((z.shape[0], 0))
        share = np.divide(squared, d2[:, None], out=np.full_like(squared, 0.25),
                          where=d2[:, None] > 0)
        return distance, share


@dataclass(frozen=True, eq=False)
class RoughnessModel:
    """The adaptive method's calm test: how much the torques move around their
    own trailing mean, whitened with the calibration's covariance of that
    deviation. Wind brings turbulence and a ~1 Hz sway, which raise it; a new
    equilibrium (an offset) does not."""

    center: np.ndarray  # (4,) standardisation of the calibration, N·m
    scale: np.ndarray  # (4,)
    precision_cholesky: np.ndarray  # (4, 4) of the high-passed calibration torques
    threshold: float  # calm while roughness <= threshold

    def standardise(self, torque: np.ndarray) -> np.ndarray:
        return (torque - self.center) / self.scale


_FIT_CACHE: OrderedDict[tuple, GaussianMixture] = OrderedDict()
_FIT_CACHE_SIZE = 32


def _gmm_fit(x: np.ndarray, k: int, max_iter: int, reg_covar: float, seed: int) -> GaussianMixture:
    """A seeded fit, memoised on the exact data: evaluating several methods on
    one recording fits the same calibration once (the fit is deterministic,
    so the cache changes no result)."""
    key = (hashlib.sha1(np.ascontiguousarray(x).view(np.uint8).data).digest(), x.shape, k,
           max_iter, reg_covar, seed)
    cached = _FIT_CACHE.get(key)
    if cached is not None:
        _FIT_CACHE.move_to_end(key)
        return cached
    from sklearn.exceptions import ConvergenceWarning
    from sklearn.mixture import GaussianMixture

    gmm = GaussianMixture(
        n_components=k,
        covariance_type="full",
        reg_covar=reg_covar,
        max_iter=max_iter,
        n_init=1,
        init_params="k-means++",
        random_state=seed,
    )
    with warnings.catch_warnings(), one_blas_thread():
        # few EM iterations on refits are deliberate; BIC still ranks the fits
        warnings.simplefilter("ignore", ConvergenceWarning)
        gmm.fit(x)
    _FIT_CACHE[key] = gmm
    if len(_FIT_CACHE) > _FIT_CACHE_SIZE:
        _FIT_CACHE.popitem(last=False)
    return gmm


def _max_distance(model: GmmModel, x: np.ndarray) -> float:
    distance, _ = model.window_distances(x, with_share=False)
    return float(distance.max())


def fit_gmm(
    raw_windows: np.ndarray,
    k_max: int,
    max_iter: int,
    reg_covar: float,
    random_state: int,
    threshold_mode: str = "in-sample",
    threshold_scale: float = 1.0,
    what: str = "calibration",
    greedy: bool = False,
) -> GmmModel:
    """Fit the windowed GMM on ``raw_windows`` (n x 4M, torques in N·m, as
    :func:`windows` builds them).

    K = 1..k_max, lowest BIC kept (``greedy``: stop at the first K whose BIC
    is not lower than K-1's; used on refits to keep them cheap). Threshold:
    ``in-sample`` = max distance over the fitted windows (the paper);
    ``held-out`` = fit K components on each contiguous half of the windows,
    take the max distance of the other half under it, keep the larger; the
    model itself is the one fitted on all windows.

    Raises CalibrationError for non-finite, constant or too-short data.
    """
    raw_windows = np.asarray(raw_windows, dtype=np.float64)
    n, dim = raw_windows.shape
    center, scale = standardiser(raw_windows.reshape(-1, N_MOTORS), what)
    x = ((raw_windows.reshape(n, -1, N_MOTORS) - center) / scale).reshape(n, dim)
    needed = 5 * dim
    if n < needed:
        raise CalibrationError(
            f"the {what} gives {n} windows of M={dim // N_MOTORS} samples; at least {needed} "
            f"(5 x {dim} dimensions) are needed: lengthen calibration_s or lower M"
        )
    bic = np.full(k_max, np.inf)
    best = None
    for k in range(1, k_max + 1):
        if k > n // (2 * dim):
            break
        gmm = _gmm_fit(x, k, max_iter, reg_covar, random_state)
        bic[k - 1] = gmm.bic(x)
        if best is None or bic[k - 1] < bic[best.n_components - 1]:
            best = gmm
        elif greedy:
            break
    assert best is not None  # k = 1 always fits: n >= 5 * dim windows
    model = GmmModel(
        center=center,
        scale=scale,
        weights=best.weights_.copy(),
        means=best.means_.copy(),
        precision_cholesky=best.precisions_cholesky_.copy(),
        threshold=1.0,
        bic=bic,
    )
    if threshold_mode == "in-sample":
        threshold = _max_distance(model, x)
    else:
        half = n // 2
        parts = (x[:half], x[half:])
        threshold = 0.0
        for fit_part, test_part in (parts, parts[::-1]):
            gmm = _gmm_fit(fit_part, best.n_components, max_iter, reg_covar, random_state)
            part_model = GmmModel(
                center, scale, gmm.weights_, gmm.means_, gmm.precisions_cholesky_, 1.0, bic
            )
            threshold = max(threshold, _max_distance(part_model, test_part))
    threshold *= threshold_scale
    if not np.isfinite(threshold) or threshold <= 0:
        raise CalibrationError(f"the {what} gives a degenerate threshold {threshold!r}")
    distance, _ = model.window_distances(x, with_share=False)
    return GmmModel(center, scale, model.weights, model.means, model.precision_cholesky,
                    float(threshold), bic, calm_median=float(np.median(distance)),
                    calm_high=float(np.quantile(distance, CALM_HIGH_QUANTILE)))


def fit_norm(torque: np.ndarray, what: str = "calibration") -> NormModel:
    """The power method's threshold: the max torque 2-norm over ``torque``."""
    torque = np.asarray(torque, dtype=np.float64)
    standardiser(torque, what)  # same degenerate-input checks as the GMM
    return NormModel(threshold=float(np.sqrt((torque * torque).sum(axis=1)).max()))


FIXED_POINT = float(2**24)  # resolution of exact sliding sums
_CLIP = 1.0e6  # |value| above this is clipped before summing (keeps int64 exact)


def quantise(values: np.ndarray) -> np.ndarray:
    """Values as int64 fixed point (2^-24); non-finite values become 0 (the
    caller tracks them). Integer sums are exact, so a sliding mean does not
    depend on where the stream was cut into batches."""
    fixed = np.where(np.isfinite(values), values, 0.0)  # a new array: safe to edit in place
    np.minimum(np.maximum(fixed, -_CLIP, out=fixed), _CLIP, out=fixed)
    fixed *= FIXED_POINT
    return np.rint(fixed, out=fixed).astype(np.int64)


def sliding_mean(quantised: np.ndarray, length: int) -> np.ndarray:
    """Mean of each run of ``length`` consecutive fixed-point values along
    axis 0 (the run ending at each row; the first length-1 rows are dropped)."""
    n = quantised.shape[0]
    if n < length:
        return np.empty((0,) + quantised.shape[1:])
    sums = np.cumsum(quantised, axis=0)
    out = sums[length - 1:].copy()
    out[1:] -= sums[: n - length]
    return out / (FIXED_POINT * length)


def high_pass(z: np.ndarray, length: int) -> np.ndarray:
    """Deviation of each row of ``z`` from the mean of the ``length`` rows
    ending at it; rows without a full history are dropped."""
    trailing = sliding_mean(quantise(z), length)
    return z[length - 1:] - trailing


def roughness_power(deviation: np.ndarray, precision_chol: np.ndarray) -> np.ndarray:
    """Whitened power of each high-passed sample."""
    whitened = deviation @ precision_chol
    return np.einsum("nd,nd->n", whitened, whitened)


def _precision_cholesky(cov: np.ndarray) -> np.ndarray:
    """P with P P' = cov^-1 (``x @ P`` is whitened), after a regularisation
    scaled to the data, via a triangular solve (no inverse)."""
    size = cov.shape[0]
    cov = cov + 1e-6 * np.trace(cov) / size * np.eye(size)
    cov_chol = linalg.cholesky(cov, lower=True)
    return linalg.solve_triangular(cov_chol, np.eye(size), lower=True).T


#: One-sided confidence of the noise-variance bounds of the onset and calm
#: tests: a statistic's variance is estimated from the calibration only, so
#: the tests use the upper 95 % bound of that estimate, not the estimate.
VARIANCE_CONFIDENCE = 0.95


def _autocovariance(x: np.ndarray, max_lag: int) -> np.ndarray:
    """Sample autocovariance of the rows of ``x`` (n x p) about their mean,
    lags 0..max_lag, divided by n (a positive semi-definite sequence):
    ``gamma[h] = sum_t x_t' x_{t+h} / n``, shape (max_lag + 1, p, p)."""
    x = x - x.mean(axis=0)
    n = x.shape[0]
    return np.stack([x[: n - h].T @ x[h:] / n for h in range(max_lag + 1)])


#: Probability that calm noise like the calibration's gives a roughness
#: above the calm test's limit: about once in 30 min of 2-s means. A
#: roughness above the limit only delays a model update, it flags nothing.
CALM_TAIL = 1e-3

#: Sokal's automatic window: the autocovariance is summed up to the first
#: lag L >= SOKAL_WINDOW x the integrated autocorrelation time up to L
#: (the part of the correlation left out is then about e^-4, 2 %).
SOKAL_WINDOW = 4.0


def filtered_noise_covariance(x: np.ndarray, weights: np.ndarray,
                              min_lag: int = 1) -> tuple[np.ndarray, float]:
    """Covariance of ``sum_t weights[t] x_t`` (a linear filter of the noise
    ``x``, n x p) estimated from ``x`` with its autocorrelation included,
    and the effective number of independent observations behind the estimate.

    The sample autocovariance of ``x`` (about its mean) is summed against
    the filter's own autocorrelation up to a lag L chosen from the data
    (Sokal's window, :data:`SOKAL_WINDOW`, at most n/2), tapered by a
    Bartlett window so the estimate is a positive semi-definite covariance
    whatever the data. For white noise L is a few lags and the result is
    ``cov(x) * sum(weights**2)``; for autocorrelated noise (low-pass
    filtered drive noise, a supply shared by the drives with unequal gains)
    it is the larger variance such noise really gives a mean. Lags beyond L
    are taken as zero; for positively correlated noise and a filter that
    sums to zero this overstates the variance (the safe side).

    The effective number of observations is that of a Bartlett lag-window
    estimate, 1.5 n / L (Priestley): n for white noise, a handful for noise
    correlated over seconds, which only a longer calibration can pin down.
    """
    x = _rows(x)
    gamma = _autocovariance(x, min(x.shape[0] // 2, weights.shape[0] - 1))
    lag = _sokal_lag(gamma, min_lag)
    pairs = gamma[1:] + gamma[1:].transpose(0, 2, 1)
    taper = 1.0 - np.arange(lag + 1) / (lag + 1)
    # the filter's autocorrelation r(h) = sum_t w_t w_{t+h}
    r = np.correlate(weights, weights, mode="full")[weights.shape[0] - 1 :][: lag + 1] * taper
    cov = r[0] * gamma[0] + np.einsum("h,hij->ij", r[1:], pairs[:lag])
    return 0.5 * (cov + cov.T), 1.5 * x.shape[0] / lag


def effective_samples(x: np.ndarray) -> float:
    """How many independent observations the rows of ``x`` (n x p) are worth
    for estimating their covariance: 1.5 n / L with Sokal's window L, as in
    :func:`filtered_noise_covariance`."""
    x = _rows(x)
    return 1.5 * x.shape[0] / _sokal_lag(_autocovariance(x, x.shape[0] // 2), 1)


def _rows(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x[:, None] if x.ndim == 1 else x


def _sokal_lag(gamma: np.ndarray, min_lag: int) -> int:
    """The first lag L >= min_lag with L >= SOKAL_WINDOW x the integrated
    autocorrelation time up to L (the largest eigenvalue of the long-run
    covariance over the per-sample one, i.e. of the whitened noise), or the
    longest lag of ``gamma`` if none is."""
    whiten = _precision_cholesky(gamma[0])
    partial = gamma[0] + np.cumsum(gamma[1:] + gamma[1:].transpose(0, 2, 1), axis=0)
    tau = np.array([np.linalg.eigvalsh(whiten.T @ (0.5 * (c + c.T)) @ whiten).max()
                    for c in partial])
    lags = np.arange(1, tau.shape[0] + 1)
    reached = np.flatnonzero((lags >= SOKAL_WINDOW * tau) & (lags >= min_lag))
    return int(reached[0]) + 1 if reached.size else max(int(tau.shape[0]), 1)


def variance_upper_bound_factor(effective_samples: float) -> float:
    """Factor from a variance estimated on ``effective_samples`` independent
    observations to its upper :data:`VARIANCE_CONFIDENCE` bound (chi-square):
    a test whitened by the bound keeps its false-alarm rate in 95 % of
    calibrations, instead of in half of them."""
    dof = max(float(effective_samples), 1.0)
    # the lower (1 - confidence) quantile of chi-square(dof) over dof
    return dof / float(special.chdtri(dof, VARIANCE_CONFIDENCE))


def fit_roughness(torque: np.ndarray, calm_window: int, calm_average: int, factor: float,
                  what: str = "calibration") -> RoughnessModel:
    """Calibrate the calm test on calm torques (n x 4, N·m).

    The limit is the roughness that calm noise like the calibration's
    exceeds with probability :data:`CALM_TAIL` (one 2-s mean in a
    thousand), times ``factor``.
    """
    torque = np.asarray(torque, dtype=np.float64)
    center, scale = standardiser(torque, what)
    z = (torque - center) / scale
    if z.shape[0] < calm_window + calm_average + 5 * N_MOTORS:
        raise CalibrationError(
            f"the {what} is too short for the calm test ({z.shape[0]} samples, needs >= "
            f"{calm_window + calm_average + 5 * N_MOTORS}): lengthen calibration_s or "
            "shorten calm_window_s / calm_average_s"
        )
    deviation = high_pass(z, calm_window)
    precision_chol = _precision_cholesky(np.cov(deviation, rowvar=False))
    power = roughness_power(deviation, precision_chol)
    # the roughness is a mean of ``calm_average`` powers: its variance with
    # the powers' autocorrelation included, at its upper confidence bound,
    # then a scaled chi-square with the same mean and variance (Satterthwaite)
    covariance, effective = filtered_noise_covariance(
        power, np.full(calm_average, 1.0 / calm_average), min_lag=calm_average)
    variance = float(covariance[0, 0]) * variance_upper_bound_factor(effective)
    mean = float(power.mean())
    dof = 2.0 * mean * mean / max(variance, 1e-12 * mean * mean)
    # the whitening itself is estimated from the calibration: on fresh calm
    # data the mean power can be that much larger
    mean *= variance_upper_bound_factor(effective_samples(deviation))
    limit = mean * float(special.chdtri(dof, CALM_TAIL)) / dof  # the upper CALM_TAIL quantile
    return RoughnessModel(center, scale, precision_chol, float(factor * limit))


def _differential_basis() -> np.ndarray:
    """Orthonormal 4 x 3 basis of the torque differences (orthogonal to
    (1, 1, 1, 1)): the part of the torques a force on the platform moves
    (it takes tension from one cable and gives it to its opposite), without
    the supply ripple common to all four drives."""
    q, _ = np.linalg.qr(np.column_stack((np.ones(N_MOTORS), np.eye(N_MOTORS)[:, :3])))
    return np.ascontiguousarray(q[:, 1:])


@dataclass(frozen=True, eq=False)
class OnsetModel:
    """The adaptive method's onset test: the step between the mean torque
    differences of the last ``short`` samples and of the ``reference``
    samples just before them, whitened with the covariance of that step as
    the calibration's noise gives it, autocorrelation included (see
    :func:`fit_onset`). It looks at the last ``short + reference`` samples
    only (10.75 s by default), so drift and a new equilibrium cannot raise
    it for long; a gust's first second does."""

    basis: np.ndarray  # (4, 3) torque differences, see _differential_basis
    precision_cholesky: np.ndarray  # (3, 3): step @ basis @ P is whitened
    short: int  # samples of the recent mean
    reference: int  # samples of the reference mean
    threshold: float  # flag when the whitened step is larger

    @property
    def span(self) -> int:
        return self.short + self.reference


def step_weights(short: int, reference: int) -> np.ndarray:
    """The onset step as a linear filter over its span, oldest sample first:
    minus the reference mean, plus the recent mean."""
    return np.concatenate((np.full(reference, -1.0 / reference), np.full(short, 1.0 / short)))


def fit_onset(torque: np.ndarray, short: int, reference: int, threshold: float,
              what: str = "calibration") -> OnsetModel:
    """Calibrate the onset test's whitening on calm torques (n x 4, N·m).

    The step's covariance is :func:`filtered_noise_covariance` of the
    calibration's torque differences (about their mean) under the step's
    filter, scaled to its upper confidence bound
    (:func:`variance_upper_bound_factor`), so ``threshold`` is in units of
    the noise that is really there, white or not.
    """
    torque = np.asarray(torque, dtype=np.float64)
    standardiser(torque, what)  # same degenerate-input checks as the GMM
    basis = _differential_basis()
    differences = torque @ basis
    if differences.shape[0] < max(5 * basis.shape[1], 2 * short):
        raise CalibrationError(
            f"the {what} is too short for the onset test ({differences.shape[0]} samples, "
            f"needs >= {max(5 * basis.shape[1], 2 * short)}): lengthen calibration_s or "
            "shorten onset_s")
    cov, effective = filtered_noise_covariance(differences, step_weights(short, reference))
    precision_chol = _precision_cholesky(cov * variance_upper_bound_factor(effective))
    return OnsetModel(basis, precision_chol, int(short), int(reference), float(threshold))


def onset_steps(model: OnsetModel, torque: np.ndarray) -> np.ndarray:
    """Whitened step of each row of ``torque`` (n x 4, N·m) that has a full
    history, divided by the threshold: one value per row from row
    ``model.span - 1`` on. The means come from exact fixed-point sums of the
    torques (the projection onto the differences is linear, so it is applied
    to the step), so a row's value does not depend on where the stream was cut."""
    span = model.span
    if torque.shape[0] < span:
        return np.empty(0)
    sums = np.cumsum(quantise(torque), axis=0)
    sums = np.concatenate((np.zeros((1, N_MOTORS), np.int64), sums))
    end = sums[span:]  # the sum up to and including each row with a full history
    split = sums[span - model.short : sums.shape[0] - model.short]
    start = sums[: sums.shape[0] - span]
    step = (end - split) / (FIXED_POINT * model.short) - (split - start) / (
        FIXED_POINT * model.reference)
    whitened = step @ (model.basis @ model.precision_cholesky)
    return np.sqrt(np.einsum("nd,nd->n", whitened, whitened)) / model.threshold

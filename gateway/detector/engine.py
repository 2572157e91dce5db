"""The streaming detector: samples in, one verdict per sample out.

:class:`Detector` owns the state machine CALIBRATING -> MONITORING
(-> UPDATING while a refit is pending) and FAULT, for every method. It is
causal (the verdict on sample k uses samples <= k only) and its verdicts do
not depend on how the stream is cut into batches: the moving averages are
exact integer sums of fixed-point values, and every decision is taken at a
sample, never at a batch boundary.

The hot path is vectorised: a batch is processed in chunks; for a chunk the
distances of all windows come from one matrix product with the current
model, the moving averages from cumulative sums carried across calls; the
first sample where a refit triggers ends the chunk, the refit runs (or is
requested), and the next chunk starts after it. No per-sample Python loop.

Refits never block a live sample path. With ``refit="sync"`` (offline,
the default) the refit is fitted and installed right after the sample that
triggered it, so results are reproducible. With ``refit="async"`` the
detector only posts :attr:`Detector.pending_refit` (a :class:`RefitRequest`
holding a snapshot of the data), keeps judging samples with the old model
(state UPDATING, not safe) and swaps in the new model when the caller hands
it back with :meth:`Detector.install`. See the package docstring for the
live protocol.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view

from gateway.detector._threads import one_blas_thread
from gateway.detector.errors import CalibrationError, DetectorError
from gateway.detector.model import (
    N_MOTORS,
    GmmModel,
    NormModel,
    OnsetModel,
    RoughnessModel,
    fit_gmm,
    fit_norm,
    fit_onset,
    fit_roughness,
    high_pass,
    onset_steps,
    quantise,
    roughness_power,
    sliding_mean,
    windows,
)
from gateway.detector.params import DetectorParams
from gateway.status import DetectorState, per_motor

__all__ = [
    "DetectorState",
    "Verdict",
    "VERDICT_DTYPE",
    "RefitRequest",
    "FittedState",
    "Detector",
]

#: Longest chunk of the vectorised path; keeps the int64 fixed-point sums exact.
CHUNK = 8192


#: One row per sample; the batch form of :class:`Verdict`.
VERDICT_DTYPE = np.dtype(
    [
        ("index", np.int64),  # sample number since the detector started
        ("relative_distance", np.float64),  # moving average / threshold; NaN when undefined
        ("anomaly", np.bool_),
        ("safe", np.bool_),
        ("state", np.int8),  # DetectorState
        ("refits", np.int32),  # model updates so far
        ("motor_contribution", np.float32, (N_MOTORS,)),  # share of the squared distance
    ]
)


@dataclass(frozen=True)
class Verdict:
    """The detector's verdict on one sample."""

    index: int
    relative_distance: float
    anomaly: bool
    safe: bool
    state: DetectorState
    refits: int
    motor_contribution: tuple[float, float, float, float]

    @classmethod
    def from_row(cls, row: np.void) -> Verdict:
        return cls(
            index=int(row["index"]),
            relative_distance=float(row["relative_distance"]),
            anomaly=bool(row["anomaly"]),
            safe=bool(row["safe"]),
            state=DetectorState(int(row["state"])),
            refits=int(row["refits"]),
            motor_contribution=per_motor(row["motor_contribution"]),
        )


@dataclass(frozen=True, eq=False)
class RefitRequest:
    """A snapshot of data to fit a new model on; fit it anywhere with :meth:`fit`."""

    trigger_index: int  # the sample whose verdict asked for it
    kind: str  # "drift" (update band) or "rebaseline" (calm again after an anomaly)
    raw_windows: np.ndarray  # (n, 4M) torque windows, N·m, copied: safe to use in a thread
    params: DetectorParams

    def fit(self) -> GmmModel:
        """Fit the model (CPU-bound, no shared state: run it in a worker).

        Raises CalibrationError when the snapshot cannot give a model.
        """
        p = self.params
        with one_blas_thread():
            return fit_gmm(
                self.raw_windows,
                k_max=p.K_max,
                max_iter=p.refit_max_iter,
                reg_covar=p.reg_covar,
                random_state=p.random_state,
                threshold_mode=p.threshold_mode,
                threshold_scale=p.threshold_scale,
                what=f"refit data before sample {self.trigger_index}",
                greedy=True,
            )


@dataclass(frozen=True, eq=False)
class FittedState:
    """Everything a detector has fitted, as one value: what survives a new
    stream (a gap, a re-arrival at a known stop) and what a model file holds.

    :meth:`Detector.fitted_state` takes it, :meth:`Detector.from_fitted`
    builds a detector on it, :meth:`Detector.reset` installs the unfitted one
    and the model file saves and loads its fields generically, so a part
    added here is carried everywhere. The parts are shared, not copied: a
    detector replaces them, it never changes them in place.
    """

    model: GmmModel | NormModel | None  # the distance model; None: not calibrated
    roughness: RoughnessModel | None  # the adaptive method's calm test
    onset: OnsetModel | None  # the onset test (onset_threshold > 0)
    clean_windows: np.ndarray  # the paper's refit data: recent anomaly-free raw windows (n, 4M)
    refits: int  # model updates so far

    @classmethod
    def unfitted(cls, params: DetectorParams) -> FittedState:
        """The state of a detector that has not calibrated yet."""
        return cls(model=None, roughness=None, onset=None,
                   clean_windows=np.empty((0, N_MOTORS * params.M)), refits=0)

    def problems(self, params: DetectorParams) -> list[str]:
        """What keeps this state from serving ``params`` (empty when it can)."""
        wanted = GmmModel if params.uses_gmm else NormModel
        found = []
        if not isinstance(self.model, wanted):
            found.append(f"the {params.method} method needs a {wanted.__name__}, "
                         f"the state has {type(self.model).__name__}")
        elif self.model.window != (params.M if params.uses_gmm else 1):
            found.append(f"the model is over windows of {self.model.window} samples, "
                         f"M is {params.M}")
        for part, value, needed, when in (
            ("calm test (roughness)", self.roughness, params.method == "adaptive",
             "the adaptive method"),
            ("onset test", self.onset, params.onset_threshold > 0, "onset_threshold > 0"),
        ):
            if (value is not None) != needed:
                found.append(f"a {part} belongs to {when} exactly; the state "
                             f"{'has one' if value is not None else 'has none'}")
        if self.clean_windows.ndim != 2 or self.clean_windows.shape[1] != N_MOTORS * params.M:
            found.append(f"clean windows of shape {self.clean_windows.shape}, "
                         f"want (n, {N_MOTORS * params.M})")
        return found


#: The Detector attribute that holds each FittedState field.
FITTED_ATTRIBUTES: dict[str, str] = {
    "model": "model_",
    "roughness": "roughness_",
    "onset": "onset_",
    "clean_windows": "_clean_windows",
    "refits": "refits_",
}


def _run_lengths(mask: np.ndarray, carry: int) -> np.ndarray:
    """Length of the run of True ending at each position (0 where False);
    ``carry`` is the run length before the first position."""
    if mask.all():  # the live path's usual cases, without the scan
        return np.arange(carry + 1, carry + 1 + mask.size)
    if not mask.any():
        return np.zeros(mask.size, dtype=np.int64)
    index = np.arange(mask.size)
    last_false = np.maximum.accumulate(np.where(mask, -1, index))
    runs = index - last_false
    return np.where(last_false < 0, runs + carry, runs)


class Detector:
    """Streaming anomaly detector for the four motor torques of a CDPR.

    ``params`` (see :func:`gateway.detector.params_for`) chooses the method.
    ``refit`` is "sync" (offline: refits installed at a deterministic
    sample) or "async" (live: see :attr:`pending_refit`, :meth:`install`).
    ``motor_contribution=False`` skips the per-motor shares (NaN) for speed.
    """

    def __init__(
        self, params: DetectorParams, refit: str = "sync", motor_contribution: bool = True
    ) -> None:
        if refit not in ("sync", "async"):
            raise ValueError(f"refit must be 'sync' or 'async', got {refit!r}")
        self.params = params
        self.refit = refit
        self.motor_contribution = motor_contribution
        self.reset()

    # ------------------------------------------------------------- public API
    @classmethod
    def from_fitted(cls, params: DetectorParams, state: FittedState, refit: str = "sync",
                    motor_contribution: bool = True) -> Detector:
        """A detector with the fitted parts of ``state`` and a fresh stream: it
        refills its history from the next samples (CALIBRATING, not safe),
        then monitors with those parts, no new calibration.

        Raises DetectorError when ``state`` cannot serve ``params`` (uncalibrated,
        another method's parts, a part missing).
        """
        problems = state.problems(params)
        if problems:
            raise DetectorError("fitted state does not fit the parameters: " + "; ".join(problems))
        detector = cls(params, refit=refit, motor_contribution=motor_contribution)
        detector._install_fitted(state)
        return detector

    def fitted_state(self) -> FittedState:
        """The fitted parts (see :class:`FittedState`); DetectorError before calibration."""
        if self.model_ is None or self.fault_ is not None:
            raise DetectorError("the detector is not calibrated; it has no fitted state")
        return FittedState(**{name: getattr(self, attribute)
                              for name, attribute in FITTED_ATTRIBUTES.items()})

    def _install_fitted(self, state: FittedState) -> None:
        for name, attribute in FITTED_ATTRIBUTES.items():
            setattr(self, attribute, getattr(state, name))

    def reset(self) -> None:
        """Forget everything and calibrate again on the next samples."""
        p = self.params
        self.model_: GmmModel | NormModel | None
        self.roughness_: RoughnessModel | None
        self.onset_: OnsetModel | None
        self._clean_windows: np.ndarray
        self.refits_: int
        self._install_fitted(FittedState.unfitted(p))
        # the stream: everything else, rebuilt from the samples
        self.state_ = DetectorState.CALIBRATING
        self.fault_: DetectorError | None = None
        self.pending_refit: RefitRequest | None = None
        self.last_refit_error_: Exception | None = None
        self.n_seen_ = 0
        self.refit_log_: list[tuple[int, str]] = []  # (sample index, kind)
        self._calibration: list[np.ndarray] = []
        self._calibrated_samples = 0
        self._tail = np.empty((0, N_MOTORS))
        # a loaded model monitors once this much history is back; the onset
        # test's longer span is kept too, but it sits out until it is there
        # rather than hold the robot longer at a stop
        self._history_needed = max(
            p.calibration_samples,
            p.M + p.S,
            p.samples(p.calm_window_s) + p.samples(p.calm_average_s),
        )
        self._tail_length = (
            max(self._history_needed, p.samples(p.onset_s) + p.samples(p.onset_reference_s))
            + 1
        )
        self._ma_history = np.zeros(0, dtype=np.int64)
        self._rough_history = np.zeros(0, dtype=np.int64)
        self._calm_run = 0
        self._band_run = 0
        self._settled_run = 0
        self._same_run = 0
        self._since_bad = 1 << 40
        self._last_anomaly = -(1 << 40)
        self._last_refit = 0
        self._quiet_run = 0
        self._unflagged_run = 0
        self._wind_calm_run = 0

    @property
    def quiet_run_(self) -> int:
        """How many samples in a row, up to the newest judged one, were calm by
        every test of the current model (0 while calibrating, in a fault, or
        right after a model was installed). A sample is calm by every test when:
        no anomaly and no fault (the moving averages and the onset test <= 1, the
        torques finite and live); the GMM moving average below the update band
        (<= 1 - gamma, not raised); the calm test calm (adaptive method); and no
        anomaly within ``guard_s`` before it. Read-only; saving and recalibrating
        a model at run time use it (docs/RUNTIME.md)."""
        return self._quiet_run

    @property
    def unflagged_run_(self) -> int:
        """As :attr:`quiet_run_` without the update-band condition: no anomaly,
        no fault, the calm test calm, no anomaly within ``guard_s`` before; the
        GMM moving average may be raised (in the band, <= 1). Always >= quiet_run_."""
        return self._unflagged_run

    @property
    def wind_calm_run_(self) -> int:
        """Samples in a row calm by the tests of the wind alone, whatever the GMM
        says: the calm test calm, the onset test quiet, no fault. Both come from
        the first calibration (refits never change them), so they still judge
        the wind when the GMM no longer fits the stop. A method with neither test
        has only the GMM: then it equals :attr:`unflagged_run_`."""
        return self._wind_calm_run

    @property
    def threshold_(self) -> float:
        if self.model_ is None:
            raise DetectorError("the detector is not calibrated yet")
        return self.model_.threshold

    def process(self, samples: np.ndarray) -> np.ndarray:
        """Judge ``samples`` (n x 4 torques in N·m, or one sample of 4).

        Returns a structured array of VERDICT_DTYPE, one row per sample.
        Never raises on bad data: non-finite, frozen or uncalibratable input
        gives FAULT verdicts (see :attr:`fault_` for a calibration error).
        Raises ValueError only for a wrong shape.
        """
        samples = np.asarray(samples, dtype=np.float64)
        if samples.ndim == 1:
            samples = samples[None, :]
        if samples.ndim != 2 or samples.shape[1] != N_MOTORS:
            raise ValueError(f"samples must be n x {N_MOTORS} torques, got shape {samples.shape}")
        out = np.zeros(samples.shape[0], dtype=VERDICT_DTYPE)
        pos = 0
        # non-finite samples are expected input (they give FAULT): no warnings
        with one_blas_thread(), np.errstate(invalid="ignore", divide="ignore"):
            while pos < samples.shape[0]:
                if self.state_ == DetectorState.CALIBRATING:
                    pos += self._calibrate(samples[pos:], out[pos:])
                elif self.fault_ is not None:
                    pos += self._latched_fault(samples[pos:], out[pos:])
                else:
                    pos += self._monitor(samples[pos : pos + CHUNK], out[pos:])
        return out

    def process_one(self, sample: np.ndarray) -> Verdict:
        """Judge one sample (4 torques)."""
        return Verdict.from_row(self.process(sample)[0])

    def install(self, model: GmmModel, request: RefitRequest | None = None) -> None:
        """Swap in ``model`` (fitted from :attr:`pending_refit`) before the next
        sample. ``request`` must be the pending one when given (a stale
        result is refused with DetectorError)."""
        if request is not None and request is not self.pending_refit:
            raise DetectorError(
                f"refit for sample {request.trigger_index} is not the pending one; discard it"
            )
        if self.model_ is None:
            raise DetectorError("cannot install a refit before calibration")
        self.model_ = model
        self.pending_refit = None
        self.refits_ += 1
        self._last_refit = self.n_seen_ - 1
        self._quiet_run = self._unflagged_run = 0  # counted afresh under the new model
        self._reset_moving_average()
        if self.state_ == DetectorState.UPDATING:
            self.state_ = DetectorState.MONITORING

    def discard_refit(self, error: Exception | None = None) -> None:
        """Drop the pending refit (its fit failed); keep the old model."""
        self.pending_refit = None
        self.last_refit_error_ = error
        if self.state_ == DetectorState.UPDATING:
            self.state_ = DetectorState.MONITORING

    # --------------------------------------------------------------- internals
    def _append_tail(self, samples: np.ndarray) -> None:
        self._tail = np.concatenate((self._tail, samples))[-self._tail_length :]

    def _latched_fault(self, samples: np.ndarray, out: np.ndarray) -> int:
        n = samples.shape[0]
        out["index"] = np.arange(self.n_seen_, self.n_seen_ + n)
        out["relative_distance"] = np.nan
        out["anomaly"] = True
        out["safe"] = False
        out["state"] = DetectorState.FAULT
        out["refits"] = self.refits_
        out["motor_contribution"] = np.nan
        self.n_seen_ += n
        self._quiet_run = self._unflagged_run = self._wind_calm_run = 0
        return n

    def _calibrate(self, samples: np.ndarray, out: np.ndarray) -> int:
        """Collect calibration samples; fit once there are C of them."""
        p = self.params
        needed = p.calibration_samples - self._calibrated_samples
        if self.model_ is not None:  # loaded model: only refill the history
            needed = self._history_needed - self._calibrated_samples
        take = min(needed, samples.shape[0])
        part = samples[:take]
        self._calibration.append(part.copy())
        self._calibrated_samples += take
        out = out[:take]
        out["index"] = np.arange(self.n_seen_, self.n_seen_ + take)
        out["relative_distance"] = np.nan
        out["state"] = DetectorState.CALIBRATING
        out["refits"] = self.refits_
        out["motor_contribution"] = np.nan
        self.n_seen_ += take
        if take == needed:
            data = np.concatenate(self._calibration)
            self._calibration = []
            self._append_tail(data)
            try:
                if self.model_ is None:
                    self._fit_calibration(data)
                self._start_monitoring()
            except CalibrationError as error:
                self.fault_ = error
                self.state_ = DetectorState.FAULT
                out[-1:]["state"] = DetectorState.FAULT
                out[-1:]["anomaly"] = True
        return take

    def _fit_calibration(self, data: np.ndarray) -> None:
        p = self.params
        if data.shape[0] < p.S + p.M:
            raise CalibrationError(
                f"calibration of {data.shape[0]} samples is shorter than the moving average "
                f"plus one window (S + M = {p.S + p.M} samples): lengthen calibration_s or lower S"
            )
        if p.uses_gmm:
            self.model_ = fit_gmm(
                windows(data, p.M),
                k_max=p.K_max,
                max_iter=p.max_iter,
                reg_covar=p.reg_covar,
                random_state=p.random_state,
                threshold_mode=p.threshold_mode,
                threshold_scale=p.threshold_scale,
                greedy=p.bic_search == "greedy",
            )
        else:
            self.model_ = fit_norm(data)
        if p.method == "adaptive":
            self.roughness_ = fit_roughness(
                data, p.samples(p.calm_window_s), p.samples(p.calm_average_s), p.calm_factor
            )
        if p.onset_threshold > 0:
            self.onset_ = fit_onset(data, p.samples(p.onset_s), p.samples(p.onset_reference_s),
                                    p.onset_threshold)
        if p.method == "paper":
            self._clean_windows = windows(data, p.M)[-self._clean_capacity() :].copy()

    def _clean_capacity(self) -> int:
        p = self.params
        return p.calibration_samples - p.M + 1

    def _start_monitoring(self) -> None:
        self.state_ = DetectorState.MONITORING
        self._last_refit = self.n_seen_ - 1
        self._quiet_run = self._unflagged_run = self._wind_calm_run = 0
        self._calm_run = self._tail.shape[0]  # calibration is calm by definition
        self._reset_moving_average()
        if self.roughness_ is not None:
            p = self.params
            length = p.samples(p.calm_average_s)
            z = self.roughness_.standardise(self._tail)
            power = roughness_power(high_pass(z, p.samples(p.calm_window_s)),
                                    self.roughness_.precision_cholesky)
            self._rough_history = quantise(power)[-(length - 1) :] if length > 1 else \
                np.zeros(0, dtype=np.int64)

    def _reset_moving_average(self) -> None:
        """Restart the moving average with the current model's relative
        distances of the last S-1 windows (they are in the past: causal)."""
        p = self.params
        model = self.model_
        assert model is not None  # called once a model is fitted
        w = model.window
        recent = self._tail[-(p.S - 1 + w - 1) :] if p.S > 1 else self._tail[:0]
        if p.S == 1:
            self._ma_history = np.zeros(0, dtype=np.int64)
            return
        distance, _ = model.distances(model.standardise(recent), with_share=False)
        self._ma_history = quantise(distance / model.threshold)

    def _monitor(self, block: np.ndarray, out: np.ndarray) -> int:
        """Judge a chunk up to and including the first sample that triggers a
        refit; return how many samples were judged."""
        p = self.params
        model = self.model_
        assert model is not None  # monitoring: a model is fitted
        n = block.shape[0]
        w = model.window
        extended = np.concatenate((self._tail, block))
        # --- distances and the moving average
        z = model.standardise(extended[extended.shape[0] - n - w + 1 :])
        distance, share = model.distances(z, with_share=self.motor_contribution)
        relative = distance / model.threshold
        q = quantise(relative)
        moving = sliding_mean(np.concatenate((self._ma_history, q)), p.S)
        if 1 < p.fast_S < p.S:
            # the adaptive method's quick look: a short average catches the
            # onset of a gust sooner; the verdict's distance is the larger
            history = self._ma_history[self._ma_history.shape[0] - p.fast_S + 1 :]
            moving = np.maximum(moving, sliding_mean(np.concatenate((history, q)), p.fast_S))
        # --- faults: non-finite samples and frozen feeds, until they left every window
        nonfinite = ~np.isfinite(block).all(axis=1)
        previous = extended[extended.shape[0] - n - 1 : extended.shape[0] - 1]
        same = (block == previous).all(axis=1) if previous.shape[0] == n else np.zeros(n, bool)
        same_run = _run_lengths(same, self._same_run)
        bad = nonfinite | (same_run >= p.samples(p.stuck_s))
        fault_span = max(p.S + w - 1, p.samples(p.calm_window_s) + p.samples(p.calm_average_s))
        since_bad = _run_lengths(~bad, self._since_bad)
        fault = since_bad < fault_span
        anomaly = (moving > 1.0) | fault
        reported = moving
        onset_flag = np.zeros(n, dtype=bool)
        if self.onset_ is not None:
            onset = self._onset(extended, n, since_bad)
            onset_flag = onset > 1.0
            anomaly |= onset_flag
            # the verdict's distance is the onset test's while it flags, so
            # anomaly <=> relative distance > 1 still holds; the update rules
            # below look at the moving average only
            reported = np.where(onset > 1.0, np.maximum(moving, onset), moving)
        index = np.arange(self.n_seen_, self.n_seen_ + n)
        last_anomaly = np.maximum.accumulate(np.where(anomaly, index, self._last_anomaly))
        since_refit = index - self._last_refit
        # --- when to refit
        trigger = np.zeros(n, dtype=bool)
        kinds = None
        calm_run = band_run = None
        if p.method == "paper" and self.pending_refit is None:
            band = (moving > 1.0 - p.gamma) & (moving < 1.0) & ~anomaly
            trigger = band & (since_refit >= p.samples(p.refit_holdoff_s))
        elif p.method == "adaptive":
            calm_run, rough_history = self._calm(extended, n, fault)
            c = p.calibration_samples
            in_band = (moving > 1.0 - p.gamma) & ~anomaly
            band_run = _run_lengths(in_band, self._band_run)
            drift = (
                (band_run >= p.samples(p.drift_confirm_s))
                & (calm_run >= c)
                & (index - last_anomaly > c + p.samples(p.guard_s))
                & (since_refit >= p.samples(p.refit_holdoff_s))
            )
            # calm while the average is raised (in the band or above) for long
            # enough: a new equilibrium, not wind. Counting only while raised
            # matters: the calm test lags an onset by its own windows, so a calm
            # run that began in normal time says nothing about the anomaly;
            # counting across dips below 1 matters too, or an offset that leaves
            # the average flickering around 1 would never re-baseline
            settle = max(p.samples(p.rebaseline_calm_s), c)
            raised_calm = (moving > 1.0 - p.gamma) & ~fault & (calm_run > 0)
            settled_run = _run_lengths(raised_calm, self._settled_run)
            rebaseline = (moving > 1.0) & (settled_run >= settle) & (since_refit >= settle)
            if self.pending_refit is None:
                trigger = drift | rebaseline
                kinds = rebaseline
        hits = np.flatnonzero(trigger)
        used = int(hits[0]) + 1 if hits.size else n
        # --- calm by every test (quiet_run_, unflagged_run_)
        unflagged = index - last_anomaly > p.samples(p.guard_s)  # implies no anomaly now
        if calm_run is not None:
            unflagged &= calm_run > 0
        quiet = unflagged & (moving <= 1.0 - p.gamma)
        if calm_run is None and self.onset_ is None:
            wind_calm = unflagged  # no test of the wind's own: the GMM's verdict
        else:
            wind_calm = ~fault & ~onset_flag & (calm_run > 0 if calm_run is not None else True)
        unflagged_run = _run_lengths(unflagged[:used], self._unflagged_run)
        quiet_run = _run_lengths(quiet[:used], self._quiet_run)
        wind_calm_run = _run_lengths(wind_calm[:used], self._wind_calm_run)
        # --- write the verdicts of the judged samples
        out = out[:used]
        pending = self.pending_refit is not None
        state = np.full(used, DetectorState.UPDATING if pending else DetectorState.MONITORING,
                        dtype=np.int8)
        state[fault[:used]] = DetectorState.FAULT
        if hits.size:
            state[-1] = DetectorState.UPDATING
        out["index"] = index[:used]
        out["relative_distance"] = np.where(fault[:used], np.nan, reported[:used])
        out["anomaly"] = anomaly[:used]
        out["safe"] = (state == DetectorState.MONITORING) & ~anomaly[:used]
        out["state"] = state
        out["refits"] = self.refits_
        out["motor_contribution"] = share[:used] if self.motor_contribution else np.nan
        # --- carry the state to the next chunk
        if p.method == "paper":
            self._keep_clean_windows(extended, n, used, anomaly)
        self._append_tail(block[:used])
        self._ma_history = np.concatenate((self._ma_history, q[:used]))[-(p.S - 1) :] \
            if p.S > 1 else self._ma_history
        self._same_run = int(same_run[used - 1])
        self._since_bad = int(since_bad[used - 1])
        self._last_anomaly = int(last_anomaly[used - 1])
        self._quiet_run = int(quiet_run[-1])
        self._unflagged_run = int(unflagged_run[-1])
        self._wind_calm_run = int(wind_calm_run[-1])
        if band_run is not None:
            self._band_run = int(band_run[used - 1])
            self._settled_run = int(settled_run[used - 1])
        if calm_run is not None:
            self._calm_run = int(calm_run[used - 1])
            length = p.samples(p.calm_average_s)
            self._rough_history = rough_history[: used + length - 1][-(length - 1) :] \
                if length > 1 else self._rough_history
        self.n_seen_ += used
        if hits.size:
            kind = "rebaseline" if kinds is not None and kinds[hits[0]] else "drift"
            self._request_refit(kind)
        return used

    def _onset(self, extended: np.ndarray, n: int, since_bad: np.ndarray) -> np.ndarray:
        """The onset test's value (step / threshold) for each sample of the
        chunk; 0 until its whole span of history is there and free of bad
        samples (the fault state covers those)."""
        onset_model = self.onset_
        assert onset_model is not None  # called when the onset test is on, once fitted
        span = onset_model.span
        steps = onset_steps(onset_model, extended[max(0, extended.shape[0] - n - span + 1) :])
        onset = np.zeros(n)
        onset[n - steps.shape[0] :] = steps
        return np.where(since_bad >= span, onset, 0.0)

    def _calm(self, extended: np.ndarray, n: int,
              fault: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Run length of calm samples ending at each sample of the chunk, and
        the roughness history extended by the chunk (to carry forward)."""
        p = self.params
        length = p.samples(p.calm_window_s)
        average = p.samples(p.calm_average_s)
        roughness = self.roughness_
        assert roughness is not None  # the adaptive method, once fitted
        z = roughness.standardise(extended[extended.shape[0] - n - length + 1 :])
        power = roughness_power(high_pass(z, length), roughness.precision_cholesky)
        history = np.concatenate((self._rough_history, quantise(power)))
        rough = sliding_mean(history, average)
        calm = (rough <= roughness.threshold) & ~fault & np.isfinite(power)
        return _run_lengths(calm, self._calm_run), history

    def _keep_clean_windows(self, extended: np.ndarray, n: int, used: int,
                            anomaly: np.ndarray) -> None:
        """The paper's refit data: the most recent anomaly-free windows."""
        p = self.params
        capacity = self._clean_capacity()
        rows = np.flatnonzero(~anomaly[:used])[-capacity:]
        if rows.size == 0:
            return
        view = sliding_window_view(extended[extended.shape[0] - n - p.M + 1 :], (p.M, N_MOTORS))
        recent = view[rows, 0].reshape(rows.size, -1)
        self._clean_windows = np.concatenate((self._clean_windows, recent))[-capacity:]

    def _request_refit(self, kind: str) -> None:
        p = self.params
        if p.method == "paper":
            data = self._clean_windows.copy()
        else:
            data = windows(self._tail[-p.calibration_samples :], p.M).copy()
        request = RefitRequest(self.n_seen_ - 1, kind, data, p)
        self.refit_log_.append((request.trigger_index, kind))
        self.pending_refit = request
        self.state_ = DetectorState.UPDATING
        if self.refit == "sync":
            try:
                model = request.fit()
            except CalibrationError as error:
                self.discard_refit(error)
                return
            self.install(model, request)

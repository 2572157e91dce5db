"""One robot's detector pipeline: source events in, one not-safe-by-default verdict out.

:class:`RobotPipeline` owns, for one robot, a detector per stop of the
toolpath (``nStopId``), their model files, and the rules that decide when
a verdict may say "safe" (docs/RUNTIME.md has the whole story):

- Only while the platform rests at a stop (``bAtStop``). A batch is judged
  only if this read *and* the previous one saw the platform at the same stop
  with no sample missing in between; the batch of an arrival may hold samples
  taken while moving and is skipped. Away from a stop the verdict is OFFLINE,
  not safe.
- A stop never seen before gets a fresh detector that calibrates on its first
  ``calibration_s`` seconds (CALIBRATING, not safe). A new model (calibration,
  refit, Recalibrate) is saved under ``<models>/<robot>/stop-<id>.npz`` only once
  ``probation_s`` in a row have been calm by every test under it and
  :func:`model_check` finds that it fits them, atomically (write a temporary
  file, then rename). A refit whose threshold exceeds ``REFIT_THRESHOLD_BOUND``
  times the stop's reference threshold is discarded.
- Models found on disk at start are *on probation*: they are run on the first
  seconds at their stop (``probation_s`` of monitoring after the detector has
  refilled its history) and trusted if no sample is anomalous or faulty and
  :func:`model_check` passes. A refused model judges on (never safe) until its
  wind tests (calm test, onset test) find the stop calm, then the stop
  calibrates on that calm data. CALIBRATING meanwhile.
- Recalibrate waits until the stop is calm by every test, fits on that calm
  data, and puts the new model on probation; the old one and its file stay
  until the new one passes.
- After lost samples (a gap of any kind) or after an arrival at a stop seen
  before, the detector's streaming state is reset but its model kept: it
  refills its history (CALIBRATING) before it judges again, which is longer
  than a full moving-average window. After a PLC restart (``Gap.RESTART``: the
  count ran backwards, to 0 or by any step, or our last sample changed) the
  samples of that read are not judged either: the history refills from samples
  written after it, a whole calibration window. After a link outage with no sample lost,
  the stream is continuous; the verdict stays not safe until ``S`` more
  samples (one moving-average window) have been judged.
- A batch is safe only if every sample in it is safe, so a short unsafe
  episode inside one poll still reaches the PLC.
- Every fit runs in ``fit_pool`` (a process pool in the gateway, so GMM fits
  never hold this interpreter's lock and stall the heartbeat): the first
  calibration of a stop (C samples are collected, fitted there with
  :func:`calibrated_detector`, and the samples that arrived meanwhile are
  judged by the new detector when it comes back) and every refit a detector
  requests (``pending_refit``, installed at the first batch after the fit is
  done). The pipeline never waits on a fit.

The pipeline is synchronous and single-threaded (the runtime calls
:meth:`RobotPipeline.handle` from its event loop); :meth:`request_recalibration`
may be called from any thread.
"""

from __future__ import annotations

import logging
import math
import multiprocessing
import threading
from concurrent.futures import BrokenExecutor, Executor, Future, ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from gateway.config import DetectorConfig
from gateway.detector import (
    CalibrationError,
    Detector,
    DetectorError,
    DetectorParams,
    GmmModel,
    RefitRequest,
    params_for,
)
from gateway.detector._threads import limit_blas_threads_for_process
from gateway.errors import RecalibrationRefused
from gateway.plc.stream import Gap, LinkDown, LinkUp, SampleBatch, SourceEvent
from gateway.runtime.models import ModelStore
from gateway.status import DetectorState, RobotStatus, per_motor

__all__ = [
    "MEDIAN_RATIO_BAND",
    "PipelineOutput",
    "RECALIBRATE_TIMEOUT_S",
    "REFIT_THRESHOLD_BOUND",
    "RobotPipeline",
    "THRESHOLD_OVER_HIGH_MAX",
    "calibrated_detector",
    "close_fit_pool",
    "detector_params",
    "fit_worker_pool",
    "model_check",
    "warm_up",
]

_log = logging.getLogger("gateway.runtime")
_NAN4 = (math.nan, math.nan, math.nan, math.nan)

# The numbers below are measured in docs/RUNTIME.md ("Which models are kept"):
#: A refit whose threshold exceeds this many times the stop's reference threshold
#: (its calibration's, or the trusted loaded model's) is discarded. Calm refits of
#: the simulated robot gave 0.79-1.18 (sd 0.08): the bound sits 6 sd above the median.
REFIT_THRESHOLD_BOUND = 1.5
#: A model passes a check on fresh calm data only if the median window distance
#: there, over the model's calibration median (GmmModel.calm_median), lies in this
#: band: below = the model is too wide, above = it does not fit. Measured on 2 s
#: of fresh calm data: 0.91-1.09 (sd 0.036), with AR(1)-coloured noise 0.94-1.14.
MEDIAN_RATIO_BAND = (0.8, 1.25)
#: A threshold may be at most this many times (x threshold_scale) the 99 %
#: quantile of its own calibration's window distances (GmmModel.calm_high).
#: Calm calibrations gave 1.11-1.31 (sd 0.065).
THRESHOLD_OVER_HIGH_MAX = 1.75
#: How long (signal time) a deferred Recalibrate waits for the stop to be calm.
RECALIBRATE_TIMEOUT_S = 120.0
#: New models a Recalibrate fits, at most, when one is flagging on its first seconds.
RECALIBRATE_ATTEMPTS = 3


def model_check(model: GmmModel | object, torque: np.ndarray,
                params: DetectorParams) -> tuple[str | None, float]:
    """Does ``model`` fit ``torque`` (fresh samples at its stop, judged calm)?

    Returns (None, ratio) if it does, else (the reason, ratio); ``ratio`` is
    the median window distance over the model's calibration median (NaN when
    not computed). The power method's model carries no distance distribution:
    it passes (only the anomaly and fault checks apply to it).
    """
    if not isinstance(model, GmmModel):
        return None, math.nan
    if not (model.calm_median > 0 and math.isfinite(model.calm_high)):
        return "the model carries no calibration distance distribution (an older file)", math.nan
    limit = THRESHOLD_OVER_HIGH_MAX * params.threshold_scale
    if not model.threshold <= limit * model.calm_high:
        return (f"threshold {model.threshold:.4g} is above {limit:.3g} x the 99 % window "
                f"distance {model.calm_high:.4g} of its calibration"), math.nan
    distance, _ = model.distances(model.standardise(torque), with_share=False)
    ratio = float(np.median(distance)) / model.calm_median if distance.size else math.nan
    low, high = MEDIAN_RATIO_BAND
    if not low <= ratio <= high:
        return (f"median window distance on fresh data is {ratio:.3g} x that of the "
                f"calibration (allowed {low:g}-{high:g})"), ratio
    return None, ratio


def detector_params(config: DetectorConfig) -> DetectorParams:
    """The detector parameters of ``[detector]`` (ValueError names a bad one)."""
    return params_for(
        config.method,
        M=config.M,
        S=config.S,
        gamma=config.gamma,
        K_max=config.K_max,
        calibration_s=config.calibration_s,
        **config.params,
    )


def calibrated_detector(params: DetectorParams, samples: np.ndarray) -> Detector:
    """A live detector calibrated on ``samples`` (exactly C of them): run it in a worker
    process, so the CPU-heavy GMM fits never hold the gateway's interpreter lock."""
    detector = Detector(params, refit="async")
    detector.process(samples)
    return detector


def fit_worker_pool() -> ProcessPoolExecutor:
    """The one fit worker process (spawned: no state inherited from the gateway's loop).

    The worker limits BLAS to one thread for good when it starts, so the fits
    it runs do not pay for a thread limit per call (docs/RUNTIME.md).
    """
    return ProcessPoolExecutor(max_workers=1, mp_context=multiprocessing.get_context("spawn"),
                               initializer=limit_blas_threads_for_process)


def close_fit_pool(pool: ProcessPoolExecutor) -> None:
    """Cancel the pool's pending fits and wait for its worker (at most the fit or warm-up
    it is running): an exit while the pool's manager thread is still closing races
    CPython's exit hook, which then prints a traceback (EBADF on its wake-up pipe)."""
    pool.shutdown(wait=True, cancel_futures=True)


def warm_up() -> bool:
    """Import the fitting code in a fresh worker process before the first calibration."""
    import sklearn.mixture  # noqa: F401

    return True


@dataclass(frozen=True)
class PipelineOutput:
    """What one :meth:`RobotPipeline.handle` call produced.

    ``status`` is the verdict to write (its ``heartbeat`` is left 0: the sink
    owns the counter). ``evaluated_seq`` is the nSeq of the newest sample the
    verdict covers (None before the first sample). ``cause_seq`` is the
    sample whose verdict differs from the previous output (the one that
    caused a change), or None; ``read_monotonic_s`` and ``newest_seq`` are
    those of the batch, for the latency estimate. ``evaluated`` counts the
    samples judged by a detector in this call.
    """

    status: RobotStatus
    evaluated_seq: int | None
    evaluated: int = 0
    cause_seq: int | None = None
    newest_seq: int | None = None
    read_monotonic_s: float | None = None

    @property
    def verdict(self) -> tuple[bool, bool, DetectorState]:
        """What the PLC acts on: (safe, anomaly, state); a change is written at once."""
        return (self.status.safe_to_proceed, self.status.anomaly, self.status.state)


@dataclass
class _Recalibration:
    """A Recalibrate waiting for its stop to be calm, then for its fit."""

    user: str  # who asked: the OPC-UA user, or "probation" for a refused model
    left: int | None  # samples until it expires unless the stop has been calm (None: never)
    wind_only: bool = False  # a refused model's wind tests decide what is calm (not its GMM)
    check_again: bool = False  # refused for an anomaly only: check it again once calm
    attempts: int = 1  # new models fitted for this request so far
    future: Future | None = None
    waiting: list[np.ndarray] = field(default_factory=list)  # judged while it fits


@dataclass
class _Stop:
    """The detector of one stop and what the pipeline knows about it."""

    stop_id: int
    detector: Detector
    on_probation: bool = False  # loaded (or recalibrated), not yet checked on fresh data
    probation_left: int = 0  # samples of monitoring still to pass
    probation_peak: float = 0.0
    saved: bool = False  # the model on disk is the current one (or it needs no saving)
    reference_threshold: float | None = None  # what a refit's threshold is bounded by
    # Recent judged torques of the current stream, kept only while a check needs them.
    evidence: list[np.ndarray] = field(default_factory=list)
    unconfirmed_logged: bool = False
    # A Recalibrate: its request, then (once its new model is on probation) the
    # trusted detector it replaces, kept with its file until the new one passes.
    recalibration: _Recalibration | None = None
    fallback: Detector | None = None
    fallback_saved: bool = False
    fallback_job: _Recalibration | None = None  # the request, to try again
    # A loaded model that failed its check: it judges on (never safe) only as the
    # calm check for the stop's new calibration (see _probation_failed).
    refused: bool = False
    refit_future: Future | None = None
    refit_request: RefitRequest | None = None
    fault_logged: bool = False
    # Calibration of a new detector runs in the pool; samples that arrive meanwhile wait here.
    calibration_future: Future | None = None
    calibration_data: np.ndarray | None = None
    waiting_torque: list[np.ndarray] = field(default_factory=list)
    waiting_seq: list[np.ndarray] = field(default_factory=list)

    @property
    def needs_calibration(self) -> bool:
        return self.detector.model_ is None and self.detector.fault_ is None


class RobotPipeline:
    """Per-stop detectors of one robot and the rules for a safe verdict (module docstring).

    ``models_dir`` None keeps models in memory only. ``probation_s`` is how
    long a model loaded from disk is checked at its stop before it is trusted
    (and how long a calm stretch confirms a new model before it is saved);
    ``recalibrate_timeout_s`` how long a Recalibrate waits for a calm stop.
    """

    def __init__(
        self,
        robot: str,
        params: DetectorParams,
        fit_pool: Executor,
        models_dir: Path | None = None,
        *,
        probation_s: float = 2.0,
        recalibrate_timeout_s: float = RECALIBRATE_TIMEOUT_S,
    ) -> None:
        self.robot = robot
        self.params = params
        self.fit_pool = fit_pool
        self._own_pool: ProcessPoolExecutor | None = None  # made if fit_pool's worker died
        self.models = ModelStore(models_dir, robot)
        self.probation_samples = params.samples(probation_s)
        self.recalibrate_timeout_s = recalibrate_timeout_s
        self.stops: dict[int, _Stop] = {}
        self.samples_processed = 0
        self.samples_lost = 0
        self.model_updates = 0  # calibrations and installed refits since start
        self.saves = 0
        # samples of a stop's stream kept for the checks on fresh calm data
        self._evidence_length = max(params.calibration_samples, self.probation_samples)
        self._recalibrate_lock = threading.Lock()
        self._recalibrate_user: str | None = None  # a Recalibrate not yet taken up
        self._stop_id: int | None = None  # stop of the previous read (None: moving/unknown)
        self._last_stop_id: int | None = None  # last stop visited, for Recalibrate while moving
        self._stream_broken = True  # the next judged batch must start a fresh stream
        self._hold_left = 0  # samples to judge before "safe" is allowed again (link outage)
        self._evaluated_seq: int | None = None
        self._output = PipelineOutput(RobotStatus(), None)

    # ------------------------------------------------------------------ public
    @property
    def output(self) -> PipelineOutput:
        """The latest output (OFFLINE, not safe, before the first batch)."""
        return self._output

    def request_recalibration(self, user: str = "anonymous") -> str:
        """Recalibrate the current stop (while moving: the last stop visited) once it
        is calm (thread-safe; taken up at the next batch; docs/RUNTIME.md, "Recalibrate").

        The new model is fitted on the last ``calibration_s`` of a stretch the
        current model finds calm by every test, then put on probation; the old
        model and its file stay until the new one passes. Returns what will
        happen ("accepted: ..." or "deferred: ..."), for the caller to show;
        ``user`` is logged. Raises RecalibrationRefused when no stop has been
        visited yet.
        """
        target = self._stop_id if self._stop_id is not None else self._last_stop_id
        if target is None:
            raise RecalibrationRefused("no stop visited yet: nothing to recalibrate")
        with self._recalibrate_lock:
            self._recalibrate_user = user
        stop = self.stops.get(target)
        p = self.params
        if stop is None or stop.detector.model_ is None:
            return f"accepted: stop {target} has no model yet and is calibrating"
        detector = stop.detector
        if detector.unflagged_run_ >= p.calibration_samples and detector.quiet_run_ >= p.S:
            return (f"accepted: stop {target} is calm; recalibrating on its last "
                    f"{p.calibration_s:g} s")
        calm_s = detector.unflagged_run_ / p.sample_rate_hz
        return (f"deferred: stop {target} is not calm (calm by every test for {calm_s:.1f} s of "
                f"the {p.calibration_s:g} s needed); it recalibrates once it is, or gives up "
                f"after {self.recalibrate_timeout_s:g} s")

    def _take_recalibration_request(self) -> str | None:
        with self._recalibrate_lock:
            user, self._recalibrate_user = self._recalibrate_user, None
        return user

    def load_models(self) -> list[int]:
        """Load the saved models of this robot (put on probation); returns their stops.
        A file that cannot be used is logged and ignored (:meth:`ModelStore.load_all`)."""
        loaded = self.models.load_all(self.params)
        for stop_id, detector in loaded.items():
            self.stops[stop_id] = _Stop(stop_id, detector, on_probation=True,
                                        probation_left=self.probation_samples, saved=True)
        return list(loaded)

    def handle(self, events: list[SourceEvent]) -> PipelineOutput:
        """Apply source events in order; return the verdict after the last one."""
        for event in events:
            if isinstance(event, SampleBatch):
                self._on_batch(event)
            elif isinstance(event, LinkDown):
                self._on_link_down(event)
            elif isinstance(event, LinkUp):
                self._on_link_up(event)
        return self._output

    def close(self) -> None:
        """Forget pending fits (running ones finish in their worker, unused); close a
        replacement worker's pool (:func:`close_fit_pool`: waits for it)."""
        for stop in self.stops.values():
            self._cancel_refit(stop)
            self._cancel_calibration(stop)
            self._cancel_recalibration_fit(stop)
        if self._own_pool is not None:
            close_fit_pool(self._own_pool)

    def _submit(self, fn, *args) -> Future:
        """``fit_pool.submit``; if the worker died (killed, out of memory) the pool is
        broken for good: log it and carry on with a fresh worker process of our own."""
        try:
            return self.fit_pool.submit(fn, *args)
        except BrokenExecutor as error:
            _log.error("event=fit_worker_failed robot=%s error=%r action=new_worker_process",
                       self.robot, str(error))
            self._own_pool = fit_worker_pool()
            self.fit_pool = self._own_pool
            return self.fit_pool.submit(fn, *args)

    # ------------------------------------------------------------ link events
    def _on_link_down(self, event: LinkDown) -> None:
        # _stop_id is kept: while the gateway is silent the PLC gate holds (heartbeat
        # lost, or OFFLINE written), so the platform cannot have moved meanwhile.
        self._discard_refits("link down")
        self._emit_unjudged(DetectorState.OFFLINE)

    def _on_link_up(self, event: LinkUp) -> None:
        # The ring may have bridged the outage (then the next batch has no gap):
        # still judge one full moving average of fresh samples before "safe".
        self._hold_left = self.params.S

    # ----------------------------------------------------------------- batches
    def _on_batch(self, batch: SampleBatch) -> None:
        self._poll_refits()
        self.samples_lost += batch.lost
        if batch.discontinuity:
            self._stream_broken = True
            if batch.gaps != Gap.START:
                _log.warning("event=gap robot=%s gaps=%s lost=%d first_seq=%s",
                             self.robot, batch.gaps.name or int(batch.gaps), batch.lost,
                             int(batch.seq[0]) if len(batch) else None)
        if len(batch):
            self._evaluated_seq = int(batch.seq[-1])
        stop_id = batch.stop_id if batch.at_stop else None
        previous, self._stop_id = self._stop_id, stop_id
        user = self._take_recalibration_request()
        if user is not None:
            self._recalibrate_now(stop_id, user)
        if stop_id is None:
            if previous is not None:
                _log.info("event=left_stop robot=%s stop=%d", self.robot, previous)
                self._discard_refits("platform left the stop")
                self._stream_broken = True
            self._emit_unjudged(DetectorState.OFFLINE, batch)
            return
        self._last_stop_id = stop_id
        if stop_id != previous or batch.gaps & Gap.START:
            # Arrival (or first read): this batch may hold samples taken while moving.
            stop = self._stop_for(stop_id)
            _log.info("event=at_stop robot=%s stop=%d model=%s", self.robot, stop_id,
                      "new" if stop.detector.model_ is None else
                      ("on_probation" if stop.on_probation else "known"))
            self._stream_broken = True
            self._emit_unjudged(DetectorState.CALIBRATING, batch)
            return
        stop = self.stops[stop_id]
        if batch.gaps & Gap.RESTART:
            # The PLC's history can no longer be trusted: its count ran backwards (a restart
            # to 0, or a step back with the same time base whose ring may still hold records
            # judged before) or our last sample changed under us. Judge nothing the ring held
            # at this read; the stream restarts with the next batch, so a whole calibration
            # window of samples written after it is judged before anything is safe.
            self._stream_broken = True
            self._emit_unjudged(DetectorState.CALIBRATING, batch)
            return
        if self._stream_broken:
            self._fresh_stream(stop)
            self._stream_broken = False
            stop.evidence = []  # the checks on fresh data need one unbroken stream
            self._cancel_recalibration_fit(stop)
        if not len(batch):
            return  # nothing new: the previous verdict stands
        self._judge(stop, batch)

    def _stop_for(self, stop_id: int) -> _Stop:
        stop = self.stops.get(stop_id)
        if stop is None:
            stop = _Stop(stop_id, Detector(self.params, refit="async"))
            self.stops[stop_id] = stop
            _log.info("event=calibrating robot=%s stop=%d calibration_s=%g reason=new_stop",
                      self.robot, stop_id, self.params.calibration_s)
        return stop

    def _fresh_stream(self, stop: _Stop) -> None:
        """Keep the stop's model, forget its stream (history refilled before judging)."""
        old = stop.detector
        self._cancel_refit(stop)
        self._cancel_calibration(stop)
        if old.model_ is None or old.fault_ is not None:
            old.reset()  # a calibration with a hole in it, or a latched fault: start over
            return
        # The same hand-over as load_detector(resume=False): every fitted part.
        stop.detector = Detector.from_fitted(self.params, old.fitted_state(), refit="async",
                                             motor_contribution=old.motor_contribution)

    def _recalibrate_now(self, stop_id: int | None, user: str) -> None:
        target = stop_id if stop_id is not None else self._last_stop_id
        stop = self.stops.get(target) if target is not None else None
        if stop is None or stop.detector.model_ is None:
            _log.warning("event=recalibration_ignored robot=%s stop=%s user=%s "
                         "reason=no_model_yet (the stop is calibrating)", self.robot, target, user)
            return
        if stop.recalibration is not None:
            stop.recalibration.user = user
            _log.warning("event=recalibration_requested robot=%s stop=%d user=%s "
                         "reason=operator already_pending=1", self.robot, target, user)
            return
        timeout = self.params.samples(self.recalibrate_timeout_s)
        stop.recalibration = _Recalibration(user, timeout)
        _log.warning("event=recalibration_requested robot=%s stop=%d user=%s reason=operator "
                     "action=wait_until_calm timeout_s=%g", self.robot, target, user,
                     self.recalibrate_timeout_s)

    def _advance_recalibration(self, stop: _Stop, judged: np.ndarray, n: int) -> None:
        """A Recalibrate at this stop: fit once the current model has found the last C
        samples calm by every test (they are the calibration data), else count down."""
        job = stop.recalibration
        assert job is not None  # called while a Recalibrate is under way
        if job.future is not None:
            job.waiting.append(judged)  # judged by the old model; the new one catches up
            return
        detector, p = stop.detector, self.params
        needed = p.calibration_samples
        if job.check_again and detector.quiet_run_ > 0:
            # The anomaly that refused it has gone (no anomaly for guard_s): the model
            # may have met the wind, not a changed stop; check it again on calm data.
            stop.refused, stop.recalibration, stop.evidence = False, None, []
            stop.on_probation, stop.probation_left, stop.probation_peak = (
                True, self.probation_samples, 0.0)
            _log.info("event=model_check_again robot=%s stop=%d reason=calm_again", self.robot,
                      stop.stop_id)
            return
        if job.wind_only:
            calm = detector.wind_calm_run_ >= p.samples(p.guard_s) + needed
        else:
            calm = (not stop.on_probation and detector.unflagged_run_ >= needed
                    and detector.quiet_run_ >= p.S)
        if calm:
            data = self._recent(stop, needed)
            if len(data) == needed:
                job.future = self._submit(calibrated_detector, p, data)
                _log.info("event=recalibration_fit robot=%s stop=%d user=%s samples=%d "
                          "attempt=%d", self.robot, stop.stop_id, job.user, needed, job.attempts)
                return
        if job.left is None:
            return
        job.left -= n
        if job.left <= 0:
            _log.warning("event=recalibration_expired robot=%s stop=%d user=%s timeout_s=%g "
                         "reason=not_calm action=kept_old_model", self.robot, stop.stop_id,
                         job.user, self.recalibrate_timeout_s)
            stop.recalibration = None

    def _start_recalibrated_model(self, stop: _Stop) -> None:
        """The Recalibrate's fit is back: put the new model on probation, keep the old."""
        job, stop.recalibration = stop.recalibration, None
        assert job is not None and job.future is not None  # called when its fit is done
        try:
            new = job.future.result()
        except Exception as error:  # a broken worker process: the old model stays
            _log.error("event=recalibration_failed robot=%s stop=%d user=%s error=%r "
                       "action=kept_old_model", self.robot, stop.stop_id, job.user, repr(error))
            return
        if new.model_ is None or new.fault_ is not None:
            _log.error("event=recalibration_failed robot=%s stop=%d user=%s reason=%r "
                       "action=kept_old_model", self.robot, stop.stop_id, job.user, str(new.fault_))
            return
        if job.waiting:
            new.process(np.concatenate(job.waiting))  # catch up on what the old model judged
        self._cancel_refit(stop)
        self.model_updates += 1
        if job.wind_only:  # the refused model goes; the new one is a first calibration
            stop.detector, stop.refused = new, False
            stop.saved, stop.unconfirmed_logged, stop.evidence = False, False, []
            stop.reference_threshold = new.threshold_
            _log.warning("event=calibrated robot=%s stop=%d threshold=%.4g reason=model_refused "
                         "(on data its wind tests found calm; saved once confirmed)",
                         self.robot, stop.stop_id, new.threshold_)
            return
        old = stop.detector
        stop.fallback, stop.fallback_saved, stop.fallback_job = old, stop.saved, job
        stop.detector = new
        stop.on_probation, stop.probation_left, stop.probation_peak = (
            True, self.probation_samples, 0.0)
        stop.saved, stop.unconfirmed_logged, stop.evidence = False, False, []
        _log.warning("event=recalibration_check robot=%s stop=%d user=%s threshold=%.4g "
                     "old_threshold=%.4g (the old model and its file stay until it passes)",
                     self.robot, stop.stop_id, job.user, new.threshold_, old.threshold_)

    def _cancel_recalibration_fit(self, stop: _Stop) -> None:
        """A broken stream: a running Recalibrate fit cannot catch up; wait for calm again."""
        job = stop.recalibration
        if job is not None and job.future is not None:
            job.future.cancel()
            job.future, job.waiting = None, []

    # ----------------------------------------------------------- fresh data
    def _keeps_evidence(self, stop: _Stop) -> bool:
        """Whether a check on fresh calm data is due at this stop (only then are
        its judged samples kept)."""
        return stop.on_probation or not stop.saved or stop.recalibration is not None

    def _keep_evidence(self, stop: _Stop, torque: np.ndarray) -> None:
        if not len(torque):
            return
        stop.evidence.append(torque)
        if sum(len(t) for t in stop.evidence) > 2 * self._evidence_length:
            stop.evidence = [np.concatenate(stop.evidence)[-self._evidence_length:]]

    def _recent(self, stop: _Stop, n: int) -> np.ndarray:
        """The last ``n`` judged samples of the stop's stream (fewer if not kept yet)."""
        if not stop.evidence:
            return np.empty((0, 4))
        stop.evidence = [np.concatenate(stop.evidence)[-self._evidence_length:]]
        return stop.evidence[0][-n:]

    def _save_when_confirmed(self, stop: _Stop) -> None:
        """Save a new model (calibration, refit, Recalibrate) only once a stretch of
        ``probation_s`` is calm by every test under it and it fits that stretch."""
        n = self.probation_samples
        if stop.detector.quiet_run_ < n:
            return
        recent = self._recent(stop, n)
        if len(recent) < n:
            return
        reason, ratio = model_check(stop.detector.model_, recent, self.params)
        stop.evidence = []  # the next check (if this one fails) uses a new stretch
        if reason is not None:
            if not stop.unconfirmed_logged:
                stop.unconfirmed_logged = True
                _log.warning("event=model_not_saved robot=%s stop=%d reason=%r", self.robot,
                             stop.stop_id, reason)
            return
        _log.info("event=model_confirmed robot=%s stop=%d median_ratio=%.3g", self.robot,
                  stop.stop_id, ratio)
        self._save(stop)

    # ----------------------------------------------------------------- judging
    def _judge(self, stop: _Stop, batch: SampleBatch) -> None:
        torque, seq = batch.torque_nm, batch.seq
        if stop.needs_calibration:
            ready = self._calibration_step(stop, batch)
            if ready is None:
                self._emit_unjudged(DetectorState.CALIBRATING, batch)
                return
            torque, seq = ready  # the samples that waited for the fit, this batch's last
        job = stop.recalibration
        if job is not None and job.future is not None and job.future.done():
            self._start_recalibrated_model(stop)
        detector = stop.detector
        verdicts = detector.process(torque)
        n = len(verdicts)
        self.samples_processed += n
        state = DetectorState(int(verdicts["state"][-1]))
        judged = torque[verdicts["state"] != DetectorState.CALIBRATING]
        if self._keeps_evidence(stop):
            self._keep_evidence(stop, judged)
        self._after_process(stop)
        safe_rows = verdicts["safe"].copy()
        reported_state = state
        hold = self._hold_left > 0
        self._hold_left = max(0, self._hold_left - n)
        if stop.on_probation and self._check_probation(stop, verdicts):
            return  # model refused: the old one comes back, or the stop calibrates afresh
        if stop.recalibration is not None:
            self._advance_recalibration(stop, judged, n)
        if hold or stop.on_probation or stop.refused:
            safe_rows[:] = False
            if state in (DetectorState.MONITORING, DetectorState.UPDATING):
                reported_state = DetectorState.CALIBRATING
        self._emit_judged(stop, seq, batch.read_monotonic_s, verdicts, safe_rows, reported_state)

    def _calibration_step(self, stop: _Stop,
                          batch: SampleBatch) -> tuple[np.ndarray, np.ndarray] | None:
        """Collect C samples, fit them in the pool; once fitted, return the samples
        that arrived meanwhile (to judge with the new detector), else None."""
        stop.waiting_torque.append(batch.torque_nm)
        stop.waiting_seq.append(batch.seq)
        needed = self.params.calibration_samples
        if stop.calibration_future is None:
            if sum(len(t) for t in stop.waiting_torque) < needed:
                return None
            data = np.concatenate(stop.waiting_torque)
            seq = np.concatenate(stop.waiting_seq)
            stop.calibration_data = data[:needed]
            stop.waiting_torque, stop.waiting_seq = [data[needed:]], [seq[needed:]]
            stop.calibration_future = self._submit(
                calibrated_detector, self.params, stop.calibration_data)
            _log.info("event=calibration_fit robot=%s stop=%d samples=%d last_seq=%d",
                      self.robot, stop.stop_id, needed, int(seq[needed - 1]))
            return None
        if not stop.calibration_future.done():
            return None
        try:
            stop.detector = stop.calibration_future.result()
        except Exception as error:  # a broken worker process: fit here instead
            _log.error("event=calibration_worker_failed robot=%s stop=%d error=%r "
                       "action=fit_in_process", self.robot, stop.stop_id, repr(error))
            assert stop.calibration_data is not None  # kept until the fit is installed
            stop.detector = calibrated_detector(self.params, stop.calibration_data)
        self.samples_processed += needed
        if stop.detector.model_ is not None and stop.detector.fault_ is None:
            self.model_updates += 1
            stop.reference_threshold = stop.detector.threshold_
            _log.info("event=calibrated robot=%s stop=%d threshold=%.4g (saved once confirmed "
                      "on calm data)", self.robot, stop.stop_id, stop.detector.threshold_)
        torque = np.concatenate(stop.waiting_torque)
        seq = np.concatenate(stop.waiting_seq)
        stop.calibration_future = stop.calibration_data = None
        stop.waiting_torque, stop.waiting_seq = [], []
        return torque, seq

    def _cancel_calibration(self, stop: _Stop) -> None:
        if stop.calibration_future is not None:
            stop.calibration_future.cancel()  # a running fit finishes in its worker, unused
        stop.calibration_future = stop.calibration_data = None
        stop.waiting_torque, stop.waiting_seq = [], []

    def _after_process(self, stop: _Stop) -> None:
        """Start a requested refit; save a new model once it is confirmed."""
        detector = stop.detector
        if detector.fault_ is not None and not stop.fault_logged:
            stop.fault_logged = True  # a latched calibration fault: logged once
            _log.error("event=fault robot=%s stop=%d reason=%r", self.robot, stop.stop_id,
                       str(detector.fault_))
        if (not stop.saved and not stop.on_probation and not stop.refused
                and detector.model_ is not None
                and detector.state_ == DetectorState.MONITORING and detector.fault_ is None):
            self._save_when_confirmed(stop)
        request = detector.pending_refit
        if request is not None and stop.refused:
            detector.discard_refit()  # a refused model is not updated
            request = None
        if request is not None and stop.refit_future is None:
            stop.refit_request = request
            stop.refit_future = self._submit(request.fit)
            _log.info("event=refit_started robot=%s stop=%d kind=%s", self.robot, stop.stop_id,
                      request.kind)

    def _check_probation(self, stop: _Stop, verdicts: np.ndarray) -> bool:
        """Advance the check of a loaded (or recalibrated) model on fresh data; True if it
        failed. It passes after ``probation_s`` of judged samples with no anomaly and no
        fault on which :func:`model_check` finds that the model fits."""
        judged = verdicts["state"] != DetectorState.CALIBRATING
        if not judged.any():
            return False
        rows = verdicts[judged]
        distance = rows["relative_distance"]
        peak = float(np.nanmax(distance)) if np.isfinite(distance).any() else math.inf
        stop.probation_peak = max(stop.probation_peak, peak)
        if rows["anomaly"].any() or (rows["state"] == DetectorState.FAULT).any():
            return self._probation_failed(stop, f"anomaly or fault on fresh data (peak "
                                                f"relative distance {stop.probation_peak:.3g})",
                                          anomaly=True)
        stop.probation_left -= int(judged.sum())
        if stop.probation_left > 0:
            return False
        reason, ratio = model_check(stop.detector.model_,
                                    self._recent(stop, self.probation_samples), self.params)
        if reason is not None:
            return self._probation_failed(stop, reason)
        stop.on_probation = False
        stop.reference_threshold = stop.detector.threshold_
        if stop.fallback is not None:  # a Recalibrate's model: it replaces the old one
            stop.fallback = stop.fallback_job = None
            _log.warning("event=recalibrated robot=%s stop=%d threshold=%.4g median_ratio=%.3g "
                         "(saved once confirmed on calm data)", self.robot, stop.stop_id,
                         stop.detector.threshold_, ratio)
        else:
            _log.info("event=model_trusted robot=%s stop=%d peak_relative_distance=%.3g "
                      "median_ratio=%.3g", self.robot, stop.stop_id, stop.probation_peak, ratio)
        return False

    def _probation_failed(self, stop: _Stop, reason: str, *, anomaly: bool = False) -> bool:
        self._cancel_refit(stop)
        if stop.fallback is not None:
            # a Recalibrate's model failed: the old model (its file untouched) comes back
            stop.detector, stop.fallback = stop.fallback, None
            stop.saved, stop.on_probation, stop.evidence = stop.fallback_saved, False, []
            job, stop.fallback_job = stop.fallback_job, None
            action = "kept_old_model"
            if anomaly and job is not None and job.attempts < RECALIBRATE_ATTEMPTS:
                # flagging on its first seconds: a new fit on the next calm stretch
                stop.recalibration = _Recalibration(
                    job.user, self.params.samples(self.recalibrate_timeout_s),
                    attempts=job.attempts + 1)
                action += "_and_try_again"
            self._stream_broken = True  # the old detector's stream is stale: refill it
        else:
            # Not calibrated afresh at once: the check may have failed because the wind
            # blows, and a calibration now would learn it. The refused model's wind tests
            # (calm test, onset test) judge on; the stop calibrates on the first C
            # samples they find calm after guard_s of calm. Not safe meanwhile.
            # A model refused for an anomaly alone is checked again once the stop has
            # been calm by every test under it for guard_s (it met the wind); one that
            # failed model_check is only replaced.
            stop.on_probation, stop.refused, stop.evidence = False, True, []
            stop.recalibration = _Recalibration("probation", None, wind_only=True,
                                                check_again=anomaly)
            action = "recalibrate_when_calm" + ("_or_check_again" if anomaly else "")
        _log.warning("event=model_check_failed robot=%s stop=%d reason=%r action=%s",
                     self.robot, stop.stop_id, reason, action)
        self._emit_unjudged(DetectorState.CALIBRATING)
        return True

    # ------------------------------------------------------------------ refits
    def _poll_refits(self) -> None:
        for stop in self.stops.values():
            future = stop.refit_future
            if future is None or not future.done():
                continue
            request, stop.refit_future, stop.refit_request = stop.refit_request, None, None
            assert request is not None  # a refit future always has its request
            try:
                model: GmmModel = future.result()
                bound = (REFIT_THRESHOLD_BOUND * stop.reference_threshold
                         if stop.reference_threshold is not None else -math.inf)
                if not model.threshold <= bound:
                    # Calm data refits to a threshold of the same order; one far above
                    # learned wind or a transient and would make the stop blind.
                    stop.detector.discard_refit()
                    _log.warning("event=refit_discarded robot=%s stop=%d kind=%s threshold=%.4g "
                                 "bound=%.4g action=kept_old_model", self.robot, stop.stop_id,
                                 request.kind, model.threshold, bound)
                    continue
                stop.detector.install(model, request)
            except (CalibrationError, DetectorError, BrokenExecutor) as error:
                # BrokenExecutor: the fit worker died; the next fit gets a new one (_submit).
                stop.detector.discard_refit(error)
                _log.warning("event=refit_failed robot=%s stop=%d reason=%r", self.robot,
                             stop.stop_id, str(error))
                continue
            self.model_updates += 1
            _log.info("event=refit_installed robot=%s stop=%d kind=%s refits=%d threshold=%.4g "
                      "(saved once confirmed on calm data)", self.robot, stop.stop_id,
                      request.kind, stop.detector.refits_, model.threshold)
            stop.saved, stop.unconfirmed_logged, stop.evidence = False, False, []

    def _cancel_refit(self, stop: _Stop) -> None:
        if stop.refit_future is not None:
            stop.refit_future.cancel()  # a running fit finishes in its thread, unused
            stop.refit_future = None
            stop.refit_request = None
        if stop.detector.pending_refit is not None:
            stop.detector.discard_refit()

    def _discard_refits(self, reason: str) -> None:
        for stop in self.stops.values():
            if stop.refit_future is not None or stop.detector.pending_refit is not None:
                _log.info("event=refit_dropped robot=%s stop=%d reason=%r", self.robot,
                          stop.stop_id, reason)
                self._cancel_refit(stop)

    # ------------------------------------------------------------ model files
    def _save(self, stop: _Stop) -> None:
        # Tried once for this change, written or not; the next change tries again.
        stop.saved = True
        if self.models.save(stop.stop_id, stop.detector):
            self.saves += 1

    # ----------------------------------------------------------------- outputs
    def _counters(self) -> dict:
        return {
            "model_updates": min(self.model_updates, 0xFFFF_FFFF),
            "samples_processed": self.samples_processed,
            "samples_lost": self.samples_lost,
        }

    def _emit_unjudged(self, state: DetectorState, batch: SampleBatch | None = None) -> None:
        """A not-safe verdict for samples no detector judged (moving, arriving, link down)."""
        stop_id = self._stop_id if self._stop_id is not None else 0
        status = RobotStatus(state=state, stop_id=stop_id, motor_contribution=_NAN4,
                             **self._counters())
        if batch is None:
            self._set_output(status, None, None, cause_index=None)
        else:
            self._set_output(status, batch.seq, batch.read_monotonic_s, cause_index=None)

    def _emit_judged(self, stop: _Stop, seq: np.ndarray, read_monotonic_s: float,
                     verdicts: np.ndarray, safe_rows: np.ndarray, state: DetectorState) -> None:
        last = verdicts[-1]
        anomaly_rows = verdicts["anomaly"]
        status = RobotStatus(
            anomaly=bool(anomaly_rows.any()),
            safe_to_proceed=bool(safe_rows.all()),
            relative_distance=float(last["relative_distance"]),
            state=state,
            stop_id=stop.stop_id,
            motor_contribution=per_motor(last["motor_contribution"]),
            **self._counters(),
        )
        # The sample that changed the verdict: the first row that differs from it.
        before = self._output.verdict
        changed = ((safe_rows != before[0]) | (anomaly_rows != before[1])
                   | (verdicts["state"] != int(before[2])))
        cause = int(np.argmax(changed)) if changed.any() else len(verdicts) - 1
        self._set_output(status, seq, read_monotonic_s, cause_index=cause)

    def _set_output(self, status: RobotStatus, seq: np.ndarray | None,
                    read_monotonic_s: float | None, cause_index: int | None) -> None:
        previous = self._output
        if status.state == DetectorState.FAULT and previous.status.state != DetectorState.FAULT:
            _log.error("event=fault robot=%s stop=%d reason=detector_fault "
                       "(non-finite or frozen torques, or unusable calibration)",
                       self.robot, status.stop_id)
        changed = previous.verdict != (status.safe_to_proceed, status.anomaly, status.state)
        cause_seq = newest_seq = read_s = None
        if seq is not None and len(seq):
            newest_seq = int(seq[-1])
            read_s = read_monotonic_s
            if changed:
                index = cause_index if cause_index is not None else len(seq) - 1
                cause_seq = int(seq[index])
        evaluated = status.samples_processed - previous.status.samples_processed
        self._output = PipelineOutput(status, self._evaluated_seq, evaluated, cause_seq,
                                      newest_seq, read_s)

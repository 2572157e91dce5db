"""Torque anomaly detector of the gateway (pure numerics, no I/O except the
explicit model save/load).

Methods (``params_for(method)``; docs/DETECTOR.md has the details):

* ``paper``: section 4 of the paper: windows of M samples, GMM with K
  chosen by BIC, nearest-component Mahalanobis distance, threshold = max
  calibration distance, moving average over S samples, anomaly when > 1,
  refit on the last C anomaly-free windows when the average lies in
  (1 - gamma, 1).
* ``no-update``: the same without refits (paper, section 5).
* ``power``: moving average of the torque-vector 2-norm against its
  calibration maximum (the paper's "power method").
* ``adaptive`` (default): the paper's distance with a held-out threshold,
  drift updates only on calm data far from any anomaly, and re-baselining
  when the signal has been calm for a while during an anomaly (a new
  equilibrium after a gust rather than wind), and a 25-sample quick look
  that flags the onset of a gust sooner.

Offline use::

    detector = Detector(params_for("adaptive", calibration_s=rec.calibration_s))
    verdicts = detector.process(rec.torque)   # structured array, VERDICT_DTYPE

Live protocol (one detector per robot per stop; asyncio caller)::

    detector = Detector(params, refit="async")
    for batch in batches:                         # any size, e.g. 1..512 samples
        verdicts = detector.process(batch)        # never blocks on a fit
        publish(verdicts[-1])                     # safe, anomaly, state, ...
        request = detector.pending_refit
        if request is not None and not fitting:
            fitting = True
            future = loop.run_in_executor(pool, request.fit)   # worker thread
        if fitting and future.done():
            fitting = False
            try:
                detector.install(future.result(), request)      # atomic swap
            except CalibrationError as error:
                detector.discard_refit(error)

While a refit is pending the detector keeps judging with the old model,
reports state UPDATING and is not safe; the new model applies from the next
sample after ``install``. ``RefitRequest.fit`` uses only its own snapshot, so
it is safe in a thread. With ``refit="sync"`` (offline) the detector does
this itself right after the triggering sample, so results are reproducible.

Safety: ``safe`` is true only in MONITORING with the moving average <= 1 and
no fault. CALIBRATING, UPDATING and FAULT are never safe. Non-finite
samples and frozen feeds (identical samples for ``stuck_s``) give FAULT
(anomaly raised, not safe) until they have left every window; unusable
calibration data latches FAULT with the reason in ``Detector.fault_`` until
``reset()``.

Lifecycle: everything a detector fitted is one :class:`FittedState`
(``detector.fitted_state()``); ``Detector.from_fitted(params, state)`` starts
a new stream on it (the runtime does after a gap or a re-arrival at a
known stop), and the model file saves and loads exactly that state.
"""

import importlib as _importlib
from typing import TYPE_CHECKING as _TYPE_CHECKING

# The names below load their module on first use (PEP 562): ``gateway.config`` needs only
# the parameter table, and the OPC-UA process must start without scikit-learn.
_MODULE_OF = {
    **dict.fromkeys(("VERDICT_DTYPE", "Detector", "DetectorState", "FittedState",
                     "RefitRequest", "Verdict"), "engine"),
    **dict.fromkeys(("CalibrationError", "DetectorError", "ModelFileError"), "errors"),
    **dict.fromkeys(("GmmModel", "NormModel", "OnsetModel", "RoughnessModel"), "model"),
    **dict.fromkeys(("FORMAT_VERSION", "load_detector", "save_detector"), "modelfile"),
    **dict.fromkeys(("DEFAULT_METHOD", "METHODS", "PARAMETERS", "DetectorParams",
                     "params_for", "parse_assignment"), "params"),
}


def __getattr__(name: str) -> object:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(_importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value
    return value


if _TYPE_CHECKING:
    from gateway.detector.engine import (
        VERDICT_DTYPE,
        Detector,
        DetectorState,
        FittedState,
        RefitRequest,
        Verdict,
    )
    from gateway.detector.errors import CalibrationError, DetectorError, ModelFileError
    from gateway.detector.model import GmmModel, NormModel, OnsetModel, RoughnessModel
    from gateway.detector.modelfile import FORMAT_VERSION, load_detector, save_detector
    from gateway.detector.params import (
        DEFAULT_METHOD,
        METHODS,
        PARAMETERS,
        DetectorParams,
        params_for,
        parse_assignment,
    )

__all__ = [
    "CalibrationError",
    "DEFAULT_METHOD",
    "Detector",
    "DetectorError",
    "DetectorParams",
    "DetectorState",
    "FORMAT_VERSION",
    "FittedState",
    "GmmModel",
    "METHODS",
    "ModelFileError",
    "NormModel",
    "PARAMETERS",
    "RefitRequest",
    "RoughnessModel",
    "OnsetModel",
    "VERDICT_DTYPE",
    "Verdict",
    "load_detector",
    "params_for",
    "parse_assignment",
    "save_detector",
]

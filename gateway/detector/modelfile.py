"""Save and load a calibrated detector in a versioned ``.npz`` file.

The file holds plain arrays only (loaded with ``allow_pickle=False``):

* ``format`` = "cdpr-gateway-detector", ``format_version`` = 1;
* ``params``: the DetectorParams as JSON text (the method is one of them);
* ``gmm_*`` (center, scale, weights, means, precision_cholesky, threshold,
  bic, calm_median, calm_high) or ``norm_threshold``; ``rough_*`` for the adaptive calm test;
  ``onset_*`` for the onset test (version 2 added it);
* ``stream_*``: the streaming state (recent samples, moving-average
  history, counters, the paper's refit buffer), so that a loaded detector
  with ``resume=True`` gives exactly the verdicts the saved one would have.

``resume=False`` keeps the model and forgets the stream: the detector
refills its history (state CALIBRATING, not safe) from the next samples
before it monitors again, which is what a restarted gateway wants.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from gateway.detector.engine import Detector, DetectorState
from gateway.detector.errors import ModelFileError
from gateway.detector.model import GmmModel, NormModel, OnsetModel, RoughnessModel
from gateway.detector.params import DetectorParams

__all__ = ["save_detector", "load_detector", "FORMAT_VERSION"]

FORMAT = "cdpr-gateway-detector"
FORMAT_VERSION = 2

_COUNTERS = (
    "n_seen_", "refits_", "_calm_run", "_band_run", "_settled_run", "_same_run", "_since_bad",
    "_last_anomaly", "_last_refit",
)


def save_detector(detector: Detector, path: str | Path) -> None:
    """Write ``detector`` (calibrated, no refit pending) to ``path`` (.npz).

    Raises ModelFileError when it is not calibrated or a refit is pending.
    """
    path = Path(path)
    if detector.model_ is None or detector.state_ == DetectorState.CALIBRATING:
        raise ModelFileError(f"{path}: the detector is not calibrated yet; nothing to save")
    if detector.pending_refit is not None:
        raise ModelFileError(f"{path}: a refit is pending; install or discard it first")
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "format_version": np.array(FORMAT_VERSION),
        "params": np.array(json.dumps(detector.params.as_dict(), sort_keys=True)),
    }
    model = detector.model_
    if isinstance(model, GmmModel):
        for name in ("center", "scale", "weights", "means", "precision_cholesky", "bic"):
            arrays[f"gmm_{name}"] = getattr(model, name)
        arrays["gmm_threshold"] = np.array(model.threshold)
        arrays["gmm_calm_median"] = np.array(model.calm_median)
        arrays["gmm_calm_high"] = np.array(model.calm_high)
    else:
        arrays["norm_threshold"] = np.array(model.threshold)
    if detector.roughness_ is not None:
        rough = detector.roughness_
        for name in ("center", "scale", "precision_cholesky"):
            arrays[f"rough_{name}"] = getattr(rough, name)
        arrays["rough_threshold"] = np.array(rough.threshold)
    if detector.onset_ is not None:
        onset = detector.onset_
        arrays["onset_basis"] = onset.basis
        arrays["onset_precision_cholesky"] = onset.precision_cholesky
        arrays["onset_lengths"] = np.array([onset.short, onset.reference], np.int64)
        arrays["onset_threshold"] = np.array(onset.threshold)
    arrays["stream_tail"] = detector._tail
    arrays["stream_ma_history"] = detector._ma_history
    arrays["stream_rough_history"] = detector._rough_history
    arrays["stream_clean_windows"] = detector._clean_windows
    arrays["stream_counters"] = np.array([getattr(detector, n) for n in _COUNTERS], np.int64)
    arrays["stream_state"] = np.array(int(detector.state_))
    with path.open("wb") as handle:
        np.savez(handle, **arrays)


def load_detector(
    path: str | Path,
    params: DetectorParams | None = None,
    resume: bool = True,
    refit: str = "sync",
    motor_share: bool = True,
) -> Detector:
    """Read a detector saved by :func:`save_detector`.

    ``params``, when given, must equal the saved parameters (else the file
    was made for another configuration and is refused). Raises
    ModelFileError naming the file and the reason.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as data:
            content = {name: data[name] for name in data.files}
    except (OSError, ValueError) as error:
        raise ModelFileError(f"{path}: not a readable detector model file ({error})") from None
    if str(content.get("format", "")) != FORMAT:
        raise ModelFileError(f"{path}: not a cdpr-gateway detector model file")
    version = int(content.get("format_version", -1))
    if version != FORMAT_VERSION:
        raise ModelFileError(
            f"{path}: model format version {version}, this gateway reads version "
            f"{FORMAT_VERSION}; recalibrate and save the model again"
        )
    try:
        saved = DetectorParams(**json.loads(str(content["params"])))
    except (KeyError, TypeError, ValueError) as error:
        raise ModelFileError(f"{path}: bad detector parameters in the file ({error})") from None
    if params is not None and params != saved:
        diff = {
            k: (v, params.as_dict()[k])
            for k, v in saved.as_dict().items()
            if params.as_dict()[k] != v
        }
        listed = ", ".join(f"{k}: file {a!r} vs wanted {b!r}" for k, (a, b) in diff.items())
        raise ModelFileError(f"{path}: made with other detector parameters ({listed})")
    detector = Detector(saved, refit=refit, motor_share=motor_share)
    try:
        if "gmm_means" in content:
            detector.model_ = GmmModel(
                center=content["gmm_center"],
                scale=content["gmm_scale"],
                weights=content["gmm_weights"],
                means=content["gmm_means"],
                precision_cholesky=content["gmm_precision_cholesky"],
                threshold=float(content["gmm_threshold"]),
                bic=content["gmm_bic"],
                # absent from older files: NaN, and such a model fails probation
                calm_median=float(content.get("gmm_calm_median", np.nan)),
                calm_high=float(content.get("gmm_calm_high", np.nan)),
            )
        else:
            detector.model_ = NormModel(threshold=float(content["norm_threshold"]))
        if "rough_threshold" in content:
            detector.roughness_ = RoughnessModel(
                center=content["rough_center"],
                scale=content["rough_scale"],
                precision_cholesky=content["rough_precision_cholesky"],
                threshold=float(content["rough_threshold"]),
            )
        elif saved.method == "adaptive":
            raise KeyError("rough_threshold")
        if saved.onset_threshold > 0:
            short, reference = (int(v) for v in content["onset_lengths"])
            detector.onset_ = OnsetModel(
                basis=content["onset_basis"],
                precision_cholesky=content["onset_precision_cholesky"],
                short=short,
                reference=reference,
                threshold=float(content["onset_threshold"]),
            )
        if resume:
            detector._tail = content["stream_tail"]
            detector._ma_history = content["stream_ma_history"]
            detector._rough_history = content["stream_rough_history"]
            detector._clean_windows = content["stream_clean_windows"]
            for name, value in zip(_COUNTERS, content["stream_counters"], strict=True):
                setattr(detector, name, int(value))
            detector.state_ = DetectorState(int(content["stream_state"]))
        else:
            detector._clean_windows = content["stream_clean_windows"]
    except (KeyError, ValueError) as error:
        raise ModelFileError(f"{path}: incomplete model file (missing {error})") from None
    return detector

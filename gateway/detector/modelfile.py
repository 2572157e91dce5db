"""Save and load a calibrated detector in a versioned ``.npz`` file.

The file is a zip of ``.npy`` members (docs/DETECTOR.md "Model file"):

* ``format`` = "cdpr-gateway-detector", ``format_version`` = 3, ``params``
  (the DetectorParams as JSON text; the method is one of them);
* the :class:`~gateway.detector.engine.FittedState`, field by field: a
  sub-model field ``F`` (``model``, ``roughness``, ``onset``) as ``F.kind``
  (its class name) and ``F.<name>`` for each of the class's dataclass
  fields, absent when the part is None; any other field ``F`` as ``F``.
  The members follow the dataclasses, so a field added to a model class is
  saved and loaded with no change here;
* ``stream.*``: the streaming state (recent samples, moving-average
  histories, counters), so that a detector loaded with ``resume=True`` gives
  exactly the verdicts the saved one would have.

A model file is untrusted input: the loader opens regular files only (no
symbolic link, no FIFO), bounds the file size, reads only the members it
knows, checks each member's uncompressed size before it decompresses a
byte, and checks every shape, dtype and value against what the parameters
imply, thresholds included (a model of calm data has thresholds within
:data:`PLAUSIBLE` times the size its statistic has on calm data). Any
failure is one ModelFileError naming the file, the member and the reason.

``resume=False`` keeps the fitted state and forgets the stream
(:meth:`Detector.from_fitted`): the detector refills its history
(CALIBRATING, not safe) from the next samples before it monitors again,
which is what a restarted gateway wants.
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import stat
import typing
import zipfile
import zlib
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from gateway._atomic import atomic_write
from gateway.detector.engine import Detector, DetectorState, FittedState
from gateway.detector.errors import DetectorError, ModelFileError
from gateway.detector.model import N_MOTORS, GmmModel, NormModel, OnsetModel, RoughnessModel
from gateway.detector.params import DetectorParams

__all__ = ["save_detector", "load_detector", "calm_gmm_threshold", "FORMAT_VERSION",
           "PLAUSIBLE", "MAX_FILE_BYTES"]

FORMAT = "cdpr-gateway-detector"
FORMAT_VERSION = 3

#: Largest model file read at all (a legitimate one is well under 10 MB).
MAX_FILE_BYTES = 256 * 2**20
#: A threshold or a covariance trace more than this many times the size its
#: statistic has on calm data is not a model of calm data (docs/DETECTOR.md).
PLAUSIBLE = 20.0

_HEAD = ("format", "format_version", "params")  # read first, each at most _TEXT_BYTES
_TEXT_BYTES = 2**18
_MAX_MEMBERS = 64
_HEADER_BYTES = 4096  # an .npy header (np.savez writes about 128 bytes)
_STREAM = ("tail", "ma_history", "rough_history", "counters")
_COUNTERS = (
    "n_seen_", "_calm_run", "_band_run", "_settled_run", "_same_run", "_since_bad",
    "_last_anomaly", "_last_refit", "_quiet_run", "_unflagged_run", "_wind_calm_run",
)
#: Sub-model fields that may hold +inf (BIC of a K that was not tried).
_MAY_BE_INFINITE = {(GmmModel, "bic")}


class _Refused(Exception):
    """One member is not acceptable: (member, reason)."""

    def __init__(self, member: str, reason: str) -> None:
        super().__init__(member, reason)
        self.member, self.reason = member, reason


def _part_classes() -> dict[str, dict[str, type]]:
    """For each FittedState field that holds a sub-model: the classes it may hold, by name."""
    hints = typing.get_type_hints(FittedState)
    parts: dict[str, dict[str, type]] = {}
    for field in dataclasses.fields(FittedState):
        classes = [c for c in typing.get_args(hints[field.name])
                   if isinstance(c, type) and dataclasses.is_dataclass(c)]
        if classes:
            parts[field.name] = {c.__name__: c for c in classes}
    return parts


# ---------------------------------------------------------------------------- saving
def save_detector(detector: Detector, path: str | Path, *, own_directory: bool = False) -> None:
    """Write ``detector`` (calibrated, no refit pending) to ``path`` (.npz), atomically.

    ``own_directory``: the directory is the caller's (created when missing,
    refused when it is a symbolic link; see :func:`gateway._atomic.atomic_write`).
    Raises ModelFileError when it is not calibrated or a refit is pending,
    OSError when the file cannot be written.
    """
    path = Path(path)
    if detector.model_ is None or detector.state_ == DetectorState.CALIBRATING:
        raise ModelFileError(f"{path}: the detector is not calibrated yet; nothing to save")
    if detector.pending_refit is not None:
        raise ModelFileError(f"{path}: a refit is pending; install or discard it first")
    try:
        state = detector.fitted_state()
    except DetectorError as error:
        raise ModelFileError(f"{path}: {error}") from None
    arrays: dict[str, np.ndarray] = {
        "format": np.array(FORMAT),
        "format_version": np.array(FORMAT_VERSION),
        "params": np.array(json.dumps(detector.params.as_dict(), sort_keys=True)),
    }
    parts = _part_classes()
    for field in dataclasses.fields(FittedState):
        value = getattr(state, field.name)
        if field.name in parts:
            if value is not None:
                arrays[f"{field.name}.kind"] = np.array(type(value).__name__)
                for sub in dataclasses.fields(value):
                    arrays[f"{field.name}.{sub.name}"] = np.asarray(getattr(value, sub.name))
        else:
            arrays[field.name] = np.asarray(value)
    arrays["stream.tail"] = detector._tail
    arrays["stream.ma_history"] = detector._ma_history
    arrays["stream.rough_history"] = detector._rough_history
    arrays["stream.counters"] = np.array([getattr(detector, n) for n in _COUNTERS], np.int64)
    with atomic_write(path, own_directory=own_directory) as handle:
        # numpy's stub types **kwds as if a member could be named allow_pickle (none is)
        np.savez(handle, **arrays)  # type: ignore[arg-type]


# --------------------------------------------------------------------------- loading
def load_detector(
    path: str | Path,
    params: DetectorParams | None = None,
    resume: bool = True,
    refit: str = "sync",
    motor_contribution: bool = True,
) -> Detector:
    """Read a detector saved by :func:`save_detector`.

    ``params``, when given, must equal the saved parameters (else the file
    was made for another configuration and is refused). Raises
    ModelFileError naming the file, the member and the reason for anything
    that is not a model this configuration made (module docstring).
    """
    path = Path(path)
    try:
        with _open_regular(path) as handle, zipfile.ZipFile(handle) as archive:
            return _load(_Members(archive), params, resume, refit, motor_contribution)
    except ModelFileError as error:
        raise ModelFileError(f"{path}: {error}") from None
    except _Refused as refusal:
        raise ModelFileError(f"{path}: member {refusal.member}: {refusal.reason}; "
                             "recalibrate") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, ValueError) as error:
        raise ModelFileError(f"{path}: not a readable detector model file ({error})") from None


def _open_regular(path: Path) -> typing.BinaryIO:
    """``path`` opened for reading if it is a regular file of at most MAX_FILE_BYTES."""
    flags = os.O_RDONLY | getattr(os, "O_NOFOLLOW", 0) | getattr(os, "O_NONBLOCK", 0)
    try:
        fd = os.open(path, flags)  # O_NONBLOCK: a FIFO planted there must not hang the load
    except OSError as error:
        if os.path.islink(path):
            raise ModelFileError("is a symbolic link; the gateway writes its model files "
                                 "itself") from None
        raise error
    info = os.fstat(fd)
    if not stat.S_ISREG(info.st_mode):
        os.close(fd)
        raise ModelFileError("not a regular file")
    if info.st_size > MAX_FILE_BYTES:
        os.close(fd)
        raise ModelFileError(f"{info.st_size} bytes, more than the {MAX_FILE_BYTES} a model "
                             "file may have")
    return os.fdopen(fd, "rb")


class _Members:
    """The ``.npy`` members of a model file, read one at a time with their checks."""

    _DTYPES = {"U": None, "f": np.dtype(np.float64), "i": np.dtype(np.int64),
               "b": np.dtype(np.bool_)}

    def __init__(self, archive: zipfile.ZipFile) -> None:
        self.archive = archive
        self.infos: dict[str, zipfile.ZipInfo] = {}
        if len(archive.infolist()) > _MAX_MEMBERS:
            raise ModelFileError(f"more than {_MAX_MEMBERS} members: not a model file")
        for info in archive.infolist():
            name = info.filename.removesuffix(".npy")
            if name in self.infos or not info.filename.endswith(".npy"):
                raise _Refused(info.filename, "repeated, or not an .npy member")
            self.infos[name] = info

    def refuse_unknown(self, known: set[str]) -> None:
        """Unknown members: written by another version of the gateway; the meaning is unknown."""
        for name in self.infos:
            if name not in known:
                raise _Refused(name, "unknown member (written by another version of the "
                                     "gateway)")

    def check_sizes(self, limit: int) -> None:
        for name, info in self.infos.items():
            if name not in _HEAD and info.file_size > limit:
                raise _Refused(name, f"{info.file_size} bytes uncompressed, more than the "
                                     f"{limit} a model of these parameters can need")

    def read(self, name: str, kinds: str, limit: int) -> np.ndarray:
        """The member ``name``; its dtype of one of ``kinds`` (U text, f float64,
        i int64, b bool), its size at most ``limit`` bytes, both checked before
        the data is decompressed."""
        info = self.infos.get(name)
        if info is None:
            raise _Refused(name, "missing")
        if info.file_size > limit:
            raise _Refused(name, f"{info.file_size} bytes uncompressed, more than the {limit} "
                                 "a model of these parameters can need")
        fmt = np.lib.format
        with self.archive.open(info) as member:
            try:
                version = fmt.read_magic(member)
                if version not in ((1, 0), (2, 0)):
                    raise ValueError(f"unsupported .npy version {version}")
                read_header = (fmt.read_array_header_1_0 if version == (1, 0)
                               else fmt.read_array_header_2_0)
                shape, fortran_order, dtype = read_header(member, max_header_size=_HEADER_BYTES)
            except ValueError as error:
                raise _Refused(name, f"not an .npy array ({error})") from None
            wanted = [self._DTYPES[k] for k in kinds]
            if dtype.hasobject or not any(
                    (w is None and dtype.kind == "U" and dtype.byteorder in "=<|")
                    or dtype == w for w in wanted):
                names = ", ".join("text" if w is None else str(w) for w in wanted)
                raise _Refused(name, f"dtype {dtype}, want {names}")
            size = math.prod(shape) * dtype.itemsize
            if size > info.file_size:
                raise _Refused(name, f"its header says shape {shape} ({size} bytes), more "
                                     f"than the member's {info.file_size} bytes")
            data = member.read(size)
        if len(data) != size:
            raise _Refused(name, f"truncated: {len(data)} of {size} bytes")
        return np.frombuffer(data, dtype).reshape(shape, order="F" if fortran_order else "C")


def _load(members: _Members, wanted: DetectorParams | None, resume: bool, refit: str,
          motor_contribution: bool) -> Detector:
    if str(members.read("format", "U", _TEXT_BYTES)) != FORMAT:
        raise ModelFileError("not a cdpr-gateway detector model file")
    version = members.read("format_version", "i", _TEXT_BYTES)
    if version.shape != () or int(version) != FORMAT_VERSION:
        raise ModelFileError(
            f"model format version {version}, this gateway reads version {FORMAT_VERSION}; "
            "recalibrate and save the model again")
    try:
        params = DetectorParams(**json.loads(str(members.read("params", "U", _TEXT_BYTES))))
    except (TypeError, ValueError) as error:
        raise ModelFileError(f"bad detector parameters in the file ({error})") from None
    if wanted is not None and wanted != params:
        listed = ", ".join(f"{k}: file {v!r} vs wanted {wanted.as_dict()[k]!r}"
                           for k, v in params.as_dict().items() if wanted.as_dict()[k] != v)
        raise ModelFileError(f"made with other detector parameters ({listed})")
    shape_of = Detector(params)  # the sizes the parameters imply
    dim = N_MOTORS * params.M
    limit = _HEADER_BYTES + 8 * max(
        params.K_max * dim * dim, shape_of._clean_capacity() * dim,
        shape_of._tail_length * N_MOTORS, params.S, params.samples(params.calm_average_s))
    parts = _part_classes()
    known = set(_HEAD) | {f"stream.{n}" for n in _STREAM}
    for field in dataclasses.fields(FittedState):
        if field.name in parts:
            known.add(f"{field.name}.kind")
            known |= {f"{field.name}.{sub.name}" for cls in parts[field.name].values()
                      for sub in dataclasses.fields(cls)}
        else:
            known.add(field.name)
    members.refuse_unknown(known)
    members.check_sizes(limit)
    state = _fitted_state(members, parts, params, limit)
    try:
        detector = Detector.from_fitted(params, state, refit=refit,
                                        motor_contribution=motor_contribution)
    except DetectorError as error:
        raise ModelFileError(f"{error}; recalibrate") from None
    if resume:
        _resume(members, detector, limit)
    return detector


def _fitted_state(members: _Members, parts: dict[str, dict[str, type]],
                  params: DetectorParams, limit: int) -> FittedState:
    values: dict[str, Any] = {}  # each one checked as it is read
    hints = typing.get_type_hints(FittedState)
    for field in dataclasses.fields(FittedState):
        name = field.name
        if name not in parts:
            values[name] = _typed(members, name, hints[name], limit, may_be_infinite=False)
            continue
        if f"{name}.kind" not in members.infos:
            stray = sorted(m for m in members.infos if m.startswith(f"{name}."))
            if stray:
                raise _Refused(stray[0], f"present without {name}.kind")
            values[name] = None
            continue
        kind = str(members.read(f"{name}.kind", "U", _TEXT_BYTES))
        cls = parts[name].get(kind)
        if cls is None:
            raise _Refused(f"{name}.kind", f"{kind!r} is none of {', '.join(parts[name])}")
        sub_hints = typing.get_type_hints(cls)
        values[name] = cls(**{
            sub.name: _typed(members, f"{name}.{sub.name}", sub_hints[sub.name], limit,
                             may_be_infinite=(cls, sub.name) in _MAY_BE_INFINITE)
            for sub in dataclasses.fields(cls)})
        check = _CHECKS.get(cls)  # a class without one gets the generic checks only
        if check is not None:
            check(values[name], params, name)
    state = FittedState(**values)
    _check_clean_windows(state.clean_windows, params)
    if state.refits < 0:
        raise _Refused("refits", f"{state.refits} model updates")
    return state


def _typed(members: _Members, name: str, hint: object, limit: int,
           may_be_infinite: bool) -> object:
    """A member as the type its dataclass field declares (float, int, array)."""
    if hint is float or hint is int:
        value = members.read(name, "f" if hint is float else "i", limit)
        if value.shape != ():
            raise _Refused(name, f"shape {value.shape}, want a single number")
        if not np.isfinite(value):
            raise _Refused(name, f"{value} is not a finite number")
        return hint(value)
    value = members.read(name, "fib", limit)
    if value.dtype.kind == "f":
        if np.isnan(value).any():
            raise _Refused(name, "NaN in it")
        if not may_be_infinite and np.isinf(value).any():
            raise _Refused(name, "infinite values in it")
    return value


# ------------------------------------------------------------- what the params imply
def _shape(member: str, value: np.ndarray, wanted: tuple[int, ...]) -> None:
    if value.shape != wanted:
        raise _Refused(member, f"shape {value.shape}, want {wanted}")


def _covariance_traces(member: str, factor: np.ndarray) -> np.ndarray:
    """Check a stack of precision Cholesky factors P (upper-triangular with a positive
    diagonal, as scikit-learn makes them); return trace(Sigma) of each (P P' = Sigma^-1)."""
    if (np.tril(factor, -1) != 0).any():
        raise _Refused(member, "not upper-triangular (a precision Cholesky factor is)")
    diagonal = np.diagonal(factor, axis1=-2, axis2=-1)
    if not (diagonal > 0).all():
        raise _Refused(member, "a diagonal entry is not positive")
    eye = np.broadcast_to(np.eye(factor.shape[-1]), factor.shape)
    inverse = np.linalg.solve(factor, eye)  # triangular: exact enough, and tiny
    return (inverse * inverse).sum(axis=(-2, -1))


def _threshold(member: str, value: float, bound: float, typical: str) -> None:
    if not 0 < value <= bound:
        raise _Refused(member, f"threshold {value:.6g} outside (0, {bound:.6g}], {PLAUSIBLE:g} "
                               f"times {typical}: not a model of calm data")


def _check_scales(prefix: str, model: GmmModel | RoughnessModel) -> None:
    _shape(f"{prefix}.center", model.center, (N_MOTORS,))
    _shape(f"{prefix}.scale", model.scale, (N_MOTORS,))
    if not (model.scale > 0).all():
        raise _Refused(f"{prefix}.scale", "a motor's standard deviation is not positive")


def calm_gmm_threshold(p: DetectorParams) -> float:
    """Where the largest distance of n calm windows lies: a whitened window's distance
    is chi-distributed with 4M degrees of freedom (mean <= sqrt(4M)) and 1-Lipschitz,
    so P(distance > sqrt(4M) + t) <= exp(-t^2 / 2) and the largest of the
    n = C - M + 1 calibration windows is near sqrt(4M) + sqrt(2 ln n)."""
    windows = max(p.calibration_samples - p.M + 1, 2)
    return math.sqrt(N_MOTORS * p.M) + math.sqrt(2.0 * math.log(windows))


def _check_gmm(model: GmmModel, p: DetectorParams, prefix: str) -> None:
    dim = N_MOTORS * p.M
    _check_scales(prefix, model)
    k = model.weights.shape[0] if model.weights.ndim == 1 else 0
    if not 1 <= k <= p.K_max:
        raise _Refused(f"{prefix}.weights", f"shape {model.weights.shape}, want (K,) with "
                                            f"1 <= K <= K_max = {p.K_max}")
    if (model.weights < 0).any() or abs(model.weights.sum() - 1.0) > 1e-6:
        raise _Refused(f"{prefix}.weights", f"do not sum to 1 (sum {model.weights.sum():.9g})")
    _shape(f"{prefix}.means", model.means, (k, dim))
    _shape(f"{prefix}.precision_cholesky", model.precision_cholesky, (k, dim, dim))
    _shape(f"{prefix}.bic", model.bic, (p.K_max,))
    if (model.bic == -np.inf).any() or not np.isfinite(model.bic[k - 1]):
        raise _Refused(f"{prefix}.bic", f"no finite BIC for the K = {k} chosen")
    # EM's M-step keeps sum_k w_k (Sigma_k + mu_k mu_k') equal to the data's second
    # moment, whose trace is 4M in standardised coordinates
    traces = _covariance_traces(f"{prefix}.precision_cholesky", model.precision_cholesky)
    spread = float((model.weights * traces).sum())
    if spread > PLAUSIBLE * dim:
        raise _Refused(f"{prefix}.precision_cholesky",
                       f"weighted covariance trace {spread:.6g} > {PLAUSIBLE:g} x 4M = "
                       f"{PLAUSIBLE * dim:g}: not a model of standardised torques")
    _threshold(f"{prefix}.threshold", model.threshold,
               PLAUSIBLE * calm_gmm_threshold(p) * p.threshold_scale,
               f"sqrt(4M) + sqrt(2 ln n) = {calm_gmm_threshold(p):.3g} x threshold_scale")


def _check_norm(model: NormModel, p: DetectorParams, prefix: str) -> None:
    # the file holds no torque scale to compare the power method's threshold with
    if not model.threshold > 0:
        raise _Refused(f"{prefix}.threshold", f"threshold {model.threshold} is not positive")


def _check_roughness(model: RoughnessModel, p: DetectorParams, prefix: str) -> None:
    _check_scales(prefix, model)
    _shape(f"{prefix}.precision_cholesky", model.precision_cholesky, (N_MOTORS, N_MOTORS))
    # the deviations of standardised torques from their trailing mean: trace about 4
    trace = float(_covariance_traces(f"{prefix}.precision_cholesky",
                                     model.precision_cholesky))
    if trace > PLAUSIBLE * N_MOTORS:
        raise _Refused(f"{prefix}.precision_cholesky",
                       f"deviation covariance trace {trace:.6g} > {PLAUSIBLE * N_MOTORS:g}: "
                       "not a model of standardised torques")
    # the whitened deviation power has mean 4 (4 degrees of freedom)
    _threshold(f"{prefix}.threshold", model.threshold, PLAUSIBLE * N_MOTORS * p.calm_factor,
               f"{N_MOTORS} x calm_factor")


def _check_onset(model: OnsetModel, p: DetectorParams, prefix: str) -> None:
    k = model.basis.shape[1] if model.basis.ndim == 2 else 0
    if model.basis.shape != (N_MOTORS, k) or not 1 <= k <= N_MOTORS:
        raise _Refused(f"{prefix}.basis", f"shape {model.basis.shape}, want ({N_MOTORS}, k)")
    if not np.allclose(model.basis.T @ model.basis, np.eye(k), atol=1e-9):
        raise _Refused(f"{prefix}.basis", "columns not orthonormal")
    _shape(f"{prefix}.precision_cholesky", model.precision_cholesky, (k, k))
    _covariance_traces(f"{prefix}.precision_cholesky", model.precision_cholesky)
    for name, seconds in (("short", p.onset_s), ("reference", p.onset_reference_s)):
        if getattr(model, name) != p.samples(seconds):
            raise _Refused(f"{prefix}.{name}", f"{getattr(model, name)} samples, the "
                                               f"parameters say {p.samples(seconds)}")
    # the whitened step of k differences is chi-distributed with k degrees of freedom
    _threshold(f"{prefix}.threshold", model.threshold,
               PLAUSIBLE * max(p.onset_threshold, math.sqrt(k)),
               f"max(onset_threshold, sqrt({k}))")


_CHECKS: dict[type, Callable[[Any, DetectorParams, str], None]] = {
    GmmModel: _check_gmm, NormModel: _check_norm, RoughnessModel: _check_roughness,
    OnsetModel: _check_onset}


def _check_clean_windows(windows: np.ndarray, p: DetectorParams) -> None:
    capacity = p.calibration_samples - p.M + 1
    rows = windows.shape[0] if windows.ndim == 2 else -1
    if windows.dtype != np.float64 or not 0 <= rows <= capacity:
        raise _Refused("clean_windows", f"shape {windows.shape} {windows.dtype}, want "
                                        f"(n <= {capacity}, {N_MOTORS * p.M}) float64")
    _shape("clean_windows", windows, (rows, N_MOTORS * p.M))


def _resume(members: _Members, detector: Detector, limit: int) -> None:
    """Continue the saved stream (the tail may hold non-finite samples: they give FAULT)."""
    p = detector.params
    tail = members.read("stream.tail", "f", limit)
    if tail.ndim != 2 or tail.shape[1] != N_MOTORS or tail.shape[0] > detector._tail_length:
        raise _Refused("stream.tail", f"shape {tail.shape}, want (n <= "
                                      f"{detector._tail_length}, {N_MOTORS})")
    histories = {}
    for name, longest in (("ma_history", p.S - 1),
                          ("rough_history", p.samples(p.calm_average_s) - 1)):
        value = members.read(f"stream.{name}", "i", limit)
        if value.ndim != 1 or value.shape[0] > max(longest, 0):
            raise _Refused(f"stream.{name}", f"shape {value.shape}, want (n <= {longest},)")
        histories[name] = value
    counters = members.read("stream.counters", "i", limit)
    _shape("stream.counters", counters, (len(_COUNTERS),))
    detector._tail = tail
    detector._ma_history = histories["ma_history"]
    detector._rough_history = histories["rough_history"]
    for name, value in zip(_COUNTERS, counters, strict=True):
        setattr(detector, name, int(value))
    detector._calibration = []
    detector._calibrated_samples = 0
    detector.state_ = DetectorState.MONITORING


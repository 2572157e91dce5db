"""Model files are untrusted input: every damage is refused naming the file, the member
and the reason, before anything large is decompressed or allocated. Real files only."""

from __future__ import annotations

import io
import os
import struct
import tracemalloc
import zipfile
import zlib
from pathlib import Path

import numpy as np
import pytest

from gateway.detector import (
    FORMAT_VERSION,
    Detector,
    ModelFileError,
    load_detector,
    modelfile,
    params_for,
)
from gateway.detector.modelfile import PLAUSIBLE, calm_gmm_threshold, save_detector

from .conftest import make_signal

PARAMS = params_for("adaptive", calibration_s=4.0)


@pytest.fixture(scope="module")
def good_members(tmp_path_factory) -> dict[str, bytes]:
    """The raw .npy members of a real model file of a calibrated adaptive detector."""
    detector = Detector(PARAMS)
    detector.process(make_signal(8.0, seed=5))
    path = tmp_path_factory.mktemp("good") / "stop-1.npz"
    save_detector(detector, path)
    load_detector(path, PARAMS)  # the undamaged file loads
    with zipfile.ZipFile(path) as archive:
        return {info.filename: archive.read(info) for info in archive.infolist()}


def arrays_of(members: dict[str, bytes]) -> dict[str, np.ndarray]:
    return {name.removesuffix(".npy"): np.lib.format.read_array(io.BytesIO(data))
            for name, data in members.items()}


def write(path: Path, arrays: dict[str, np.ndarray]) -> Path:
    np.savez(path, **arrays)
    return path


def refused(path: Path, *parts: str, params=PARAMS, **kw) -> str:
    with pytest.raises(ModelFileError) as caught:
        load_detector(path, params, **kw)
    message = str(caught.value)
    assert message.startswith(f"{path}: "), message
    for part in parts:
        assert part in message, message
    assert "\n" not in message
    return message


def times(name: str, factor: float):
    def change(a):
        a[name] = a[name] * factor
    return change


def put(name: str, make):
    def change(a):
        a[name] = make(a[name])
    return change


def nan_at_first(x: np.ndarray) -> np.ndarray:
    x = x.copy()
    x.flat[0] = np.nan
    return x


DAMAGES = {
    "gmm threshold x 1e6": (times("model.threshold", 1e6), "model.threshold",
                            "not a model of calm data"),
    "calm threshold x 1e6": (times("roughness.threshold", 1e6), "roughness.threshold",
                             "not a model of calm data"),
    "onset threshold x 1e6": (times("onset.threshold", 1e6), "onset.threshold",
                              "not a model of calm data"),
    "negative threshold": (times("model.threshold", -1.0), "model.threshold", "outside (0, "),
    "gmm precision x 1e-6": (times("model.precision_cholesky", 1e-6),
                             "model.precision_cholesky", "weighted covariance trace"),
    "calm precision x 1e-6": (times("roughness.precision_cholesky", 1e-6),
                              "roughness.precision_cholesky", "deviation covariance trace"),
    "NaN in a precision factor": (put("model.precision_cholesky", nan_at_first),
                                  "model.precision_cholesky", "NaN in it"),
    "inf threshold": (times("model.threshold", np.inf), "model.threshold", "not a finite"),
    "lower-triangular factor": (put("model.precision_cholesky",
                                    lambda p: np.ascontiguousarray(p.transpose(0, 2, 1))),
                                "model.precision_cholesky", "not upper-triangular"),
    "weights off": (times("model.weights", 0.5), "model.weights", "do not sum to 1"),
    "bad shape": (put("model.means", lambda m: np.hstack((m, m[:, :1]))), "model.means",
                  "shape (1, 21), want (1, 20)"),
    "too many components": (put("model.weights", lambda w: np.full(6, 1 / 6)),
                            "model.weights", "K_max = 5"),
    "wrong dtype": (put("model.means", lambda m: m.astype(np.float32)), "model.means",
                    "dtype float32, want float64"),
    "text for a number": (put("model.threshold", lambda t: np.array("3.5")),
                          "model.threshold", "dtype <U3, want float64"),
    "onset length": (put("onset.short", lambda s: s + 1), "onset.short",
                     "the parameters say 75"),
    "NaN clean window": (put("clean_windows", lambda c: np.full((3, 20), np.nan)),
                         "clean_windows", "NaN in it"),
    "negative refits": (put("refits", lambda r: np.array(-1)), "refits", "-1"),
    "unknown kind": (put("onset.kind", lambda k: np.array("os.system")), "onset.kind",
                     "is none of OnsetModel"),
}


@pytest.mark.parametrize("damage", DAMAGES, ids=list(DAMAGES))
def test_a_damaged_member_is_refused_naming_file_member_and_reason(damage, good_members,
                                                                   tmp_path):
    change, member, reason = DAMAGES[damage]
    arrays = arrays_of(good_members)
    change(arrays)
    path = write(tmp_path / "stop-1.npz", arrays)
    refused(path, f"member {member}: ", reason, "recalibrate")


def test_the_threshold_bound_sits_far_above_calm_data_and_far_below_1e6_times_it(
        good_members):
    """studies/model_bounds.py measured at most 2.1 x calm_gmm_threshold on calm data."""
    a = arrays_of(good_members)
    ratio = float(a["model.threshold"]) / calm_gmm_threshold(PARAMS)
    assert 0.5 < ratio < 2.5 < PLAUSIBLE / 5 < PLAUSIBLE < 1e6 * ratio


def test_a_missing_and_an_unknown_member_are_refused(good_members, tmp_path):
    arrays = arrays_of(good_members)
    del arrays["onset.precision_cholesky"]
    refused(write(tmp_path / "a.npz", arrays), "member onset.precision_cholesky: missing")
    arrays = arrays_of(good_members)
    arrays["model.reference"] = np.zeros(3)
    refused(write(tmp_path / "b.npz", arrays), "member model.reference: unknown member")
    arrays = arrays_of(good_members)
    del arrays["onset.kind"]
    refused(write(tmp_path / "c.npz", arrays), "member onset.basis: present without onset.kind")


def test_a_state_of_another_method_is_refused(good_members, tmp_path):
    arrays = arrays_of(good_members)
    arrays["model.kind"] = np.array("NormModel")  # model.threshold is the NormModel's field
    for name in ("center", "scale", "weights", "means", "precision_cholesky", "bic"):
        del arrays[f"model.{name}"]
    refused(write(tmp_path / "a.npz", arrays), "needs a GmmModel, the state has NormModel")


def test_an_older_format_version_is_refused_recalibrate(good_members, tmp_path):
    arrays = arrays_of(good_members)
    arrays["format_version"] = np.array(FORMAT_VERSION - 1)
    refused(write(tmp_path / "old.npz", arrays),
            f"model format version {FORMAT_VERSION - 1}, this gateway reads version "
            f"{FORMAT_VERSION}; recalibrate")


def test_the_stream_is_checked_when_resuming_only(good_members, tmp_path):
    arrays = arrays_of(good_members)
    arrays["stream.tail"] = np.zeros((1200, 4))
    path = write(tmp_path / "a.npz", arrays)
    refused(path, "member stream.tail: shape (1200, 4), want (n <= 1076, 4)", resume=True)
    assert load_detector(path, PARAMS, resume=False).onset_ is not None


# ------------------------------------------------------------ the zip container
def zip_bytes(members: dict[str, tuple[bytes, int, int, int]]) -> bytes:
    """A zip file of raw members: name -> (data as stored, method, crc32, uncompressed size).
    Built by hand so that a member may be a deflated stream of any size."""
    out, central = io.BytesIO(), io.BytesIO()
    for name, (data, method, crc, size) in members.items():
        offset = out.tell()
        raw = name.encode()
        out.write(struct.pack("<IHHHHHIIIHH", 0x04034B50, 20, 0, method, 0, 0x21, crc,
                              len(data), size, len(raw), 0) + raw)
        out.write(data)
        central.write(struct.pack("<IHHHHHHIIIHHHHHII", 0x02014B50, 20, 20, 0, method, 0,
                                  0x21, crc, len(data), size, len(raw), 0, 0, 0, 0, 0,
                                  offset) + raw)
    start = out.tell()
    out.write(central.getvalue())
    out.write(struct.pack("<IHHHHIIH", 0x06054B50, 0, 0, len(members), len(members),
                          len(central.getvalue()), start, 0))
    return out.getvalue()


def stored(data: bytes) -> tuple[bytes, int, int, int]:
    return data, zipfile.ZIP_STORED, zlib.crc32(data), len(data)


def npy_header(shape: tuple[int, ...]) -> bytes:
    header = io.BytesIO()
    np.lib.format.write_array_header_1_0(
        header, {"descr": "<f8", "fortran_order": False, "shape": shape})
    return header.getvalue()


def deflated_zeros(header: bytes, zeros: int) -> tuple[bytes, int, int, int]:
    """``header`` then ``zeros`` zero bytes, deflated: one compressed block of 16 MiB of
    zeros repeated (a full flush resets the compressor, so the blocks are identical)."""
    chunk = 2**24
    assert zeros % chunk == 0
    compressor = zlib.compressobj(9, zlib.DEFLATED, -15)
    head = compressor.compress(header) + compressor.flush(zlib.Z_FULL_FLUSH)
    block = compressor.compress(bytes(chunk)) + compressor.flush(zlib.Z_FULL_FLUSH)
    tail = compressor.flush(zlib.Z_FINISH)
    crc = zlib.crc32(header)
    zero_chunk = bytes(chunk)
    for _ in range(zeros // chunk):
        crc = zlib.crc32(zero_chunk, crc)
    data = head + block * (zeros // chunk) + tail
    return data, zipfile.ZIP_DEFLATED, crc, len(header) + zeros


def test_a_2_gib_member_in_a_2_mb_file_is_refused_before_it_is_decompressed(good_members,
                                                                            tmp_path):
    members = {name: stored(data) for name, data in good_members.items()}
    size = 2**31
    members["model.means.npy"] = deflated_zeros(npy_header((1, size // 8)), size)
    path = tmp_path / "stop-1.npz"
    path.write_bytes(zip_bytes(members))
    assert os.path.getsize(path) < 3 * 2**20
    with zipfile.ZipFile(path) as archive:  # a well-formed zip: the member really is 2 GiB
        assert archive.getinfo("model.means.npy").file_size > size
    tracemalloc.start()
    try:
        refused(path, "member model.means: 2147483776 bytes uncompressed, more than the")
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert peak < 16 * 2**20


def test_a_header_claiming_a_huge_array_in_a_small_member_is_refused(good_members, tmp_path):
    members = {name: stored(data) for name, data in good_members.items()}
    members["model.means.npy"] = stored(npy_header((1, 2**40)) + bytes(160))
    path = tmp_path / "stop-1.npz"
    path.write_bytes(zip_bytes(members))
    refused(path, "member model.means: its header says shape (1, 1099511627776)")


def test_not_a_zip_and_an_oversized_file_are_refused(good_members, tmp_path, monkeypatch):
    path = tmp_path / "stop-1.npz"
    path.write_bytes(b"not a zip file at all")
    refused(path, "not a readable detector model file")
    path.write_bytes(zip_bytes({name: stored(data) for name, data in good_members.items()}))
    load_detector(path, PARAMS)
    monkeypatch.setattr(modelfile, "MAX_FILE_BYTES", 1000)
    refused(path, "more than the 1000 a model file may have")


def test_a_symbolic_link_or_a_fifo_is_not_read(good_members, tmp_path):
    real = tmp_path / "real.npz"
    real.write_bytes(zip_bytes({name: stored(data) for name, data in good_members.items()}))
    link = tmp_path / "stop-1.npz"
    link.symlink_to(real)
    refused(link, "is a symbolic link")
    fifo = tmp_path / "stop-2.npz"
    os.mkfifo(fifo)
    refused(fifo, "not a regular file")  # returns: a FIFO does not block the load


def test_the_members_are_the_dataclass_fields(good_members):
    """The layout follows the model dataclasses: a field added to one is saved and
    loaded with no change to the model file code."""
    import dataclasses

    from gateway.detector import FittedState, GmmModel, OnsetModel, RoughnessModel

    expected = {"format", "format_version", "params", "model.kind", "roughness.kind",
                "onset.kind", "stream.tail", "stream.ma_history", "stream.rough_history",
                "stream.counters"}
    for part, cls in (("model", GmmModel), ("roughness", RoughnessModel),
                      ("onset", OnsetModel)):
        expected |= {f"{part}.{f.name}" for f in dataclasses.fields(cls)}
    expected |= {f.name for f in dataclasses.fields(FittedState)} - {"model", "roughness",
                                                                     "onset"}
    assert set(arrays_of(good_members)) == expected

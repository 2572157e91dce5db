"""Binary cache of parsed recordings, keyed by the SHA-256 of the file's bytes.

Entries are uncompressed ``.npz`` files under ``$CDPR_CACHE_DIR`` (default
``~/.cache/cdpr-gateway``), named ``recording-v<FORMAT>-<sha256>.npz``. The
key is the content, not the name or mtime, so a copied or touched file still
hits and an edited one never does. SHA-256 because it measured as fast as
any of hashlib's hashes here (about 1.2 GB/s with the CPU's SHA extensions,
with sha1 close and blake2b, md5 slower; see docs/RECORDINGS.md). Entries
are written atomically; a corrupt entry is ignored (logged) and rebuilt; an
unwritable cache is logged and skipped.
Cache problems never change the data returned.
"""

from __future__ import annotations

import hashlib
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from gateway._atomic import atomic_write

__all__ = ["CachedValues", "cache_dir", "content_digest", "entry_path", "load", "store"]

FORMAT = 1  # bump when the parser's output for a given file could change
_log = logging.getLogger("gateway.recordings")


@dataclass(frozen=True)
class CachedValues:
    """What a cache entry holds: the parsed values of one recording's bytes."""

    time_s: np.ndarray
    torque: np.ndarray
    calibration_s: float
    duration_s: float
    sync_s: float
    start_datetime: str | None  # ISO 8601


def cache_dir() -> Path:
    """``$CDPR_CACHE_DIR``, or ``~/.cache/cdpr-gateway`` when it is unset or empty."""
    return Path(os.environ.get("CDPR_CACHE_DIR") or "~/.cache/cdpr-gateway").expanduser()


def content_digest(path: str | Path) -> str:
    """Hex SHA-256 of the file's bytes."""
    with open(path, "rb") as handle:
        return hashlib.file_digest(handle, "sha256").hexdigest()


def entry_path(digest: str) -> Path:
    return cache_dir() / f"recording-v{FORMAT}-{digest}.npz"


def load(digest: str) -> CachedValues | None:
    """The entry for ``digest``; None when there is none or it is unreadable (logged)."""
    path = entry_path(digest)
    try:
        with np.load(path, allow_pickle=False) as entry:
            meta = json.loads(str(entry["meta"]))
            values = CachedValues(
                time_s=entry["time_s"],
                torque=entry["torque"],
                calibration_s=float(meta["calibration_s"]),
                duration_s=float(meta["duration_s"]),
                sync_s=float(meta["sync_s"]),
                start_datetime=meta["start_datetime"],
            )
    except FileNotFoundError:
        return None
    except Exception as error:  # any damage (zip, npy header, JSON, keys) means: rebuild
        _log.warning("ignoring unreadable cache entry %s (%s); parsing the text", path, error)
        return None
    n = values.time_s.shape[0]
    if (
        values.time_s.dtype != np.float64
        or values.time_s.shape != (n,)
        or values.torque.dtype != np.float64
        or values.torque.shape != (n, 4)
        or n == 0
    ):
        _log.warning("ignoring cache entry %s with wrong array shapes; parsing the text", path)
        return None
    return values


def store(digest: str, values: CachedValues) -> None:
    """Write the entry for ``digest`` atomically; on failure log a warning and go on."""
    path = entry_path(digest)
    meta = {
        "calibration_s": values.calibration_s,
        "duration_s": values.duration_s,
        "sync_s": values.sync_s,
        "start_datetime": values.start_datetime,
    }
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as handle:
            np.savez(handle, time_s=values.time_s, torque=values.torque, meta=json.dumps(meta))
    except OSError as error:
        _log.warning("cannot write recording cache %s (%s); going on without it", path, error)

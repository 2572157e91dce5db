"""Where a robot's per-stop models live on disk, and how they are read back and saved.

One file per stop, ``<models_dir>/<robot>/stop-<N>.npz`` (docs/INTERFACES.md, model
files), written atomically and durably by :func:`gateway.detector.save_detector`. The
robot's folder is the gateway's own: a symbolic link there, or at the file, is refused
rather than written through. What to do with a loaded model (probation) and when to
save one (confirmed on calm data) is the pipeline's business, not this module's.
"""

from __future__ import annotations

import logging
import re
from pathlib import Path

from gateway.detector import Detector, DetectorParams, ModelFileError, load_detector, save_detector

__all__ = ["ModelStore", "model_path"]

_log = logging.getLogger("gateway.runtime")
_MODEL_FILE = re.compile(r"^stop-(\d{1,5})\.npz$")


def model_path(models_dir: Path, robot: str, stop_id: int) -> Path:
    """Where the model of ``robot`` at ``stop_id`` is kept."""
    return models_dir / robot / f"stop-{stop_id}.npz"


class ModelStore:
    """The model files of one robot in ``models_dir`` (None: nothing is kept on disk)."""

    def __init__(self, models_dir: Path | None, robot: str) -> None:
        self.models_dir = models_dir
        self.robot = robot

    def load_all(self, params: DetectorParams) -> dict[int, Detector]:
        """Every usable saved model of the robot, by stop.

        A file that cannot be used (other parameters, corrupt, old format) is logged
        and left out: that stop calibrates afresh and overwrites it.
        """
        if self.models_dir is None:
            return {}
        folder = self.models_dir / self.robot
        loaded = {}
        for path in sorted(folder.glob("stop-*.npz")) if folder.is_dir() else ():
            match = _MODEL_FILE.match(path.name)
            if match is None:
                continue
            stop_id = int(match[1])
            try:
                loaded[stop_id] = load_detector(path, params, resume=False, refit="async")
            except ModelFileError as error:
                _log.warning("event=model_refused robot=%s stop=%d file=%s reason=%r "
                             "action=recalibrate", self.robot, stop_id, path, str(error))
                continue
            _log.info("event=model_loaded robot=%s stop=%d file=%s trust=after_check",
                      self.robot, stop_id, path)
        return loaded

    def save(self, stop_id: int, detector: Detector) -> bool:
        """Save the stop's model; True when a file was written. A failure is logged (the
        model stays in use; the next change tries again)."""
        if self.models_dir is None:
            return False
        path = model_path(self.models_dir, self.robot, stop_id)
        try:
            save_detector(detector, path, own_directory=True)
        except (OSError, ModelFileError) as error:
            _log.error("event=model_save_failed robot=%s stop=%d file=%s reason=%r",
                       self.robot, stop_id, path, str(error))
            return False
        _log.info("event=model_saved robot=%s stop=%d file=%s", self.robot, stop_id, path)
        return True

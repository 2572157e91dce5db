"""Errors of the detector.

    GatewayError
     └── DetectorError
         ├── CalibrationError   calibration data unusable (non-finite, constant, too short)
         └── ModelFileError     a saved model file is unreadable, of another version,
                                or made with other parameters
"""

from __future__ import annotations

from gateway.errors import GatewayError

__all__ = ["DetectorError", "CalibrationError", "ModelFileError"]


class DetectorError(GatewayError):
    """Base of every detector error."""


class CalibrationError(DetectorError):
    """The calibration (or refit) data cannot give a model; says what to change."""


class ModelFileError(DetectorError):
    """A model file cannot be used; the message names the file and the reason."""

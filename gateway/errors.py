"""The root of every exception the gateway raises, and the errors shared between its parts.

Catch :class:`GatewayError` to handle anything the gateway refuses or cannot do;
the errors that describe bad input keep :class:`ValueError` as a second base, and
the errors of a failed start :class:`RuntimeError`, so callers that caught those
before still do::

    GatewayError
    ├── ConfigError             (ValueError) a config file: file, key, reason  gateway.config
    ├── RecordingError          (ValueError) a recording or label file: path, line, reason
    │                                                                     gateway.recordings
    ├── DetectorError           the detector's numerics               gateway.detector
    │   ├── CalibrationError    calibration data that cannot give a model
    │   └── ModelFileError      a saved model file that cannot be used
    ├── PlcLinkError            talking to the PLC (its own tree)     gateway.plc
    ├── FlagServerError         (RuntimeError) the OPC-UA server cannot start, or was
    │                           asked something impossible            gateway.opcua
    ├── RecalibrationRefused    a Recalibrate that cannot be done at all (the OPC-UA call
    │                           answers BadInvalidState with the reason)
    ├── GatewayStartError       (RuntimeError) the runtime cannot start  gateway.runtime
    ├── GatewayFailed           (RuntimeError) a robot's task died       gateway.runtime
    └── DemoError               (click.ClickException) the demo cannot run  gateway.demo
"""

from __future__ import annotations

__all__ = ["FlagServerError", "GatewayError", "RecalibrationRefused"]


class GatewayError(Exception):
    """Base of every exception raised by the ``gateway`` package."""


class FlagServerError(GatewayError, RuntimeError):
    """The OPC-UA flag server cannot start or was asked something impossible; says why."""


class RecalibrationRefused(GatewayError):
    """Recalibrate cannot be done at all (no stop visited yet, no answer from the gateway);
    the message says why, and the OPC-UA call answers BadInvalidState with it."""

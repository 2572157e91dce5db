"""Every exception the gateway raises has one root, GatewayError, and keeps the standard
base its callers caught before (ValueError for bad input, RuntimeError for a failed start)."""

from __future__ import annotations

import click
import pytest

from gateway.config import ConfigError
from gateway.demo import DemoError
from gateway.detector import CalibrationError, DetectorError, ModelFileError
from gateway.errors import FlagServerError, GatewayError, RecalibrationRefused
from gateway.plc import PlcLinkError, PlcUnreachable, WriteNotAllowed
from gateway.recordings import RecordingError
from gateway.runtime.app import GatewayFailed, GatewayStartError


@pytest.mark.parametrize("error, standard", [
    (ConfigError, ValueError),
    (RecordingError, ValueError),
    (DetectorError, Exception),
    (CalibrationError, DetectorError),
    (ModelFileError, DetectorError),
    (PlcLinkError, Exception),
    (PlcUnreachable, PlcLinkError),
    (WriteNotAllowed, PlcLinkError),
    (FlagServerError, RuntimeError),
    (RecalibrationRefused, Exception),
    (GatewayStartError, RuntimeError),
    (GatewayFailed, RuntimeError),
    (DemoError, click.ClickException),
])
def test_every_error_is_a_gateway_error_and_keeps_its_standard_base(error, standard):
    assert issubclass(error, GatewayError)
    assert issubclass(error, standard)


def test_a_config_error_caught_as_gateway_error_still_names_file_and_key(tmp_path):
    from gateway.config import load_config

    path = tmp_path / "gateway.toml"
    path.write_text("[[robots]]\nams_port = 0\n", encoding="utf-8")
    with pytest.raises(GatewayError, match=r"gateway\.toml: robots\[0\]\.ams_port: "):
        load_config(path)

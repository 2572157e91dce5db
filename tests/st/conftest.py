"""Shared fixtures: the project in twincat_st/ is parsed and compiled once per session."""

from __future__ import annotations

from pathlib import Path

import pytest

from plc_mock.st import load_project

TWINCAT_ST = Path(__file__).resolve().parents[2] / "twincat_st"


@pytest.fixture(scope="session")
def project():
    return load_project(TWINCAT_ST)

"""RobotStatus and DetectorState: the safe default, the PLC enum values, refused impossibilities."""

from __future__ import annotations

import dataclasses

import pytest

from gateway.status import DetectorState, RobotStatus


def test_default_status_is_offline_and_not_safe() -> None:
    status = RobotStatus()
    assert status.state is DetectorState.OFFLINE
    assert status.safe_to_proceed is False
    assert dataclasses.is_dataclass(status)
    with pytest.raises(dataclasses.FrozenInstanceError):
        status.safe_to_proceed = True  # type: ignore[misc]


def test_detector_state_matches_the_plc_enum() -> None:
    assert {s.name: int(s) for s in DetectorState} == {
        "OFFLINE": 0,
        "CALIBRATING": 1,
        "MONITORING": 2,
        "UPDATING": 3,
        "FAULT": 4,
    }


@pytest.mark.parametrize(
    "kwargs",
    [
        {"safe_to_proceed": True, "state": DetectorState.CALIBRATING},
        {"safe_to_proceed": True, "state": DetectorState.MONITORING, "anomaly": True},
        {"safe_to_proceed": True},  # OFFLINE
        {"heartbeat": 2**32},
        {"stop_id": -1},
        {"motor_contribution": (0.5, 0.5)},
    ],
)
def test_impossible_status_is_refused(kwargs: dict) -> None:
    with pytest.raises(ValueError):
        RobotStatus(**kwargs)

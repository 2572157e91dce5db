"""What the gateway knows about one robot at one moment: the verdict and its context.

The runtime builds a :class:`RobotStatus` each time a robot's detector
pipeline updates and hands it to every sink (the PLC write-back, the OPC-UA
flag server, metrics). It is a frozen value, checked on construction, so a
sink never has to guess at ranges or types.

:class:`DetectorState` mirrors the PLC's ``E_DetectorState`` (docs/INTERFACES.md
section 3) value for value.

The default status is the safe one: OFFLINE, not safe to proceed.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass
from enum import IntEnum

__all__ = ["DetectorState", "RobotStatus", "per_motor"]

_UINT16_MAX = 0xFFFF
_UINT32_MAX = 0xFFFF_FFFF
_UINT64_MAX = 0xFFFF_FFFF_FFFF_FFFF


def per_motor(values: Iterable[float]) -> tuple[float, float, float, float]:
    """One value per motor (four), as floats; ValueError for another count."""
    first, second, third, fourth = (float(v) for v in values)
    return first, second, third, fourth


class DetectorState(IntEnum):
    """The detector's state; values equal the PLC's E_DetectorState (an INT)."""

    OFFLINE = 0
    CALIBRATING = 1
    MONITORING = 2
    UPDATING = 3
    FAULT = 4


@dataclass(frozen=True, slots=True)
class RobotStatus:
    """One robot's detector status as published to the PLC and to OPC-UA clients.

    ``relative_distance`` is the moving-average distance over the threshold
    (anomaly when > 1; NaN is allowed and means "no evaluation yet").
    ``motor_contribution`` is each motor's share of that distance.
    ``heartbeat`` is the last value written to the PLC's ``nHeartbeat``.

    Raises ``ValueError`` on construction when a counter is outside its
    OPC-UA type (UInt16/UInt32/UInt64), ``motor_contribution`` does not hold
    four numbers, or a status claims safe while not MONITORING/UPDATING or
    while an anomaly is flagged.
    """

    anomaly: bool = False
    safe_to_proceed: bool = False
    relative_distance: float = math.nan
    state: DetectorState = DetectorState.OFFLINE
    model_updates: int = 0
    heartbeat: int = 0
    samples_processed: int = 0
    samples_lost: int = 0
    stop_id: int = 0
    motor_contribution: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 0.0)

    def __post_init__(self) -> None:
        object.__setattr__(self, "state", DetectorState(self.state))
        object.__setattr__(self, "relative_distance", float(self.relative_distance))
        object.__setattr__(
            self, "motor_contribution", tuple(float(x) for x in self.motor_contribution)
        )
        if len(self.motor_contribution) != 4:
            raise ValueError(
                f"motor_contribution needs 4 values, got {len(self.motor_contribution)}"
            )
        for name, upper in (
            ("model_updates", _UINT32_MAX),
            ("heartbeat", _UINT32_MAX),
            ("samples_processed", _UINT64_MAX),
            ("samples_lost", _UINT64_MAX),
            ("stop_id", _UINT16_MAX),
        ):
            value = getattr(self, name)
            if not 0 <= value <= upper:
                raise ValueError(f"{name} = {value} is outside 0..{upper}")
        # Fail safe: a status that says "go" must come from a working detector
        # that sees no anomaly; anything else is a bug upstream, refused here.
        if self.safe_to_proceed and (
            self.anomaly or self.state not in (DetectorState.MONITORING, DetectorState.UPDATING)
        ):
            raise ValueError(
                f"safe_to_proceed=True is impossible with anomaly={self.anomaly} "
                f"in state {self.state.name}"
            )

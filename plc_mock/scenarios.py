"""Named fan schedules for the simulator: the paper's 14 tests and a few demos.

This module owns *when* the fan blows (and at which level); the physics of
what that does to the torques is :mod:`plc_mock.simulator`. A
:class:`Scenario` has a native duration and one of four patterns:

* :class:`NoWind` -- the fan stays off.
* :class:`Cycles` -- periodic gusts from ``first_on_s`` (paper type 1);
  ``--hours`` truncates or extends the period pattern; a recording shorter
  than the first rest plus two whole cycles gets the pattern compressed in
  time so that exactly two cycles fit.
* :class:`RestThenCycles` -- a long rest, then on/off cycles in a final block
  (paper type 2). With ``hours >= 2 x block`` the block keeps its native
  length and cycles and the rest absorbs the change; with shorter hours the
  block becomes the second half of the recording and its cycles shrink in
  proportion (same number of gusts).
* :class:`RandomGusts` -- after a rest (a fixed fraction of the duration),
  segments of 1..20 min at random levels, 0 meaning off (paper type 3). The
  segments derive from the seed; the first one after the rest always blows.
  ``--hours`` keeps the rest fraction and fills the remainder.

Label intervals are the fan-on intervals (from switch-on to switch-off;
level changes without a switch-off are one interval).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from plc_mock.simulator import CdprParameters, FanInterval

__all__ = [
    "Cycles",
    "NoWind",
    "RandomGusts",
    "RestThenCycles",
    "SCENARIOS",
    "Scenario",
    "ScenarioRun",
    "UnknownScenarioError",
    "get_scenario",
]

_SCHEDULE_STREAM = 0x5C4E  # keeps the schedule's random stream apart from the physics streams


class UnknownScenarioError(ValueError):
    """A scenario name that is not in :data:`SCENARIOS`."""


@dataclass(frozen=True)
class NoWind:
    """The fan never runs."""

    def schedule(self, duration_s: float, native_duration_s: float,
                 rng: np.random.Generator) -> tuple[FanInterval, ...]:
        return ()


@dataclass(frozen=True)
class Cycles:
    """Gust k runs from ``first_on_s + k * (on_s + off_s)`` for ``on_s`` at
    ``levels[k % len(levels)]``; the pattern is cut at the end of the recording."""

    first_on_s: float
    on_s: float
    off_s: float
    levels: tuple[int, ...]

    def schedule(self, duration_s: float, native_duration_s: float,
                 rng: np.random.Generator) -> tuple[FanInterval, ...]:
        # A recording too short for two whole cycles gets the pattern compressed
        # to fit two, so short runs still hold gusts and the calm after them.
        two_cycles_s = self.first_on_s + 2.0 * (self.on_s + self.off_s)
        scale = min(1.0, duration_s / two_cycles_s)
        return _cycles(self.first_on_s * scale, self.on_s * scale, self.off_s * scale,
                       self.levels, duration_s)


@dataclass(frozen=True)
class RestThenCycles:
    """Rest, then gusts of ``on_s`` every ``on_s + off_s`` through the last
    ``block_s`` of the recording (starting with a gust)."""

    block_s: float
    on_s: float
    off_s: float
    levels: tuple[int, ...]

    def schedule(self, duration_s: float, native_duration_s: float,
                 rng: np.random.Generator) -> tuple[FanInterval, ...]:
        if duration_s >= 2.0 * self.block_s:
            block_s, scale = self.block_s, 1.0
        else:
            block_s = duration_s / 2.0
            scale = block_s / self.block_s
        start_s = duration_s - block_s
        return _cycles(start_s, self.on_s * scale, self.off_s * scale, self.levels, duration_s)


@dataclass(frozen=True)
class RandomGusts:
    """Rest for ``rest_fraction`` of the recording, then back-to-back segments
    of ``segment_s`` (uniform, whole seconds) at levels drawn from ``levels``
    (0 = off); the first segment after the rest is never off."""

    rest_fraction: float
    levels: tuple[int, ...] = (0, 1, 2, 3)
    segment_s: tuple[float, float] = (60.0, 1200.0)

    def schedule(self, duration_s: float, native_duration_s: float,
                 rng: np.random.Generator) -> tuple[FanInterval, ...]:
        intervals: list[FanInterval] = []
        t = self.rest_fraction * duration_s
        windy_levels = tuple(level for level in self.levels if level > 0)
        first = True
        while t < duration_s:
            length_s = float(np.round(rng.uniform(*self.segment_s)))
            choices = windy_levels if first else self.levels
            level = int(choices[rng.integers(len(choices))])
            first = False
            end_s = min(t + length_s, duration_s)
            if level > 0:
                if intervals and intervals[-1].end_s == t and intervals[-1].level == level:
                    intervals[-1] = FanInterval(intervals[-1].start_s, end_s, level)
                else:
                    intervals.append(FanInterval(t, end_s, level))
            t = end_s
        return tuple(intervals)


def _cycles(first_on_s: float, on_s: float, off_s: float, levels: tuple[int, ...],
            duration_s: float) -> tuple[FanInterval, ...]:
    intervals = []
    k = 0
    while (start_s := first_on_s + k * (on_s + off_s)) < duration_s:
        intervals.append(FanInterval(start_s, min(start_s + on_s, duration_s),
                                     levels[k % len(levels)]))
        k += 1
    return tuple(intervals)


Pattern = NoWind | Cycles | RestThenCycles | RandomGusts


@dataclass(frozen=True)
class ScenarioRun:
    """What the simulator needs for one recording of a scenario."""

    schedule: tuple[FanInterval, ...]
    duration_s: float
    calibration_s: float
    parameters: CdprParameters


@dataclass(frozen=True)
class Scenario:
    """A named preset: native duration, calibration, fan pattern, physics."""

    name: str
    description: str
    duration_h: float
    pattern: Pattern
    paper_test: int | None = None
    calibration_s: float = 10.0
    """Leading seconds declared anomaly-free (``Calibracion:``); the paper's files use 10 s."""
    parameters: CdprParameters = field(default_factory=CdprParameters)

    def build(self, seed: int = 0, hours: float | None = None) -> ScenarioRun:
        """The schedule for ``hours`` (default: the native duration).

        Raises ValueError when hours is not a positive finite number, leaves
        no time after the calibration or puts a gust inside it."""
        duration_h = self.duration_h if hours is None else hours
        if not (isinstance(duration_h, int | float) and math.isfinite(duration_h)
                and duration_h > 0):
            raise ValueError(f"hours must be a positive number, got {hours!r}")
        duration_s = round(float(duration_h) * 3600.0, 2)
        if duration_s <= self.calibration_s:
            raise ValueError(f"hours={hours!r} ({duration_s} s) leaves no time after the "
                             f"{self.calibration_s} s calibration of scenario {self.name!r}")
        rng = np.random.default_rng([seed, _SCHEDULE_STREAM])
        schedule = self.pattern.schedule(duration_s, self.duration_h * 3600.0, rng)
        if schedule and schedule[0].start_s < self.calibration_s:
            raise ValueError(f"hours={hours!r} is too short for scenario {self.name!r}: its "
                             f"first gust would start inside the {self.calibration_s} s "
                             "calibration")
        return ScenarioRun(schedule, duration_s, self.calibration_s, self.parameters)


_MIN = 60.0
_HOUR = 3600.0


def _paper(test: int, description: str, pattern: Pattern, duration_h: float = 12.0) -> Scenario:
    return Scenario(f"paper-{test:02d}", description, duration_h, pattern, paper_test=test)


def _ten_twenty(level: int) -> Cycles:
    """The paper's "10/20 min": 10 min on in every 20 min, rest first."""
    return Cycles(10 * _MIN, 10 * _MIN, 10 * _MIN, (level,))


def _one_two_hours(level: int) -> Cycles:
    """The paper's "1/2 hour": 1 h on in every 2 h, rest first (Fig. 6a: calm at 2-3 h, 4-5 h)."""
    return Cycles(_HOUR, _HOUR, _HOUR, (level,))


def _rest_then_ten_twenty(block_h: float, level: int) -> RestThenCycles:
    return RestThenCycles(block_h * _HOUR, 10 * _MIN, 10 * _MIN, (level,))


_DEFAULT = CdprParameters()

_PRESETS: tuple[Scenario, ...] = (
    _paper(1, "Type 1. 10/20 min on/off cycles, wind strength 3", _ten_twenty(3)),
    _paper(2, "Steady conditions, no anomalies", NoWind()),
    _paper(3, "Type 2. 10/20 min on/off cycles in the last 2 hours, wind strength 1",
           _rest_then_ten_twenty(2.0, 1)),
    _paper(4, "Type 1. 10/20 min on/off cycle, wind strength 2", _ten_twenty(2)),
    _paper(5, "Type 1. 1/2 hour on/off cycle, wind strength 1", _one_two_hours(1)),
    _paper(6, "Type 1. 1/2 hour on/off cycle, wind strength 3", _one_two_hours(3)),
    _paper(7, "Type 3. 6 hour test, variable wind strength in the last 5 hours",
           RandomGusts(rest_fraction=1.0 / 6.0), duration_h=6.0),
    _paper(8, "Type 3. 45 min test, anomalies in the last 15 min, wind strength 3",
           RandomGusts(rest_fraction=2.0 / 3.0, levels=(0, 3)), duration_h=0.75),
    _paper(9, "Type 1. 10/20 min on/off cycle, wind strength 1", _ten_twenty(1)),
    _paper(10, "Type 2. 2 hour test, 10/20 min on/off cycle in the last hour, wind strength 1",
           _rest_then_ten_twenty(1.0, 1), duration_h=2.0),
    _paper(11, "Type 2. 10 hour test, 10/20 min on/off cycle in the last 2 hours, "
               "wind strength 1", _rest_then_ten_twenty(2.0, 1), duration_h=10.0),
    _paper(12, "Type 2. 10/20 min on/off cycle in the last 2 hours, wind strength 3",
           _rest_then_ten_twenty(2.0, 3)),
    _paper(13, "Type 3. 20 hour test, variable strength anomalies in the last 10 hours",
           RandomGusts(rest_fraction=0.5), duration_h=20.0),
    _paper(14, "Type 3. 3 hour test, 20/30 min anomalies, alternate wind strengths 1 and 3",
           Cycles(30 * _MIN, 20 * _MIN, 10 * _MIN, (1, 3)), duration_h=3.0),
    Scenario("calm", "No wind, no thermal drift: drive noise only (a stationary baseline)",
             1.0, NoWind(),
             parameters=replace(_DEFAULT, drift_common_rms=0.0, drift_per_motor_rms=0.0)),
    Scenario("gust-cycles", "Demo: 2 min gusts every 5 min at levels 2, 1, 3, first at 3 min",
             0.5, Cycles(3 * _MIN, 2 * _MIN, 3 * _MIN, (2, 1, 3))),
    Scenario("drift-only", "No wind, thermal drift doubled: a stress test for model updates",
             12.0, NoWind(),
             parameters=replace(_DEFAULT, drift_common_rms=2 * _DEFAULT.drift_common_rms,
                                drift_per_motor_rms=2 * _DEFAULT.drift_per_motor_rms)),
)

SCENARIOS: dict[str, Scenario] = {scenario.name: scenario for scenario in _PRESETS}
"""Every preset by name."""


def get_scenario(name: str) -> Scenario:
    """The preset called ``name``; UnknownScenarioError lists the known names."""
    try:
        return SCENARIOS[name]
    except KeyError:
        known = ", ".join(SCENARIOS)
        raise UnknownScenarioError(f"unknown scenario {name!r}; known scenarios: {known}") from None

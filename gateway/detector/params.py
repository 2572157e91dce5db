"""Detector methods and their parameters.

One frozen :class:`DetectorParams` holds every tunable of every method; a
method ignores the ones it does not use. ``--set NAME=VALUE`` on the command
line and ``[detector]`` in the TOML config both go through
:func:`params_for` / :func:`parse_assignment`, so names, types and checks live
in one place.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

__all__ = [
    "METHODS",
    "DEFAULT_METHOD",
    "Bounds",
    "DEFAULTS",
    "DetectorParams",
    "PARAMETERS",
    "check_value",
    "params_for",
    "parse_assignment",
]

#: Every method, the project's default first.
METHODS: tuple[str, ...] = ("adaptive", "paper", "no-update", "power")
DEFAULT_METHOD = "adaptive"


@dataclass(frozen=True)
class Bounds:
    """What values a parameter takes: a number within ``[low, high]`` (an end in
    ``open_ends`` excluded), or one of ``choices``. Every bound is finite."""

    low: float | None = None
    high: float | None = None
    open_ends: str = ""  # "low", "high" or "low high"
    choices: tuple[str, ...] = ()

    def problem(self, name: str, kind: type, value: object) -> str | None:
        """Why ``value`` is not a valid ``name`` of type ``kind``; None when it is."""
        if kind is str:
            if value not in self.choices:
                return f"{name} must be one of {', '.join(map(repr, self.choices))}, got {value!r}"
            return None
        if isinstance(value, bool) or not isinstance(value, int | float) or (
                kind is int and not isinstance(value, int)):
            return f"{name} must be {'an integer' if kind is int else 'a number'}, got {value!r}"
        if not math.isfinite(value):
            return f"{name} must be finite, got {value!r}"
        low_open, high_open = "low" in self.open_ends, "high" in self.open_ends
        if self.low is not None and (value <= self.low if low_open else value < self.low):
            sign = ">" if low_open else ">="
            return f"{name} must be {sign} {_number(self.low)}, got {value!r}"
        if self.high is not None and (value >= self.high if high_open else value > self.high):
            sign = "<" if high_open else "<="
            return f"{name} must be {sign} {_number(self.high)}, got {value!r}"
        return None

    def describe(self) -> str:
        if self.choices:
            return " | ".join(self.choices)
        left = "(" if "low" in self.open_ends else "["
        right = ")" if "high" in self.open_ends else "]"
        return f"{left}{_number(self.low)}, {_number(self.high)}{right}"


def _number(value: float | None) -> str:
    return str(int(value)) if value is not None and float(value).is_integer() else f"{value:g}"


def _param(default: object, help: str, *, low: float | None = None, high: float | None = None,
           open_ends: str = "", choices: tuple[str, ...] = (), tunable: bool = True):
    """A DetectorParams field: its default, bounds and one line of help, declared once."""
    bounds = Bounds(low, high, open_ends, choices)
    return field(default=default, metadata={"bounds": bounds, "help": help, "tunable": tunable})


@dataclass(frozen=True)
class DetectorParams:
    """Parameters of one detector. Times are in seconds of signal time.

    Each field declares its default, its bounds (all finite) and its help
    once; ``--set``, ``--help``, ``[detector]`` and ``[detector.params]``
    all read them from here (:data:`PARAMETERS`).
    """

    # --- the paper's parameters (section 4) ---
    M: int = _param(5, "samples per window", low=1, high=100)
    S: int = _param(100, "moving-average length in samples", low=1, high=100_000)
    gamma: float = _param(0.25, "update band (1-gamma, 1) of the moving average",
                          low=0, high=1, open_ends="low high")
    K_max: int = _param(5, "largest number of GMM components tried by BIC", low=1, high=20)
    # --- shared ---
    calibration_s: float = _param(
        10.0, "calibration length in s (evaluate: the recording's Calibracion header)",
        low=0, high=3600, open_ends="low")
    sample_rate_hz: float = _param(100.0, "samples per second", low=0, high=100_000,
                                   open_ends="low", tunable=False)
    random_state: int = _param(0, "seed of the GMM fits (reproducible verdicts)",
                               low=0, high=2**32 - 1)
    max_iter: int = _param(100, "EM iterations of the calibration fit", low=1, high=10_000)
    bic_search: str = _param("greedy", "calibration K search: 'greedy' (stop at the first K "
                             "that does not lower BIC) or 'full'", choices=("greedy", "full"))
    refit_max_iter: int = _param(10, "EM iterations of a model update (K > 1 trials only "
                                 "need to lose)", low=1, high=10_000)
    reg_covar: float = _param(1e-6, "covariance regularisation relative to the data variance",
                              low=0, high=1, open_ends="low")
    refit_holdoff_s: float = _param(60.0, "least time between model updates in s",
                                    low=0, high=86_400)
    stuck_s: float = _param(1.0, "identical samples for this long mean a frozen feed: FAULT",
                            low=0, high=3600, open_ends="low")
    # --- the adaptive method (see docs/DETECTOR.md for the measurements) ---
    threshold_mode: str = _param("in-sample", "'held-out' (adaptive) or 'in-sample' (the "
                                 "paper) threshold", choices=("in-sample", "held-out"))
    threshold_scale: float = _param(1.0, "factor on the threshold", low=0, high=1000,
                                    open_ends="low")
    calm_window_s: float = _param(1.0, "adaptive: high-pass length of the calm test in s",
                                  low=0, high=600, open_ends="low")
    calm_average_s: float = _param(2.0, "adaptive: averaging length of the roughness in s",
                                   low=0, high=600, open_ends="low")
    calm_factor: float = _param(1.0, "adaptive: calm while roughness <= factor x its "
                                "calibrated limit", low=0, high=1000, open_ends="low")
    rebaseline_calm_s: float = _param(20.0, "adaptive: calm this long while raised -> "
                                      "re-baseline, s", low=0, high=3600)
    guard_s: float = _param(30.0, "adaptive: no drift update within this long of an "
                            "anomaly, s", low=0, high=3600)
    drift_confirm_s: float = _param(5.0, "adaptive: in the update band this long before a "
                                    "drift update, s", low=0, high=3600)
    fast_S: int = _param(0, "also flag when the mean of the last fast_S samples > 1 (0 = off)",
                         low=0, high=100_000)
    onset_threshold: float = _param(0.0, "onset test: flag when the whitened step of the "
                                    "torque differences exceeds this (0 = off)",
                                    low=0, high=1000)
    onset_s: float = _param(0.75, "onset test: length of the recent mean in s",
                            low=0, high=600, open_ends="low")
    onset_reference_s: float = _param(10.0, "onset test: length of the reference mean before "
                                      "it in s", low=0, high=3600, open_ends="low")
    # which behaviours are on; set by the method, not by --set
    method: str = _param("adaptive", "detector method", choices=METHODS, tunable=False)

    # ------------------------------------------------------------------ derived
    @property
    def calibration_samples(self) -> int:
        return int(round(self.calibration_s * self.sample_rate_hz))

    def samples(self, seconds: float) -> int:
        return max(1, int(round(seconds * self.sample_rate_hz)))

    @property
    def updates(self) -> bool:
        return self.method in ("paper", "adaptive")

    @property
    def uses_gmm(self) -> bool:
        return self.method != "power"

    def __post_init__(self) -> None:
        problems = [problem for name, spec in _FIELDS.items()
                    if (problem := spec.metadata["bounds"].problem(
                        name, _KINDS[name], getattr(self, name))) is not None]
        if problems:
            raise ValueError("; ".join(problems))

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


ParamValue = int | float | str  # a detector parameter's value, of its field's kind
_FIELDS = {f.name: f for f in dataclasses.fields(DetectorParams)}
# f.type is the annotation's text (postponed annotations)
_KINDS: dict[str, type] = {name: {"int": int, "float": float, "str": str}[str(f.type)]
                           for name, f in _FIELDS.items()}

#: Per-method defaults that differ from the dataclass defaults. The adaptive
#: values are justified in docs/DETECTOR.md.
_METHOD_DEFAULTS: dict[str, dict[str, ParamValue]] = {
    "adaptive": {"threshold_mode": "held-out", "fast_S": 25, "onset_threshold": 5.0},
    "paper": {},
    "no-update": {},
    "power": {},
}


def _help_line(name: str) -> str:
    spec = _FIELDS[name]
    own = "; ".join(f"{method} {values[name]}" for method, values in _METHOD_DEFAULTS.items()
                    if name in values)
    default = f"default {spec.default}" + (f"; {own}" if own else "")
    return f"{spec.metadata['help']} ({default}; {spec.metadata['bounds'].describe()})"


#: Every field's default (before a method's own defaults, :func:`params_for`).
# (a dataclass keeps each field's default as a class attribute)
DEFAULTS: dict[str, ParamValue] = {name: getattr(DetectorParams, name) for name in _FIELDS}

#: The tunable parameters (``--set`` / ``--param`` / ``[detector.params]`` names), each
#: with one line of help, its default(s) and bounds, in declaration order.
PARAMETERS: dict[str, str] = {name: _help_line(name) for name, spec in _FIELDS.items()
                              if spec.metadata["tunable"]}


def check_value(name: str, value: object) -> None:
    """Raise ValueError unless ``value`` is a valid value of the tunable ``name``."""
    if name not in PARAMETERS:
        raise ValueError(f"unknown detector parameter {name!r}; known: {', '.join(PARAMETERS)}")
    problem = _FIELDS[name].metadata["bounds"].problem(name, _KINDS[name], value)
    if problem is not None:
        raise ValueError(problem)


def params_for(method: str, **overrides: object) -> DetectorParams:
    """The parameters of ``method`` with ``overrides`` applied.

    Raises ValueError naming an unknown method or parameter, or a bad value.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    unknown = sorted(set(overrides) - set(PARAMETERS))
    if unknown:
        raise ValueError(
            f"unknown detector parameter(s) {', '.join(unknown)}; known: {', '.join(PARAMETERS)}"
        )
    values: dict[str, Any] = {**_METHOD_DEFAULTS[method], **overrides, "method": method}
    return DetectorParams(**values)  # checks every value (__post_init__)


def parse_assignment(text: str) -> tuple[str, ParamValue]:
    """Parse ``NAME=VALUE`` into a typed pair, checked against DetectorParams.

    Raises ValueError saying what is wrong (no '=', unknown name, bad type).
    """
    name, sep, raw = text.partition("=")
    name, raw = name.strip(), raw.strip()
    if not sep or not name:
        raise ValueError(f"expected NAME=VALUE, got {text!r}")
    if name not in PARAMETERS:
        raise ValueError(f"unknown detector parameter {name!r}; known: {', '.join(PARAMETERS)}")
    kind = _FIELDS[name].type
    try:
        if kind == "int":
            number = float(raw)
            if not number.is_integer():
                raise ValueError
            value: ParamValue = int(number)
        elif kind == "float":
            value = float(raw)
        else:
            value = raw
    except ValueError:
        raise ValueError(f"{name} needs a {kind} value, got {raw!r}") from None
    return name, value

"""Detector methods and their parameters.

One frozen :class:`DetectorParams` holds every tunable of every method; a
method ignores the ones it does not use. ``--set NAME=VALUE`` on the command
line and ``[detector]`` in the TOML config both go through
:func:`params_for` / :func:`parse_assignment`, so names, types and checks live
in one place.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

__all__ = [
    "METHODS",
    "DEFAULT_METHOD",
    "DetectorParams",
    "PARAM_HELP",
    "params_for",
    "parse_assignment",
]

#: Every method, the project's default first.
METHODS: tuple[str, ...] = ("adaptive", "paper", "no-update", "power")
DEFAULT_METHOD = "adaptive"


@dataclass(frozen=True)
class DetectorParams:
    """Parameters of one detector. Times are in seconds of signal time."""

    # --- the paper's parameters (section 4) ---
    M: int = 5  # samples per window
    S: int = 100  # moving-average length, samples
    gamma: float = 0.25  # update band (1 - gamma, 1)
    K_max: int = 5  # largest number of mixture components tried by BIC
    # --- shared ---
    calibration_s: float = 10.0  # length of the anomaly-free calibration at the start
    sample_rate_hz: float = 100.0
    random_state: int = 0  # seed of every GMM fit (reproducible verdicts)
    max_iter: int = 100  # EM iterations of the calibration fit
    bic_search: str = "greedy"  # "greedy": stop at the first K that does not lower BIC; "full"
    refit_max_iter: int = 10  # EM iterations of a model update (K > 1 trials only need to lose)
    reg_covar: float = 1e-6  # covariance regularisation, relative to the data variance
    refit_holdoff_s: float = 60.0  # least time between two model updates
    stuck_s: float = 1.0  # identical torque vectors for this long = frozen feed = FAULT
    # --- the adaptive method (see docs/DETECTOR.md for the measurements) ---
    threshold_mode: str = "in-sample"  # "in-sample" (paper) or "held-out"
    threshold_scale: float = 1.0  # multiplies the threshold
    calm_window_s: float = 1.0  # high-pass: deviation from the trailing mean of this length
    calm_average_s: float = 2.0  # roughness = mean whitened deviation power over this length
    calm_factor: float = 1.0  # calm while roughness <= calm_factor x the calibrated limit
    rebaseline_calm_s: float = 20.0  # calm this long during an anomaly -> re-baseline
    guard_s: float = 30.0  # no drift update on data closer than this to an anomaly
    drift_confirm_s: float = 5.0  # in the update band this long before a drift update
    fast_S: int = 0  # also flag when the average of the last fast_S samples > 1 (0: off)
    onset_threshold: float = 0.0  # onset test: flag when its whitened step > this (0: off)
    onset_s: float = 0.75  # onset test: length of the recent mean
    onset_reference_s: float = 10.0  # onset test: length of the reference mean just before it
    # which behaviours are on; set by the method, not meant for --set
    method: str = field(default="adaptive")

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
        problems = []
        if self.method not in METHODS:
            problems.append(f"method must be one of {', '.join(METHODS)}, got {self.method!r}")
        if self.fast_S < 0:
            problems.append(f"fast_S must be >= 0, got {self.fast_S}")
        if not self.onset_threshold >= 0:
            problems.append(f"onset_threshold must be >= 0, got {self.onset_threshold}")
        for name in ("M", "S", "K_max", "max_iter", "refit_max_iter"):
            if getattr(self, name) < 1:
                problems.append(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 < self.gamma < 1.0:
            problems.append(f"gamma must lie in (0, 1), got {self.gamma}")
        if self.bic_search not in ("greedy", "full"):
            problems.append(f"bic_search must be 'greedy' or 'full', got {self.bic_search!r}")
        if self.threshold_mode not in ("in-sample", "held-out"):
            problems.append(
                f"threshold_mode must be 'in-sample' or 'held-out', got {self.threshold_mode!r}"
            )
        for name in (
            "calibration_s",
            "sample_rate_hz",
            "reg_covar",
            "threshold_scale",
            "calm_window_s",
            "calm_average_s",
            "calm_factor",
            "stuck_s",
            "onset_s",
            "onset_reference_s",
        ):
            if not getattr(self, name) > 0:
                problems.append(f"{name} must be > 0, got {getattr(self, name)}")
        for name in ("refit_holdoff_s", "rebaseline_calm_s", "guard_s", "drift_confirm_s"):
            if getattr(self, name) < 0:
                problems.append(f"{name} must be >= 0, got {getattr(self, name)}")
        if problems:
            raise ValueError("; ".join(problems))

    def as_dict(self) -> dict:
        return dataclasses.asdict(self)


#: One line of help per tunable parameter (``--set`` names), shown by --help.
PARAM_HELP: dict[str, str] = {
    "M": "samples per window (5)",
    "S": "moving-average length in samples (100)",
    "gamma": "update band (1-gamma, 1) of the moving average (0.25)",
    "K_max": "largest number of GMM components tried by BIC (5)",
    "calibration_s": "calibration length in s (default: the recording's Calibracion header)",
    "random_state": "seed of the GMM fits (0)",
    "max_iter": "EM iterations of the calibration fit (100)",
    "bic_search": "calibration K search: 'greedy' (stop when BIC stops falling) or 'full'",
    "refit_max_iter": "EM iterations of a model update (10)",
    "reg_covar": "covariance regularisation relative to the data variance (1e-6)",
    "refit_holdoff_s": "least time between model updates in s (60)",
    "stuck_s": "identical samples for this long mean a frozen feed: FAULT (1.0)",
    "threshold_mode": "'held-out' (adaptive) or 'in-sample' (the paper) threshold",
    "threshold_scale": "factor on the threshold (1.0)",
    "calm_window_s": "adaptive: high-pass length of the calm test in s (1.0)",
    "calm_average_s": "adaptive: averaging length of the roughness in s (2.0)",
    "calm_factor": "adaptive: calm while roughness <= factor x its calibrated limit (1.0)",
    "rebaseline_calm_s": "adaptive: calm this long while raised -> re-baseline, s (20)",
    "guard_s": "adaptive: no drift update within this long of an anomaly, s (30)",
    "drift_confirm_s": "adaptive: in the update band this long before a drift update, s (5)",
    "fast_S": "also flag when the mean of the last fast_S samples > 1 (adaptive 25; 0 = off)",
    "onset_threshold": "onset test: flag when the whitened step of the torque differences "
                       "exceeds this (adaptive 5.0; 0 = off)",
    "onset_s": "onset test: length of the recent mean in s (0.75)",
    "onset_reference_s": "onset test: length of the reference mean before it in s (10)",
}

#: Per-method defaults that differ from the dataclass defaults. The adaptive
#: values are justified in docs/DETECTOR.md.
_METHOD_DEFAULTS: dict[str, dict[str, object]] = {
    "adaptive": {"threshold_mode": "held-out", "fast_S": 25, "onset_threshold": 5.0},
    "paper": {},
    "no-update": {},
    "power": {},
}


def params_for(method: str, **overrides: object) -> DetectorParams:
    """The parameters of ``method`` with ``overrides`` applied.

    Raises ValueError naming an unknown method or parameter, or a bad value.
    """
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r}; choose one of {', '.join(METHODS)}")
    unknown = sorted(set(overrides) - set(PARAM_HELP))
    if unknown:
        raise ValueError(
            f"unknown detector parameter(s) {', '.join(unknown)}; known: {', '.join(PARAM_HELP)}"
        )
    values = {**_METHOD_DEFAULTS[method], **overrides, "method": method}
    return DetectorParams(**values)


def parse_assignment(text: str) -> tuple[str, object]:
    """Parse ``NAME=VALUE`` into a typed pair, checked against DetectorParams.

    Raises ValueError saying what is wrong (no '=', unknown name, bad type).
    """
    name, sep, raw = text.partition("=")
    name, raw = name.strip(), raw.strip()
    if not sep or not name:
        raise ValueError(f"expected NAME=VALUE, got {text!r}")
    if name not in PARAM_HELP:
        raise ValueError(f"unknown detector parameter {name!r}; known: {', '.join(PARAM_HELP)}")
    kind = {f.name: f.type for f in dataclasses.fields(DetectorParams)}[name]
    try:
        if kind == "int":
            number = float(raw)
            if not number.is_integer():
                raise ValueError
            value: object = int(number)
        elif kind == "float":
            value = float(raw)
        else:
            value = raw
    except ValueError:
        raise ValueError(f"{name} needs a {kind} value, got {raw!r}") from None
    return name, value

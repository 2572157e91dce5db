"""Physically based torque simulator of the paper's 4-cable CDPR at rest.

This module owns the physics: the platform's statics and sway, the fan's wind
on the sail, the pulley-friction split after a gust, the motors' thermal
drift, the drives' noise and quantisation. Scenarios (which fan levels when)
live in :mod:`plc_mock.scenarios`; file writing lives in
:mod:`gateway.recordings`.

Model, from the wind to the logged torque (all parameters in
:class:`CdprParameters`; docs/SIMULATOR.md explains each value):

1. Fan: a first-order lag (spin-up / spin-down time constants) from the
   scheduled level's air speed. Turbulence multiplies the along-wind speed by
   ``1 + I * n_a(t)`` and adds a cross-wind ``I * r * n_c(t)``; ``n_a`` and
   ``n_c`` are unit-variance low-pass filtered Gaussian noises.
2. Force on the sail: ``F = 1/2 rho Cd A |w| w`` (drag along the relative
   wind ``w``), horizontal.
3. Sway: each horizontal component of the force drives one lightly damped
   mode ``H(s) = w0^2 / (s^2 + 2 zeta w0 s + w0^2)``. The mode's output is
   the restoring force the cables carry; in steady state it equals the
   applied force, during gusts it rings at the mode frequency.
4. Statics: the restoring force ``R`` changes the cable tensions by the
   minimum-norm solution of ``A dtau = -R`` (``A`` = 3 x 4 matrix of cable
   unit vectors, platform -> pulley). All four cables have the same length
   and material, so their axial stiffness is equal, and the elastic
   (stiffness-weighted) solution is exactly the minimum-norm one. The
   published static tensions are the baseline; only changes are computed.
5. Friction: the tension split along the null space of ``A`` (the
   statically indeterminate internal force, cables 1/3 against 2/4) is held
   by pulley friction. When the fan switches off the platform settles to a
   fresh random split inside the friction band (zero with some
   probability), approached with a settling time constant.
6. Motors: torque = tension x winch radius x (1 + thermal gain drift). The
   drift is a common part plus a per-motor part, each a sum of slow
   sinusoids (periods of hours), zero at t = 0 (the motors are warm when the
   recording starts, as in the paper).
7. Drives: common noise (aliased 50/100 Hz supply ripple with a wandering
   mains frequency, plus broadband) and a smaller per-drive white noise; then
   the drive's torque resolution and the recording's four decimals.

Every random source has its own generator spawned from the seed, so chunked
and whole-recording generation give identical arrays whatever the chunk size.

Robustness families (:data:`FAMILIES`, docs/SIMULATOR.md "Families"): effects
that are off by default and switched on one at a time to test whether a
detector generalises beyond this model: time-correlated (AR(1), 1/f) drive
noise, a shared noise source and supply ripple entering the drives with
unequal gains, coarser quantisation, faster drift, stick-slip steps of the
internal force, larger post-gust redistribution, ambient sway and other fan
spin-up times. Each new random source draws from its own generator, spawned
after the default ones, so the default output is bit-identical to a model
without them.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field, replace
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from types import ModuleType

    from plc_mock.scenarios import Scenario

__all__ = [
    "FAMILIES",
    "AmbientSway",
    "CdprParameters",
    "ColouredDriveNoise",
    "FanInterval",
    "SimulatedChunk",
    "SharedDriveNoise",
    "SimulatedRecording",
    "StickSlip",
    "SupplyRipple",
    "UnknownFamilyError",
    "family_parameters",
    "fan_on_intervals",
    "half_force_time_s",
    "iter_chunks",
    "null_space_pattern",
    "simulate",
    "simulate_schedule",
    "static_torque_nm",
    "structure_matrix",
    "tension_change_n",
]

_CHUNK_SAMPLES = 1 << 18  # 43.7 min at 100 Hz: large enough for speed, small enough for memory
_DRIFT_GRID_S = 1.0  # time step at which the slow thermal drift is evaluated, s
_PHASE_UNITS = float(2**40)  # fixed-point units per radian of the mains-frequency wander


@dataclass(frozen=True)
class FanInterval:
    """The fan runs at ``level`` (1..3) from ``start_s`` to ``end_s`` (recording seconds)."""

    start_s: float
    end_s: float
    level: int

    def __post_init__(self) -> None:
        if self.level not in (1, 2, 3):
            raise ValueError(f"fan level must be 1, 2 or 3, got {self.level!r}")
        if not (math.isfinite(self.start_s) and math.isfinite(self.end_s)):
            raise ValueError(f"fan interval bounds must be finite, got {self}")
        if not self.end_s > self.start_s >= 0.0:
            raise ValueError(f"fan interval needs 0 <= start_s < end_s, got {self}")


def _check_gains(owner: str, gains: tuple[float, ...]) -> None:
    if len(gains) != 4 or not all(math.isfinite(g) for g in gains):
        raise ValueError(f"{owner}.gains must be four finite numbers, got {gains!r}")


@dataclass(frozen=True)
class ColouredDriveNoise:
    """Time-correlated drive noise (family; off by default).

    Real current loops have noise with memory (integrators, thermal and
    supply wander), which white noise with the same standard deviation does
    not show: a detector calibrated on 10 s sees only a few correlation
    times of it."""

    per_drive_ar1: float = 0.0
    """Lag-1 autocorrelation rho of each drive's own noise, 0 <= rho < 1. The
    per-drive noise becomes AR(1), x_k = rho x_(k-1) + sqrt(1 - rho^2) e_k,
    with the same standard deviation ``per_drive_noise_nm``; 0 is white."""
    pink_nm: float = 0.0
    """Standard deviation of an extra 1/f (pink) noise per drive, N·m."""
    pink_band_hz: tuple[float, float] = (0.01, 10.0)
    """Band in which the pink noise's spectrum falls as 1/f, Hz."""

    def __post_init__(self) -> None:
        if not 0.0 <= self.per_drive_ar1 < 1.0:
            raise ValueError(f"ColouredDriveNoise.per_drive_ar1 must be in [0, 1), got "
                             f"{self.per_drive_ar1}")
        if self.pink_nm < 0:
            raise ValueError(f"ColouredDriveNoise.pink_nm must be >= 0, got {self.pink_nm}")
        low, high = self.pink_band_hz
        if not 0.0 < low < high:
            raise ValueError(f"ColouredDriveNoise.pink_band_hz must be 0 < low < high, got "
                             f"{self.pink_band_hz}")


@dataclass(frozen=True)
class SharedDriveNoise:
    """One noise source entering every drive, with a gain per drive (family; off by default).

    The default common noise enters all four drives equally, so it cancels
    in every torque difference (it lies along (1, 1, 1, 1)). A source that
    reaches the drives through different paths (each drive's own supply
    rejection, cable shielding, current-sensor offset) has unequal gains and
    does not cancel."""

    std_nm: float = 0.0
    """Standard deviation of the source at gain 1, N·m."""
    gains: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Gain of the source in drives 1..4, 1."""
    ar1: float = 0.0
    """Lag-1 autocorrelation of the source, 0 <= rho < 1 (0: white)."""

    def __post_init__(self) -> None:
        _check_gains("SharedDriveNoise", self.gains)
        if self.std_nm < 0:
            raise ValueError(f"SharedDriveNoise.std_nm must be >= 0, got {self.std_nm}")
        if not 0.0 <= self.ar1 < 1.0:
            raise ValueError(f"SharedDriveNoise.ar1 must be in [0, 1), got {self.ar1}")


@dataclass(frozen=True)
class SupplyRipple:
    """Extra periodic supply ripple lines (family; off by default).

    Each line is ``amplitude x gain_i x cos(2 pi f t + phase)`` with a random
    phase, sampled at the torque rate (a frequency above half the rate
    aliases as it would in the PLC)."""

    lines: tuple[tuple[float, float], ...] = ()
    """(frequency Hz, amplitude N·m at gain 1) of each ripple line."""
    gains: tuple[float, float, float, float] = (1.0, 1.0, 1.0, 1.0)
    """Gain of the ripple in drives 1..4, 1."""

    def __post_init__(self) -> None:
        _check_gains("SupplyRipple", self.gains)
        for line in self.lines:
            if len(line) != 2 or not line[0] > 0 or not line[1] >= 0:
                raise ValueError(f"SupplyRipple.lines must be (frequency_hz > 0, amplitude_nm "
                                 f">= 0) pairs, got {line!r}")


@dataclass(frozen=True)
class StickSlip:
    """Random slips of the internal force while the fan is off (family; off by default).

    Pulley friction holds the statically indeterminate split of tension
    (the null-space pattern of the structure matrix). Now and then, with no
    wind, it slips: a Poisson process in calm time moves the split to a
    fresh value, approached with a short time constant."""

    rate_per_h: float = 0.0
    """Mean number of slips per hour of fan-off time, 1/h."""
    split_std_n: float = 0.0
    """Standard deviation of the split after a slip (along the unit null-space
    pattern), N. The split is held inside the friction band, so it does not
    accumulate over slips."""
    settle_s: float = 0.3
    """Time constant of a slip, s."""

    def __post_init__(self) -> None:
        if self.rate_per_h < 0 or self.split_std_n < 0:
            raise ValueError("StickSlip.rate_per_h and split_std_n must be >= 0")
        if not self.settle_s > 0:
            raise ValueError(f"StickSlip.settle_s must be > 0, got {self.settle_s}")

    @property
    def enabled(self) -> bool:
        return self.rate_per_h > 0 and self.split_std_n > 0


@dataclass(frozen=True)
class AmbientSway:
    """A small random horizontal force on the platform at all times (family; off by default).

    Room air currents and floor vibration keep the platform swaying a little
    even with the fan off. The force is band-limited Gaussian noise, one
    independent component along and one across the wind axis, and drives
    the same sway modes as the wind."""

    force_n: float = 0.0
    """Standard deviation of each horizontal component of the force, N."""
    band_hz: tuple[float, float] = (0.05, 0.3)
    """Pass band of the force (2nd-order Butterworth band-pass), Hz."""

    def __post_init__(self) -> None:
        if self.force_n < 0:
            raise ValueError(f"AmbientSway.force_n must be >= 0, got {self.force_n}")
        low, high = self.band_hz
        if not 0.0 < low < high:
            raise ValueError(f"AmbientSway.band_hz must be 0 < low < high, got {self.band_hz}")


@dataclass(frozen=True)
class CdprParameters:
    """Every physical parameter of the simulated robot, fan, motors and drives.

    Geometry and tensions are the paper's (section 3); the rest are plausible
    values chosen and justified in docs/SIMULATOR.md. Set a noise, drift or
    wind amplitude to 0 to switch that effect off.
    """

    sample_rate_hz: float = 100.0
    """Torque sampling rate of the PLC task (10 ms), samples/s."""

    # --- robot (paper, section 3) ---
    cable_vectors_m: tuple[tuple[float, float, float], ...] = (
        (-0.653, -0.397, 0.9),
        (0.653, -0.397, 0.9),
        (0.653, 0.397, 0.9),
        (-0.653, 0.397, 0.9),
    )
    """Cable vectors l_i from the platform anchor to the pulley, m, at p = (0, 0, 0.7) m."""
    static_tension_n: tuple[float, float, float, float] = (15.89, 11.19, 15.2, 12.57)
    """Cable tensions at rest, N (the published equilibrium; the baseline)."""
    winch_radius_m: float = 0.045
    """Winch drum radius, m: motor torque = tension x radius."""

    # --- wind (fan and sail) ---
    sail_area_m2: float = 0.195 * 0.195
    """Area of the 195 x 195 mm aluminium sail facing the wind, m^2."""
    sail_drag_coefficient: float = 1.17
    """Drag coefficient of a flat square plate normal to the flow (Hoerner), 1."""
    air_density_kg_m3: float = 1.20
    """Air density at 20 degC, 1013 hPa, kg/m^3."""
    fan_air_speed_m_s: tuple[float, float, float] = (2.0, 3.0, 4.0)
    """Mean air speed at the sail for fan levels 1, 2, 3, m/s."""
    wind_azimuth_deg: float = 20.0
    """Wind direction in the horizontal plane, degrees from +x towards +y."""
    fan_spin_up_s: float = 1.5
    """Time constant of the fan's speed rising to a higher level, s."""
    fan_spin_down_s: float = 4.0
    """Time constant of the fan coasting down to a lower level or off, s."""
    turbulence_intensity: float = 0.20
    """Standard deviation of the along-wind speed over its mean, 1."""
    crosswind_turbulence_ratio: float = 0.5
    """Cross-wind speed fluctuation relative to the along-wind one, 1."""
    turbulence_cutoff_hz: float = 1.5
    """Corner frequency of the 2nd-order low-pass that shapes turbulence, Hz."""

    # --- sway of the platform ---
    sway_frequency_hz: tuple[float, float] = (0.80, 1.23)
    """Natural frequencies of the along-wind and cross-wind sway modes, Hz."""
    sway_damping_ratio: float = 0.03
    """Damping ratio of both sway modes, 1 (amplitude decays with 1/(zeta w0))."""

    # --- pulley friction ---
    friction_shift_fraction: float = 0.015
    """Standard deviation of the resting split after a gust, as a fraction of
    that gust's mean tension change (2-norm over the four cables), 1."""
    friction_shift_zero_probability: float = 0.3
    """Probability that a gust leaves the split unchanged, 1."""
    friction_settle_s: float = 8.0
    """Time constant of the platform settling to its new split after the fan stops, s."""

    # --- thermal drift of the motors (gain, fraction of torque) ---
    drift_common_rms: float = 0.012
    """Long-run RMS of the gain drift shared by all motors (temperature, cable
    creep, supply), fraction of torque. With periods of days, the change over a 12-h test is
    of this order."""
    drift_per_motor_rms: float = 0.0012
    """Long-run RMS of each motor's own gain drift, fraction of torque."""
    drift_components: int = 3
    """Number of slow sinusoids summed per drift signal."""
    drift_period_range_h: tuple[float, float] = (24.0, 72.0)
    """Range of the drift sinusoids' periods (log-uniform), h."""

    # --- drive noise ---
    common_broadband_noise_nm: float = 1.5e-3
    """Standard deviation of the broadband noise common to all drives, N·m."""
    common_broadband_cutoff_hz: float = 10.0
    """Corner frequency of the 1st-order low-pass shaping the common noise, Hz."""
    ripple_50hz_nm: float = 0.6e-3
    """Amplitude of the 50 Hz supply ripple in the torque (aliased at 100 Hz), N·m."""
    ripple_100hz_nm: float = 0.8e-3
    """Amplitude of the 100 Hz (rectifier) ripple (aliased to near DC), N·m."""
    mains_frequency_hz: float = 50.0
    """Nominal mains frequency, Hz."""
    mains_frequency_deviation_hz: float = 0.02
    """Standard deviation of the mains frequency's slow wander, Hz."""
    mains_frequency_time_constant_s: float = 30.0
    """Correlation time of the mains frequency wander, s."""
    per_drive_noise_nm: float = 0.5e-3
    """Standard deviation of each drive's own white noise, N·m."""
    drive_torque_step_nm: float = 0.38e-3
    """Torque resolution of the drive: 1/1000 of the motor's standstill torque
    (EL7211 reports per mille; 0.38 N·m for the 40 mm, 2-stack AM8x12), N·m."""
    record_decimals: int = 4
    """Decimals of the torque in the recording file (the paper's files), 1."""

    # --- robustness families (off by default; see FAMILIES and docs/SIMULATOR.md) ---
    coloured_noise: ColouredDriveNoise = ColouredDriveNoise()
    """Time-correlated (AR(1), 1/f) drive noise."""
    shared_noise: SharedDriveNoise = SharedDriveNoise()
    """A noise source shared by the drives with unequal gains."""
    supply_ripple: SupplyRipple = SupplyRipple()
    """Extra supply ripple lines."""
    stick_slip: StickSlip = StickSlip()
    """Slips of the internal force in calm."""
    ambient_sway: AmbientSway = AmbientSway()
    """Ambient random force exciting the sway in calm."""

    # --- encoder columns (cosmetic, position-controlled axes) ---
    position_noise_mm: float = 0.001
    """Standard deviation of the logged cable length around its rest value, mm."""
    velocity_noise_mm_s: float = 0.008
    """Standard deviation of the logged cable speed around zero, mm/s."""

    def __post_init__(self) -> None:
        if len(self.cable_vectors_m) != 4 or len(self.static_tension_n) != 4:
            raise ValueError("the simulated CDPR has exactly four cables")
        if self.sample_rate_hz <= 0:
            raise ValueError(f"sample_rate_hz must be > 0, got {self.sample_rate_hz}")
        if not 0.0 < self.sway_damping_ratio < 1.0:
            raise ValueError(f"sway_damping_ratio must be in (0, 1), got {self.sway_damping_ratio}")
        if not 0.0 <= self.friction_shift_zero_probability <= 1.0:
            raise ValueError("friction_shift_zero_probability must be in [0, 1]")
        for name in ("fan_spin_up_s", "fan_spin_down_s", "friction_settle_s",
                     "turbulence_cutoff_hz", "common_broadband_cutoff_hz",
                     "mains_frequency_time_constant_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.drift_components < 1:
            raise ValueError("drift_components must be >= 1")

    def without_disturbances(self) -> CdprParameters:
        """The same robot with noise, drift and quantisation switched off
        (for checking the statics and dynamics alone)."""
        return replace(
            self,
            drift_common_rms=0.0,
            drift_per_motor_rms=0.0,
            common_broadband_noise_nm=0.0,
            ripple_50hz_nm=0.0,
            ripple_100hz_nm=0.0,
            per_drive_noise_nm=0.0,
            drive_torque_step_nm=0.0,
            position_noise_mm=0.0,
            velocity_noise_mm_s=0.0,
            coloured_noise=ColouredDriveNoise(),
            shared_noise=SharedDriveNoise(),
            supply_ripple=SupplyRipple(),
            stick_slip=StickSlip(),
            ambient_sway=AmbientSway(),
        )

    @property
    def drift_bound(self) -> float:
        """Largest possible |gain drift| of one motor, fraction of torque
        (each sinusoid minus its start value is at most twice its amplitude)."""
        k = self.drift_components
        per_component = math.sqrt(2.0 / k)
        return 2.0 * k * per_component * (self.drift_common_rms + self.drift_per_motor_rms)


@dataclass(frozen=True)
class SimulatedChunk:
    """Consecutive samples ``start_index .. start_index + n - 1`` of a simulation."""

    start_index: int
    time_s: np.ndarray
    """(n,) recording time of each sample, s."""
    torque_nm: np.ndarray
    """(n, 4) logged motor torques, N·m (quantised)."""
    position_mm: np.ndarray
    """(n, 4) logged cable lengths, mm."""
    velocity_mm_s: np.ndarray
    """(n, 4) logged cable speeds, mm/s."""
    fan_level: np.ndarray
    """(n,) scheduled fan level 0..3 (0 = off)."""


@dataclass(frozen=True)
class SimulatedRecording:
    """A whole simulated recording, ready for :func:`gateway.recordings.write_recording`."""

    time_s: np.ndarray
    torque_nm: np.ndarray
    position_mm: np.ndarray
    velocity_mm_s: np.ndarray
    fan_level: np.ndarray
    calibration_s: float
    duration_s: float
    schedule: tuple[FanInterval, ...]
    labels: tuple[tuple[float, float], ...]
    """True anomaly intervals: fan on, from switch-on to switch-off, s."""
    scenario: str = ""
    seed: int = 0
    parameters: CdprParameters = field(default_factory=CdprParameters)


# ---------------------------------------------------------------- statics


def structure_matrix(parameters: CdprParameters) -> np.ndarray:
    """3 x 4 matrix whose columns are the cable unit vectors (platform -> pulley):
    the cable tensions ``tau`` exert the force ``A @ tau`` on the platform."""
    vectors = np.asarray(parameters.cable_vectors_m, dtype=float)
    return (vectors / np.linalg.norm(vectors, axis=1, keepdims=True)).T


def tension_change_n(parameters: CdprParameters, force_n: np.ndarray) -> np.ndarray:
    """Tension changes (..., 4) in N that balance an external force (..., 3) in N
    on the platform: the minimum-norm solution of ``A dtau = -F``."""
    pseudo_inverse = np.linalg.pinv(structure_matrix(parameters))
    return -np.asarray(force_n, dtype=float) @ pseudo_inverse.T


def null_space_pattern(parameters: CdprParameters) -> np.ndarray:
    """Unit tension pattern (4,) that exerts no force on the platform: the
    internal force pulley friction can hold. Sign: cable 1 positive."""
    _, _, vt = np.linalg.svd(structure_matrix(parameters))
    pattern = vt[-1]
    return pattern if pattern[0] > 0 else -pattern


def static_torque_nm(parameters: CdprParameters) -> np.ndarray:
    """Motor torques at rest (4,), N·m: static tension x winch radius."""
    return np.asarray(parameters.static_tension_n, dtype=float) * parameters.winch_radius_m


def fan_on_intervals(schedule: Sequence[FanInterval]) -> tuple[tuple[float, float], ...]:
    """Label intervals: the times the fan is on at any level, adjacent or
    overlapping intervals merged (a level change is not a switch-off)."""
    merged: list[list[float]] = []
    for interval in sorted(schedule, key=lambda item: item.start_s):
        if merged and interval.start_s <= merged[-1][1]:
            merged[-1][1] = max(merged[-1][1], interval.end_s)
        else:
            merged.append([interval.start_s, interval.end_s])
    return tuple((start, end) for start, end in merged)


# ---------------------------------------------------------------- schedule-driven signals


def _level_segments(schedule: Sequence[FanInterval]) -> tuple[np.ndarray, np.ndarray]:
    """Piecewise-constant fan level: (switch times starting with 0, level from each time)."""
    times = sorted({0.0} | {i.start_s for i in schedule} | {i.end_s for i in schedule})
    times_array = np.asarray(times)
    levels = np.zeros(len(times), dtype=np.int8)
    for k, t in enumerate(times):
        active = [i.level for i in schedule if i.start_s <= t < i.end_s]
        levels[k] = max(active) if active else 0
    return times_array, levels


@dataclass(frozen=True)
class _PiecewiseExponential:
    """A signal that moves towards a piecewise-constant target with a first-order
    lag: value(t) = target_k + (start_k - target_k) exp(-(t - t_k) / tau_k)."""

    times_s: np.ndarray
    targets: np.ndarray
    start_values: np.ndarray
    time_constants_s: np.ndarray

    def __call__(self, time_s: np.ndarray) -> np.ndarray:
        k = np.searchsorted(self.times_s, time_s, side="right") - 1
        k = np.clip(k, 0, len(self.times_s) - 1)
        decay = np.exp(-(time_s - self.times_s[k]) / self.time_constants_s[k])
        return self.targets[k] + (self.start_values[k] - self.targets[k]) * decay


def _lagged(times_s: np.ndarray, targets: np.ndarray, rise_s: float, fall_s: float,
            initial: float = 0.0) -> _PiecewiseExponential:
    starts = np.empty_like(targets, dtype=float)
    taus = np.empty_like(targets, dtype=float)
    value = initial
    for k, target in enumerate(targets):
        starts[k] = value
        taus[k] = rise_s if target > value else fall_s
        if k + 1 < len(targets):
            value = target + (value - target) * math.exp(-(times_s[k + 1] - times_s[k]) / taus[k])
    return _PiecewiseExponential(times_s, np.asarray(targets, dtype=float), starts, taus)


def _fan_speed(parameters: CdprParameters, schedule: Sequence[FanInterval]) -> tuple[
        _PiecewiseExponential, np.ndarray, np.ndarray]:
    times, levels = _level_segments(schedule)
    speeds = np.concatenate([[0.0], parameters.fan_air_speed_m_s])[levels]
    speed = _lagged(times, speeds, parameters.fan_spin_up_s, parameters.fan_spin_down_s)
    return speed, times, levels


def _friction_split(parameters: CdprParameters, schedule: Sequence[FanInterval],
                    rng: np.random.Generator) -> _PiecewiseExponential:
    """Amplitude (N) of the null-space tension pattern over time."""
    q = _dynamic_pressure_factor(parameters)
    along = _wind_directions(parameters)[0]
    tension_per_newton = float(np.linalg.norm(tension_change_n(parameters, along)))
    switch_offs = [0.0]
    splits = [0.0]
    for start_s, end_s in fan_on_intervals(schedule):
        level = max(i.level for i in schedule if i.start_s < end_s and i.end_s > start_s)
        mean_force_n = q * parameters.fan_air_speed_m_s[level - 1] ** 2
        scale_n = parameters.friction_shift_fraction * tension_per_newton * mean_force_n
        # Draw both numbers for every gust so the stream does not depend on the outcome.
        keep, amplitude = rng.random(), rng.standard_normal()
        splits.append(0.0 if keep < parameters.friction_shift_zero_probability
                      else scale_n * amplitude)
        switch_offs.append(end_s)
    tau = parameters.friction_settle_s
    return _lagged(np.asarray(switch_offs), np.asarray(splits), tau, tau)


def _dynamic_pressure_factor(parameters: CdprParameters) -> float:
    """F = factor * v^2, N/(m/s)^2."""
    p = parameters
    return 0.5 * p.air_density_kg_m3 * p.sail_drag_coefficient * p.sail_area_m2


def _wind_directions(parameters: CdprParameters) -> tuple[np.ndarray, np.ndarray]:
    azimuth = math.radians(parameters.wind_azimuth_deg)
    along = np.array([math.cos(azimuth), math.sin(azimuth), 0.0])
    cross = np.array([-math.sin(azimuth), math.cos(azimuth), 0.0])
    return along, cross


# ---------------------------------------------------------------- filters


def _scipy_signal() -> ModuleType:
    """scipy.signal, imported when a simulation first filters: the import costs ~2 s of
    CPU, and a process that only looks up scenarios or families (a CLI checking its
    arguments, a mock serving a recording) needs none of it."""
    from scipy import signal

    return signal


class _Filter:
    """An IIR filter (b, a) applied chunk after chunk with carried state."""

    def __init__(self, b: np.ndarray, a: np.ndarray, channels: int = 1) -> None:
        self.b, self.a = np.asarray(b, float), np.asarray(a, float)
        order = max(len(self.a), len(self.b)) - 1
        self.state = np.zeros((order, channels)) if channels > 1 else np.zeros(order)

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y, self.state = _scipy_signal().lfilter(self.b, self.a, x, axis=0, zi=self.state)
        return y

    def unit_variance_gain(self) -> float:
        """Gain that gives a unit-variance output for unit white input."""
        impulse = np.zeros(20000)
        impulse[0] = 1.0
        h = _scipy_signal().lfilter(self.b, self.a, impulse)
        return 1.0 / math.sqrt(float(np.sum(h * h)))


def _first_order_lowpass(corner_hz: float, sample_rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
    pole = math.exp(-2.0 * math.pi * corner_hz / sample_rate_hz)
    return np.array([1.0 - pole]), np.array([1.0, -pole])


def _sway_mode(frequency_hz: float, damping: float, sample_rate_hz: float) -> tuple[
        np.ndarray, np.ndarray]:
    """Discrete w0^2 / (s^2 + 2 zeta w0 s + w0^2) (bilinear, pre-warped at w0), unity DC gain."""
    # Pre-warp so the discrete resonance sits exactly at frequency_hz.
    w0 = 2.0 * sample_rate_hz * math.tan(math.pi * frequency_hz / sample_rate_hz)
    signal = _scipy_signal()
    z, p, k = signal.bilinear_zpk([], np.roots([1.0, 2.0 * damping * w0, w0 * w0]), w0 * w0,
                                  sample_rate_hz)
    b, a = signal.zpk2tf(z, p, k)
    return np.real(b), np.real(a)


class _SosFilter:
    """A filter in second-order sections applied chunk after chunk with carried state
    (well conditioned at corners far below the sample rate)."""

    def __init__(self, sos: np.ndarray, channels: int) -> None:
        self.sos = np.asarray(sos, float)
        self.state = np.zeros((self.sos.shape[0], 2, channels))

    def __call__(self, x: np.ndarray) -> np.ndarray:
        y, self.state = _scipy_signal().sosfilt(self.sos, x, axis=0, zi=self.state)
        return y

    def unit_variance_gain(self) -> float:
        impulse = np.zeros(200_000)
        impulse[0] = 1.0
        h = _scipy_signal().sosfilt(self.sos, impulse)
        return 1.0 / math.sqrt(float(np.sum(h * h)))


def _unit_ar1(rho: float, channels: int) -> _Filter:
    """x_k = rho x_(k-1) + sqrt(1 - rho^2) e_k: unit variance for unit white input."""
    return _Filter(np.array([math.sqrt(1.0 - rho * rho)]), np.array([1.0, -rho]), channels)


class _PinkNoise:
    """Unit-variance 1/f noise on four channels: equal-variance AR(1) processes with
    corners one octave apart (a sum of Lorentzians with log-spaced corners is 1/f
    between the outer corners). One (n, 4 x K) draw per chunk, so chunking cannot
    change which random number feeds which component."""

    def __init__(self, band_hz: tuple[float, float], sample_rate_hz: float) -> None:
        low, high = band_hz
        count = int(math.ceil(math.log2(high / low))) + 1
        corners = np.geomspace(low, high, count)
        self.components = [_unit_ar1(math.exp(-2.0 * math.pi * f / sample_rate_hz), 4)
                           for f in corners]

    def __call__(self, rng: np.random.Generator, n: int) -> np.ndarray:
        white = rng.standard_normal((n, 4 * len(self.components)))
        total = np.zeros((n, 4))
        for k, component in enumerate(self.components):
            total += component(white[:, 4 * k : 4 * k + 4])
        return total / math.sqrt(len(self.components))


def _stick_slip_split(parameters: CdprParameters, schedule: Sequence[FanInterval],
                      duration_s: float, rng: np.random.Generator) -> _PiecewiseExponential:
    """Amplitude (N) of the null-space pattern set by slips in fan-off time."""
    slip = parameters.stick_slip
    on = fan_on_intervals(schedule)
    times, splits = [0.0], [0.0]
    t = 0.0
    while True:
        # Draw the gap and the split of every candidate, kept or not, so the
        # stream does not depend on the schedule.
        t += float(rng.exponential(3600.0 / slip.rate_per_h))
        split = float(rng.standard_normal()) * slip.split_std_n
        if t >= duration_s:
            break
        if not any(start <= t < end for start, end in on):
            times.append(t)
            splits.append(split)
    return _lagged(np.asarray(times), np.asarray(splits), slip.settle_s, slip.settle_s)


def half_force_time_s(spin_up_s: float) -> float:
    """Time after switch-on at which a gust pushes with half its final force, s.

    The fan's speed rises as 1 - exp(-t / tau) and the force goes with the
    speed squared, so (1 - exp(-t / tau))^2 = 1/2 at t = -tau ln(1 - 1/sqrt 2)
    = 1.23 tau (turbulence aside)."""
    return -spin_up_s * math.log(1.0 - 1.0 / math.sqrt(2.0))


# ---------------------------------------------------------------- generation


def _drift_sinusoids(parameters: CdprParameters, rng: np.random.Generator) -> tuple[
        np.ndarray, np.ndarray, np.ndarray]:
    """Amplitudes (5, K), angular frequencies (5, K) rad/s and phases (5, K):
    row 0 is the common drift, rows 1..4 the per-motor drifts."""
    k = parameters.drift_components
    low, high = parameters.drift_period_range_h
    periods_s = 3600.0 * np.exp(rng.uniform(math.log(low), math.log(high), size=(5, k)))
    phases = rng.uniform(0.0, 2.0 * math.pi, size=(5, k))
    rms = np.array([parameters.drift_common_rms] + [parameters.drift_per_motor_rms] * 4)
    amplitudes = rms[:, None] * math.sqrt(2.0 / k) * np.ones((5, k))
    return amplitudes, 2.0 * math.pi / periods_s, phases


def iter_chunks(
    schedule: Sequence[FanInterval],
    duration_s: float,
    *,
    seed: int = 0,
    parameters: CdprParameters | None = None,
    chunk_samples: int = _CHUNK_SAMPLES,
) -> Iterator[SimulatedChunk]:
    """Generate a recording chunk by chunk (for live replay or bounded memory).

    Yields consecutive :class:`SimulatedChunk` of at most ``chunk_samples``
    samples covering ``round(duration_s * sample_rate_hz)`` samples. The
    concatenation is identical for every ``chunk_samples``.

    Raises ValueError for a non-positive duration or chunk size.
    """
    p = parameters or CdprParameters()
    if not duration_s > 0 or not math.isfinite(duration_s):
        raise ValueError(f"duration_s must be a positive number, got {duration_s!r}")
    if chunk_samples < 1:
        raise ValueError(f"chunk_samples must be >= 1, got {chunk_samples}")
    fs = p.sample_rate_hz
    total = int(round(duration_s * fs))

    # Children 0..9 are the default model's (8 and 9 unused); the families' sources
    # take children from 10 on, so switching one on leaves every other stream as it was.
    streams = np.random.SeedSequence(seed).spawn(15)
    rng_drift, rng_friction, rng_turb, rng_common, rng_mains, rng_drive, rng_enc, rng_phase = (
        np.random.default_rng(s) for s in streams[:8])
    rng_pink, rng_shared, rng_ripple, rng_slip, rng_ambient = (
        np.random.default_rng(s) for s in streams[10:15])

    base_tension = np.asarray(p.static_tension_n, dtype=float)
    along, cross = _wind_directions(p)
    pattern_along = tension_change_n(p, along)
    pattern_cross = tension_change_n(p, cross)
    null_pattern = null_space_pattern(p)
    q = _dynamic_pressure_factor(p)

    fan_speed, level_times, levels = _fan_speed(p, schedule)
    friction = _friction_split(p, schedule, rng_friction)
    amplitudes, omegas, phases = _drift_sinusoids(p, rng_drift)
    drift_start = np.sum(amplitudes * np.sin(phases), axis=1)

    turbulence_b, turbulence_a = _scipy_signal().butter(2, p.turbulence_cutoff_hz, fs=fs)
    turbulence = _Filter(turbulence_b, turbulence_a, channels=2)
    turbulence_gain = turbulence.unit_variance_gain()
    sway_along = _Filter(*_sway_mode(p.sway_frequency_hz[0], p.sway_damping_ratio, fs))
    sway_cross = _Filter(*_sway_mode(p.sway_frequency_hz[1], p.sway_damping_ratio, fs))
    common_noise = _Filter(*_first_order_lowpass(p.common_broadband_cutoff_hz, fs))
    common_gain = common_noise.unit_variance_gain()
    mains_corner_hz = 1.0 / (2.0 * math.pi * p.mains_frequency_time_constant_s)
    mains_wander = _Filter(*_first_order_lowpass(mains_corner_hz, fs))
    mains_gain = mains_wander.unit_variance_gain()
    mains_phase = float(rng_phase.uniform(0.0, 2.0 * math.pi))
    wander_phase_units = 0
    ripple_100hz_phase = float(rng_phase.uniform(0.0, 2.0 * math.pi))
    rest_length_mm = 1000.0 * np.linalg.norm(np.asarray(p.cable_vectors_m), axis=1)

    # Robustness families: each built only when switched on (default output untouched).
    coloured, shared, ripple = p.coloured_noise, p.shared_noise, p.supply_ripple
    own_ar1 = _unit_ar1(coloured.per_drive_ar1, 4) if coloured.per_drive_ar1 > 0 else None
    pink = _PinkNoise(coloured.pink_band_hz, fs) if coloured.pink_nm > 0 else None
    shared_source = _unit_ar1(shared.ar1, 1) if shared.std_nm > 0 else None
    ripple_lines = [(f, a, float(rng_ripple.uniform(0.0, 2.0 * math.pi)))
                    for f, a in ripple.lines if a > 0]
    slips = (_stick_slip_split(p, schedule, total / fs, rng_slip) if p.stick_slip.enabled
             else None)
    ambient = None
    if p.ambient_sway.force_n > 0:
        ambient = _SosFilter(_scipy_signal().butter(2, p.ambient_sway.band_hz, btype="bandpass",
                                                    fs=fs, output="sos"), channels=2)
        ambient_gain = ambient.unit_variance_gain()

    for start in range(0, total, chunk_samples):
        n = min(chunk_samples, total - start)
        index = np.arange(start, start + n)
        t = index / fs

        # Wind on the sail and the sway it drives.
        speed = fan_speed(t)
        gusts = rng_turb.standard_normal((n, 2))
        fluctuation = turbulence(gusts) * turbulence_gain
        wind_along = speed * (1.0 + p.turbulence_intensity * fluctuation[:, 0])
        wind_cross = speed * (p.turbulence_intensity * p.crosswind_turbulence_ratio
                              * fluctuation[:, 1])
        magnitude = np.hypot(wind_along, wind_cross)
        force_along = q * magnitude * wind_along
        force_cross = q * magnitude * wind_cross
        if ambient is not None:
            room = p.ambient_sway.force_n * ambient_gain * ambient(
                rng_ambient.standard_normal((n, 2)))
            force_along = force_along + room[:, 0]
            force_cross = force_cross + room[:, 1]
        restoring_along = sway_along(force_along)
        restoring_cross = sway_cross(force_cross)
        tension = (base_tension
                   + restoring_along[:, None] * pattern_along
                   + restoring_cross[:, None] * pattern_cross
                   + friction(t)[:, None] * null_pattern)
        if slips is not None:
            tension = tension + slips(t)[:, None] * null_pattern

        # Motors: torque with thermal gain drift.
        # The drift (periods of hours) is evaluated once a second on a grid tied
        # to absolute time and interpolated: exact to ~1e-9 of the torque, 100x cheaper.
        first_s = math.floor(t[0] / _DRIFT_GRID_S) * _DRIFT_GRID_S
        grid_s = np.arange(first_s, t[-1] + _DRIFT_GRID_S, _DRIFT_GRID_S)
        angle = grid_s[:, None, None] * omegas[None] + phases[None]  # (grid, 5, K)
        drift_grid = np.einsum("gik,ik->gi", np.sin(angle), amplitudes) - drift_start
        gain_grid = 1.0 + drift_grid[:, :1] + drift_grid[:, 1:]
        gain = np.column_stack([np.interp(t, grid_s, gain_grid[:, i]) for i in range(4)])
        torque = tension * p.winch_radius_m * gain

        # Drives: common supply ripple + broadband, then per-drive noise.
        # Mains phase = nominal part from the absolute sample index + the wander's
        # integral summed in integers (exact, so independent of the chunking).
        wander_hz = p.mains_frequency_deviation_hz * mains_gain * mains_wander(
            rng_mains.standard_normal(n))
        steps = np.rint(wander_hz * (2.0 * math.pi / fs * _PHASE_UNITS)).astype(np.int64)
        wander_units = wander_phase_units + np.cumsum(steps)
        wander_phase_units = int(wander_units[-1])
        nominal = np.mod(index * (p.mains_frequency_hz / fs), 1.0) * (2.0 * math.pi)
        phase = mains_phase + nominal + wander_units / _PHASE_UNITS
        broadband = common_gain * common_noise(rng_common.standard_normal(n))
        common = (p.common_broadband_noise_nm * broadband
                  + p.ripple_50hz_nm * np.cos(phase)
                  + p.ripple_100hz_nm * np.cos(2.0 * phase + ripple_100hz_phase))
        own = rng_drive.standard_normal((n, 4))
        if own_ar1 is not None:
            own = own_ar1(own)
        torque += common[:, None] + p.per_drive_noise_nm * own
        if pink is not None:
            torque += coloured.pink_nm * pink(rng_pink, n)
        if shared_source is not None:
            source = shared.std_nm * shared_source(rng_shared.standard_normal(n))
            torque += source[:, None] * np.asarray(shared.gains)
        if ripple_lines:
            lines = sum(a * np.cos(2.0 * math.pi * np.mod(index * (f / fs), 1.0) + phi)
                        for f, a, phi in ripple_lines)
            torque += lines[:, None] * np.asarray(ripple.gains)
        if p.drive_torque_step_nm > 0:
            torque = np.round(torque / p.drive_torque_step_nm) * p.drive_torque_step_nm
        torque = np.round(torque, p.record_decimals)

        # Cosmetic columns: single-precision noise is plenty and twice as fast.
        position = rest_length_mm + p.position_noise_mm * rng_enc.standard_normal(
            (n, 4), dtype=np.float32)
        velocity = p.velocity_noise_mm_s * rng_enc.standard_normal((n, 4), dtype=np.float32)
        level_index = np.searchsorted(level_times, t, side="right") - 1
        yield SimulatedChunk(start, t, torque, np.round(position, 3), np.round(velocity, 3),
                             levels[level_index])


def simulate_schedule(
    schedule: Sequence[FanInterval],
    duration_s: float,
    calibration_s: float,
    *,
    seed: int = 0,
    parameters: CdprParameters | None = None,
    scenario: str = "",
) -> SimulatedRecording:
    """A whole recording for an explicit fan schedule (see :func:`iter_chunks`)."""
    p = parameters or CdprParameters()
    chunks = list(iter_chunks(schedule, duration_s, seed=seed, parameters=p))
    return SimulatedRecording(
        time_s=np.concatenate([c.time_s for c in chunks]),
        torque_nm=np.concatenate([c.torque_nm for c in chunks]),
        position_mm=np.concatenate([c.position_mm for c in chunks]),
        velocity_mm_s=np.concatenate([c.velocity_mm_s for c in chunks]),
        fan_level=np.concatenate([c.fan_level for c in chunks]),
        calibration_s=float(calibration_s),
        duration_s=float(duration_s),
        schedule=tuple(schedule),
        labels=fan_on_intervals(schedule),
        scenario=scenario,
        seed=seed,
        parameters=p,
    )


def simulate(
    scenario: str | Scenario, seed: int = 0, hours: float | None = None
) -> SimulatedRecording:
    """A whole recording of a named preset (see :mod:`plc_mock.scenarios`).

    ``hours`` overrides the preset's duration (the preset decides how its
    schedule is truncated or rescaled). Same scenario, seed and hours give
    identical arrays. Raises UnknownScenarioError (a ValueError) for an
    unknown name, ValueError for non-positive hours.
    """
    # Imported here: the presets are built from this module's types.
    from plc_mock.scenarios import get_scenario

    preset = get_scenario(scenario) if isinstance(scenario, str) else scenario
    run = preset.build(seed=seed, hours=hours)
    return simulate_schedule(run.schedule, run.duration_s, run.calibration_s, seed=seed,
                             parameters=run.parameters, scenario=preset.name)


# ---------------------------------------------------------------- robustness families


class UnknownFamilyError(ValueError):
    """A family name that is not in :data:`FAMILIES`."""


def _ar1_cutoff_hz(rho: float, sample_rate_hz: float) -> float:
    """Corner of the 1st-order low-pass whose pole is rho (it is an AR(1) with that rho)."""
    return -math.log(rho) * sample_rate_hz / (2.0 * math.pi)


_Family = Callable[[CdprParameters], CdprParameters]

FAMILIES: dict[str, _Family] = {
    "baseline": lambda p: p,
    "ar1-0.9": lambda p: replace(p, coloured_noise=replace(p.coloured_noise, per_drive_ar1=0.9)),
    "ar1-0.98": lambda p: replace(p, coloured_noise=replace(p.coloured_noise,
                                                            per_drive_ar1=0.98)),
    "ar1-0.98-common": lambda p: replace(
        p, coloured_noise=replace(p.coloured_noise, per_drive_ar1=0.98),
        common_broadband_cutoff_hz=_ar1_cutoff_hz(0.98, p.sample_rate_hz)),
    "pink": lambda p: replace(p, coloured_noise=replace(p.coloured_noise, pink_nm=0.5e-3)),
    "shared-unequal": lambda p: replace(
        p, shared_noise=SharedDriveNoise(std_nm=1.0e-3, gains=(1.3, 0.7, 1.1, 0.9))),
    "ripple-multi": lambda p: replace(
        p, supply_ripple=SupplyRipple(lines=((0.35, 0.4e-3), (3.1, 0.3e-3), (16.7, 0.3e-3)),
                                      gains=(1.2, 0.8, 1.1, 0.9))),
    "coarse-quant": lambda p: replace(p, drive_torque_step_nm=1.0e-3, record_decimals=3),
    "fast-drift": lambda p: replace(p, drift_common_rms=0.004, drift_per_motor_rms=0.0036,
                                    drift_period_range_h=(2.0, 6.0)),
    "stick-slip": lambda p: replace(p, stick_slip=StickSlip(rate_per_h=3.0, split_std_n=0.02)),
    "redistribution": lambda p: replace(p, friction_shift_fraction=0.06,
                                        friction_shift_zero_probability=0.0),
    "ambient-sway": lambda p: replace(p, ambient_sway=AmbientSway(force_n=0.005,
                                                                  band_hz=(0.05, 0.3))),
    "spin-up-0.3": lambda p: replace(p, fan_spin_up_s=0.3),
    "spin-up-3": lambda p: replace(p, fan_spin_up_s=3.0),
}
"""Robustness families by name: each maps parameters to the same parameters
with one family of effects switched on (docs/SIMULATOR.md, "Families", gives
the amplitudes and why). ``baseline`` is the default model."""


def family_parameters(name: str, base: CdprParameters | None = None) -> CdprParameters:
    """``base`` (default: the default parameters) with family ``name`` applied.

    Raises UnknownFamilyError (a ValueError) listing the known names."""
    try:
        family = FAMILIES[name]
    except KeyError:
        raise UnknownFamilyError(f"unknown simulator family {name!r}; known families: "
                                 f"{', '.join(FAMILIES)}") from None
    return family(base or CdprParameters())

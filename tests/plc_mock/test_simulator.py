"""The CDPR torque simulator: determinism, statics, sway, friction, drift, noise, quantisation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from plc_mock.simulator import (
    CdprParameters,
    FanInterval,
    iter_chunks,
    null_space_pattern,
    simulate,
    simulate_schedule,
    tension_change_n,
)

# The paper's numbers, typed in again here so the tests do not trust the module's copy.
PAPER_CABLES_M = np.array(
    [[-0.653, -0.397, 0.9], [0.653, -0.397, 0.9], [0.653, 0.397, 0.9], [-0.653, 0.397, 0.9]]
)
PAPER_TENSIONS_N = np.array([15.89, 11.19, 15.2, 12.57])
WINCH_RADIUS_M = 0.045

QUIET = CdprParameters().without_disturbances()
EXACT = replace(QUIET, record_decimals=12)  # no recording rounding either


def _steady_force_n(parameters: CdprParameters, level: int) -> np.ndarray:
    """Mean drag on the sail, computed here from first principles."""
    speed = parameters.fan_air_speed_m_s[level - 1]
    magnitude = 0.5 * 1.20 * 1.17 * 0.195**2 * speed**2
    azimuth = np.radians(parameters.wind_azimuth_deg)
    return magnitude * np.array([np.cos(azimuth), np.sin(azimuth), 0.0])


def test_same_seed_same_arrays_other_seed_other_arrays() -> None:
    first = simulate("gust-cycles", seed=7, hours=0.05)
    again = simulate("gust-cycles", seed=7, hours=0.05)
    other = simulate("gust-cycles", seed=8, hours=0.05)
    for name in ("time_s", "torque_nm", "position_mm", "velocity_mm_s", "fan_level"):
        np.testing.assert_array_equal(getattr(first, name), getattr(again, name))
    assert first.labels == again.labels
    assert not np.array_equal(first.torque_nm, other.torque_nm)


@pytest.mark.parametrize("unrounded", [False, True])
def test_chunked_generation_equals_whole_generation_for_any_chunk_size(unrounded: bool) -> None:
    # Unrounded: no quantisation that could hide floating-point differences.
    parameters = (replace(CdprParameters(), drive_torque_step_nm=0.0, record_decimals=15)
                  if unrounded else CdprParameters())
    schedule = (FanInterval(20.0, 80.0, 3), FanInterval(100.0, 130.0, 1))
    whole = simulate_schedule(schedule, 150.0, 10.0, seed=3, parameters=parameters)
    for chunk_samples in (1, 997, 4096):
        if chunk_samples == 1:
            chunks = list(iter_chunks(schedule, 2.0, seed=3, parameters=parameters,
                                      chunk_samples=1))
            np.testing.assert_array_equal(
                np.concatenate([c.torque_nm for c in chunks]), whole.torque_nm[:200]
            )
            continue
        chunks = list(iter_chunks(schedule, 150.0, seed=3, parameters=parameters,
                                  chunk_samples=chunk_samples))
        assert [c.start_index for c in chunks] == list(range(0, 15000, chunk_samples))
        np.testing.assert_array_equal(np.concatenate([c.torque_nm for c in chunks]),
                                      whole.torque_nm)
        np.testing.assert_array_equal(np.concatenate([c.time_s for c in chunks]), whole.time_s)


def test_without_wind_noise_or_drift_torque_is_tension_times_winch_radius() -> None:
    recording = simulate_schedule((), 30.0, 10.0, seed=1, parameters=QUIET)
    assert recording.torque_nm.shape == (3000, 4)
    expected = np.round(PAPER_TENSIONS_N * WINCH_RADIUS_M, 4)
    np.testing.assert_array_equal(recording.torque_nm, np.broadcast_to(expected, (3000, 4)))
    np.testing.assert_allclose(recording.time_s, np.arange(3000) / 100.0)


@pytest.mark.parametrize("level", [1, 2, 3])
def test_steady_wind_changes_tensions_as_the_structure_matrix_predicts(level: int) -> None:
    parameters = replace(EXACT, turbulence_intensity=0.0, friction_shift_fraction=0.0)
    recording = simulate_schedule((FanInterval(10.0, 200.0, level),), 200.0, 5.0,
                                  parameters=parameters)
    # Settled: 150 s after switch-on the spin-up and the sway transient are gone.
    settled_tension = recording.torque_nm[-100:].mean(axis=0) / WINCH_RADIUS_M
    change = settled_tension - PAPER_TENSIONS_N
    force = _steady_force_n(parameters, level)
    units = (PAPER_CABLES_M / np.linalg.norm(PAPER_CABLES_M, axis=1, keepdims=True)).T
    minimum_norm, *_ = np.linalg.lstsq(units, -force, rcond=None)
    np.testing.assert_allclose(change, minimum_norm, atol=1e-6)
    np.testing.assert_allclose(units @ change, -force, atol=1e-6)  # the cables balance the wind
    np.testing.assert_allclose(tension_change_n(parameters, force), minimum_norm, atol=1e-12)


def test_wind_moves_tension_between_opposite_cables_and_barely_changes_the_norm() -> None:
    parameters = replace(EXACT, turbulence_intensity=0.0, friction_shift_fraction=0.0)
    recording = simulate_schedule((FanInterval(10.0, 200.0, 3),), 200.0, 5.0,
                                  parameters=parameters)
    calm, windy = recording.torque_nm[500], recording.torque_nm[-1]
    individual = np.abs(windy - calm) / calm
    norm = abs(np.linalg.norm(windy) - np.linalg.norm(calm)) / np.linalg.norm(calm)
    assert individual.max() > 0.01  # at least one motor changes by more than 1 %
    assert norm < 0.05 * individual.max()
    # Opposite cables (1 vs 3, 2 vs 4) take opposite changes.
    change = windy - calm
    assert change[0] * change[2] < 0 and change[1] * change[3] < 0


def _sway_restoring_force_n(recording, parameters: CdprParameters) -> np.ndarray:
    """Along-wind restoring force, recovered from the tensions by least squares."""
    along = _steady_force_n(parameters, 1) / np.linalg.norm(_steady_force_n(parameters, 1))
    pattern = tension_change_n(parameters, along)
    change = recording.torque_nm / parameters.winch_radius_m - PAPER_TENSIONS_N
    return change @ pattern / (pattern @ pattern)


def test_turbulence_rings_the_sway_mode_at_its_frequency() -> None:
    parameters = replace(EXACT, friction_shift_fraction=0.0)
    recording = simulate_schedule((FanInterval(5.0, 400.0, 3),), 400.0, 5.0, seed=2,
                                  parameters=parameters)
    force = _sway_restoring_force_n(recording, parameters)[3000:]
    frequencies, power = signal.welch(force - force.mean(), fs=100.0, nperseg=4096)
    band = (frequencies > 0.3) & (frequencies < 5.0)
    peak_hz = frequencies[band][np.argmax(power[band])]
    assert peak_hz == pytest.approx(parameters.sway_frequency_hz[0], abs=0.06)
    # The oscillation is a clear part of the tension change, not a ripple on it.
    assert force.std() > 0.1 * abs(force.mean())


def test_sway_decays_after_the_gust_at_the_modal_damping_rate() -> None:
    parameters = replace(EXACT, friction_shift_fraction=0.0)
    recording = simulate_schedule((FanInterval(5.0, 300.0, 3),), 400.0, 5.0, seed=4,
                                  parameters=parameters)
    force = _sway_restoring_force_n(recording, parameters)
    t = recording.time_s

    def rms_between(start_s: float, end_s: float) -> float:
        part = force[(t >= start_s) & (t < end_s)]
        return float(np.sqrt(np.mean(part**2)))

    during = rms_between(200.0, 300.0)
    early, late = rms_between(320.0, 330.0), rms_between(340.0, 350.0)
    assert early < 0.5 * during and early > 1e-4 * during  # still ringing 20 s after
    rate_per_s = np.log(early / late) / 20.0
    expected = 2 * np.pi * parameters.sway_frequency_hz[0] * parameters.sway_damping_ratio
    assert rate_per_s == pytest.approx(expected, rel=0.25)
    assert rms_between(390.0, 400.0) < 0.01 * during  # settled within tens of seconds


def test_after_a_gust_friction_leaves_a_small_null_space_split_sometimes_zero() -> None:
    parameters = replace(EXACT, turbulence_intensity=0.0)
    pattern = null_space_pattern(parameters)
    np.testing.assert_allclose(
        (PAPER_CABLES_M / np.linalg.norm(PAPER_CABLES_M, axis=1, keepdims=True)).T @ pattern,
        0.0, atol=1e-12)
    wind_change = np.linalg.norm(tension_change_n(parameters, _steady_force_n(parameters, 3)))
    shifts = []
    for seed in range(20):
        recording = simulate_schedule((FanInterval(5.0, 60.0, 3),), 160.0, 5.0, seed=seed,
                                      parameters=parameters)
        rest_change = recording.torque_nm[-1] / WINCH_RADIUS_M - PAPER_TENSIONS_N
        amplitude = rest_change @ pattern
        np.testing.assert_allclose(rest_change, amplitude * pattern, atol=1e-6)
        shifts.append(abs(amplitude))
    shifts_array = np.array(shifts)
    assert np.sum(shifts_array < 1e-9) >= 2  # some gusts leave the split unchanged
    assert np.sum(shifts_array > 1e-4) >= 10  # most do not
    assert shifts_array.max() < 0.5 * wind_change  # always smaller than the wind's effect


def test_thermal_drift_is_slow_nonzero_and_within_its_bound() -> None:
    parameters = replace(EXACT, drift_common_rms=CdprParameters().drift_common_rms,
                         drift_per_motor_rms=CdprParameters().drift_per_motor_rms)
    recording = simulate_schedule((), 3 * 3600.0, 10.0, seed=5, parameters=parameters)
    gain = recording.torque_nm / (PAPER_TENSIONS_N * WINCH_RADIUS_M) - 1.0
    assert np.abs(gain).max() <= parameters.drift_bound
    assert np.abs(gain[-1]).max() > 1e-4  # it does drift over hours
    assert np.abs(gain[:6000]).max() < 0.2 * np.abs(gain).max()  # but slowly: little in 1 min
    per_sample = np.abs(np.diff(gain, axis=0)).max()
    assert per_sample < 1e-7  # smooth, no steps
    # Motors drift differently (per-motor part), not only together.
    assert np.ptp(gain[-1]) > 1e-5


def test_drive_noise_is_mostly_common_to_the_four_drives() -> None:
    parameters = replace(CdprParameters(), drift_common_rms=0.0, drift_per_motor_rms=0.0)
    recording = simulate_schedule((), 120.0, 10.0, seed=6, parameters=parameters)
    noise = recording.torque_nm - recording.torque_nm.mean(axis=0)
    correlation = np.corrcoef(noise.T)
    assert correlation[np.triu_indices(4, 1)].min() > 0.7
    common = noise.mean(axis=1)
    own = noise - common[:, None]
    assert own.std() < 0.5 * common.std()
    assert own.std() == pytest.approx(parameters.per_drive_noise_nm * np.sqrt(3 / 4), rel=0.3)


def test_torques_sit_on_the_drive_grid_rounded_to_four_decimals() -> None:
    parameters = CdprParameters()
    torque = simulate("gust-cycles", seed=9, hours=0.02).torque_nm
    units = torque * 1e4
    np.testing.assert_allclose(units, np.round(units), atol=1e-6)
    step = parameters.drive_torque_step_nm
    grid_error = np.abs(torque - np.round(torque / step) * step)
    assert grid_error.max() <= 0.5e-4 + 1e-9
    levels = np.diff(np.unique(torque[:, 0]))  # gaps between the torque values that occur
    assert levels.min() >= step - 1e-4 - 1e-9  # nothing finer than the drive's resolution
    assert np.median(levels) == pytest.approx(step, abs=1e-4)


def test_position_and_velocity_columns_are_plausible() -> None:
    recording = simulate("calm", seed=1, hours=0.01)
    np.testing.assert_allclose(recording.position_mm.mean(axis=0), 1180.685, atol=0.01)
    assert recording.position_mm.std() < 0.01
    assert np.abs(recording.velocity_mm_s).max() < 0.1


def test_bad_arguments_are_refused_with_the_reason() -> None:
    with pytest.raises(ValueError, match="duration_s"):
        list(iter_chunks((), 0.0))
    with pytest.raises(ValueError, match="level"):
        FanInterval(0.0, 1.0, 4)
    with pytest.raises(ValueError, match="start_s < end_s"):
        FanInterval(5.0, 5.0, 1)
    with pytest.raises(ValueError, match="sway_damping_ratio"):
        CdprParameters(sway_damping_ratio=0.0)


def test_level_1_wind_stands_out_to_a_multivariate_distance_but_hides_in_the_norm() -> None:
    parameters = replace(CdprParameters(), drift_common_rms=0.0, drift_per_motor_rms=0.0)
    calm = simulate_schedule((), 300.0, 10.0, seed=1, parameters=parameters).torque_nm
    covariance = np.cov(calm.T)
    shift = tension_change_n(parameters, _steady_force_n(parameters, 1)) * WINCH_RADIUS_M
    # One sample of steady level-1 wind is many noise sigmas away from calm...
    assert np.sqrt(shift @ np.linalg.solve(covariance, shift)) > 5.0
    # ...while the 2-norm moves by less than its own 1-second moving-average noise.
    static = PAPER_TENSIONS_N * WINCH_RADIUS_M
    norm_change = abs(np.linalg.norm(static + shift) - np.linalg.norm(static))
    norm_ma = np.convolve(np.linalg.norm(calm, axis=1), np.ones(100) / 100, mode="valid")
    assert norm_change < 0.5 * norm_ma.std()


def test_public_surface_is_what_all_lists() -> None:
    import inspect

    import plc_mock.scenarios as scenarios
    import plc_mock.simulator as simulator

    for module in (simulator, scenarios):
        defined = {name for name, value in vars(module).items()
                   if not name.startswith("_")
                   and (inspect.isclass(value) or inspect.isfunction(value))
                   and value.__module__ == module.__name__}
        assert defined <= set(module.__all__), module.__name__
        assert set(module.__all__) <= set(vars(module)), module.__name__

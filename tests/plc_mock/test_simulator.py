"""The CDPR torque simulator: determinism, statics, sway, friction, drift, noise, quantisation."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from scipy import signal

from plc_mock.simulator import (
    FAMILIES,
    AmbientSway,
    CdprParameters,
    ColouredDriveNoise,
    FanInterval,
    SharedDriveNoise,
    StickSlip,
    SupplyRipple,
    UnknownFamilyError,
    family_parameters,
    half_force_time_s,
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


# ---------------------------------------------------------------- robustness families


def _recording_digest(recording) -> str:
    import hashlib

    digest = hashlib.sha256()
    for name in ("time_s", "torque_nm", "position_mm", "velocity_mm_s", "fan_level"):
        digest.update(np.ascontiguousarray(getattr(recording, name)).tobytes())
    return digest.hexdigest()[:16]


def test_default_output_is_bit_identical_to_the_model_without_families() -> None:
    # Digests of the recorded arrays made by the simulator before the families
    # existed (same seeds): switching families off by default must not move a bit.
    schedule = (FanInterval(20.0, 80.0, 3), FanInterval(100.0, 130.0, 1))
    assert _recording_digest(simulate_schedule(schedule, 150.0, 10.0, seed=3)) == \
        "3e329cc5a2ff902e"
    assert _recording_digest(simulate("paper-09", seed=1, hours=0.25)) == "886bbdd1b5ff8fdd"
    assert family_parameters("baseline") == CdprParameters()


def test_every_family_changes_the_output_and_leaves_the_default_parameters_alone() -> None:
    schedule = (FanInterval(20.0, 60.0, 1),)
    baseline = simulate_schedule(schedule, 90.0, 10.0, seed=2).torque_nm
    for name in FAMILIES:
        parameters = family_parameters(name)
        torque = simulate_schedule(schedule, 90.0, 10.0, seed=2, parameters=parameters).torque_nm
        if name == "baseline":
            np.testing.assert_array_equal(torque, baseline)
        elif name != "stick-slip":  # a few slips per hour: usually none in 90 s
            assert not np.array_equal(torque, baseline), name
    assert CdprParameters() == CdprParameters()  # the registry replaced, never mutated


def test_unknown_family_is_refused_with_the_known_names() -> None:
    with pytest.raises(UnknownFamilyError, match="'windy'.*ar1-0.98"):
        family_parameters("windy")


@pytest.mark.parametrize("family", ["ar1-0.98-common", "pink", "shared-unequal",
                                    "ripple-multi", "stick-slip", "ambient-sway"])
def test_chunked_generation_equals_whole_generation_for_the_new_sources(family: str) -> None:
    parameters = replace(family_parameters(family), drive_torque_step_nm=0.0,
                         record_decimals=15)
    if family == "stick-slip":  # enough slips to cross chunk borders
        parameters = replace(parameters, stick_slip=StickSlip(rate_per_h=600.0,
                                                              split_std_n=0.02))
    schedule = (FanInterval(20.0, 50.0, 2),)
    whole = simulate_schedule(schedule, 80.0, 10.0, seed=5, parameters=parameters).torque_nm
    for chunk_samples in (1, 997):
        duration_s = 3.0 if chunk_samples == 1 else 80.0
        chunks = list(iter_chunks(schedule, duration_s, seed=5, parameters=parameters,
                                  chunk_samples=chunk_samples))
        torque = np.concatenate([c.torque_nm for c in chunks])
        np.testing.assert_array_equal(torque, whole[: torque.shape[0]])


def _noise_only(parameters: CdprParameters, duration_s: float, seed: int = 1) -> np.ndarray:
    """Drive noise of a calm, drift-free, unquantised run (torque minus static torque)."""
    parameters = replace(parameters, drift_common_rms=0.0, drift_per_motor_rms=0.0,
                         drive_torque_step_nm=0.0, record_decimals=15)
    recording = simulate_schedule((), duration_s, 10.0, seed=seed, parameters=parameters)
    return recording.torque_nm - PAPER_TENSIONS_N * WINCH_RADIUS_M


def _lag1(x: np.ndarray) -> float:
    x = x - x.mean()
    return float(np.sum(x[1:] * x[:-1]) / np.sum(x * x))


@pytest.mark.parametrize("family, rho", [("ar1-0.9", 0.9), ("ar1-0.98", 0.98)])
def test_ar1_family_gives_per_drive_noise_with_that_lag_1_autocorrelation(
        family: str, rho: float) -> None:
    # Only the per-drive part: common noise and ripple off.
    parameters = replace(family_parameters(family), common_broadband_noise_nm=0.0,
                         ripple_50hz_nm=0.0, ripple_100hz_nm=0.0)
    noise = _noise_only(parameters, 1200.0)
    for motor in range(4):
        assert _lag1(noise[:, motor]) == pytest.approx(rho, abs=0.01)
        # Same standard deviation as the white default (within the estimate's spread).
        assert noise[:, motor].std() == pytest.approx(CdprParameters().per_drive_noise_nm,
                                                      rel=0.15)
    white = _noise_only(replace(parameters, coloured_noise=ColouredDriveNoise()), 120.0)
    assert abs(_lag1(white[:, 0])) < 0.05


def test_ar1_common_family_makes_the_common_part_autocorrelated_too() -> None:
    parameters = replace(family_parameters("ar1-0.98-common"), ripple_50hz_nm=0.0,
                         ripple_100hz_nm=0.0, per_drive_noise_nm=0.0)
    common = _noise_only(parameters, 1200.0).mean(axis=1)
    assert _lag1(common) == pytest.approx(0.98, abs=0.01)


def test_pink_family_has_a_one_over_f_spectrum_in_its_band() -> None:
    parameters = replace(family_parameters("pink"), common_broadband_noise_nm=0.0,
                         ripple_50hz_nm=0.0, ripple_100hz_nm=0.0, per_drive_noise_nm=0.0)
    noise = _noise_only(parameters, 3600.0)
    frequencies, power = signal.welch(noise, fs=100.0, nperseg=2**16, axis=0)
    band = (frequencies > 0.03) & (frequencies < 3.0)
    slope = np.polyfit(np.log(frequencies[band]), np.log(power[band].mean(axis=1)), 1)[0]
    assert slope == pytest.approx(-1.0, abs=0.15)
    assert noise.std() == pytest.approx(parameters.coloured_noise.pink_nm, rel=0.3)


def _differential(noise: np.ndarray) -> np.ndarray:
    """Noise with its component along (1, 1, 1, 1) removed."""
    return noise - noise.mean(axis=1, keepdims=True)


def test_shared_unequal_noise_does_not_cancel_in_the_differences() -> None:
    parameters = replace(family_parameters("shared-unequal"), common_broadband_noise_nm=0.0,
                         ripple_50hz_nm=0.0, ripple_100hz_nm=0.0, per_drive_noise_nm=0.0)
    shared = parameters.shared_noise
    gains = np.asarray(shared.gains)
    noise = _noise_only(parameters, 300.0)
    differential = _differential(noise)
    expected = shared.std_nm * (gains - gains.mean())
    np.testing.assert_allclose(differential.std(axis=0), np.abs(expected), rtol=0.1)
    # The differences follow the gains' pattern: one source, rank one.
    singular = np.linalg.svd(differential, compute_uv=False)
    assert singular[1] < 1e-6 * singular[0]
    # The same source with equal gains cancels in every difference.
    equal = replace(parameters, shared_noise=replace(shared, gains=(1.0, 1.0, 1.0, 1.0)))
    assert np.abs(_differential(_noise_only(equal, 300.0))).max() < 1e-12


def test_ripple_family_adds_each_line_at_its_amplitude_times_the_drive_gain() -> None:
    parameters = replace(family_parameters("ripple-multi"), common_broadband_noise_nm=0.0,
                         ripple_50hz_nm=0.0, ripple_100hz_nm=0.0, per_drive_noise_nm=0.0)
    ripple = parameters.supply_ripple
    noise = _noise_only(parameters, 200.0)
    t = np.arange(noise.shape[0]) / 100.0
    for frequency_hz, amplitude_nm in ripple.lines:
        phasor = np.exp(-2j * np.pi * frequency_hz * t)
        measured = 2.0 * np.abs(phasor @ noise) / noise.shape[0]
        np.testing.assert_allclose(measured, amplitude_nm * np.asarray(ripple.gains), rtol=0.02)


def test_coarse_quantisation_family_puts_torques_on_a_millinewton_metre_grid() -> None:
    parameters = family_parameters("coarse-quant")
    torque = simulate_schedule((FanInterval(20.0, 50.0, 2),), 60.0, 10.0, seed=3,
                               parameters=parameters).torque_nm
    units = torque * 1e3
    np.testing.assert_allclose(units, np.round(units), atol=1e-9)
    assert np.median(np.diff(np.unique(torque[:, 0]))) == pytest.approx(1e-3, abs=1e-9)


def test_fast_drift_family_drifts_more_within_an_hour_than_the_default() -> None:
    def per_motor_change_in_an_hour(parameters: CdprParameters, seed: int) -> float:
        quiet = replace(parameters.without_disturbances(), record_decimals=12,
                        drift_common_rms=0.0, drift_per_motor_rms=parameters.drift_per_motor_rms)
        torque = simulate_schedule((), 3600.0, 10.0, seed=seed, parameters=quiet).torque_nm
        gain = torque / (PAPER_TENSIONS_N * WINCH_RADIUS_M)
        return float(np.abs(gain[-1] - gain[0]).max())

    fast = [per_motor_change_in_an_hour(family_parameters("fast-drift"), s) for s in range(4)]
    slow = [per_motor_change_in_an_hour(CdprParameters(), s) for s in range(4)]
    assert np.median(fast) > 10 * np.median(slow)


def test_stick_slip_steps_come_at_the_stated_rate_in_calm_along_the_null_space() -> None:
    rate_per_h, hours = 12.0, 5.0
    slip = StickSlip(rate_per_h=rate_per_h, split_std_n=0.02, settle_s=0.3)
    parameters = replace(EXACT, turbulence_intensity=0.0, friction_shift_fraction=0.0,
                         stick_slip=slip)
    gust = FanInterval(3600.0, 7200.0, 1)  # one hour of wind: no slips in it
    recording = simulate_schedule((gust,), hours * 3600.0, 10.0, seed=11, parameters=parameters)
    change = recording.torque_nm / WINCH_RADIUS_M - PAPER_TENSIONS_N
    t = recording.time_s
    calm = (t < gust.start_s) | (t >= gust.end_s + 200.0)  # the sway has rung down
    pattern = null_space_pattern(parameters)
    amplitude = change @ pattern
    # In calm every change of tension is along the null-space pattern.
    np.testing.assert_allclose(change[calm], np.outer(amplitude[calm], pattern), atol=1e-9)
    # Slips: starts of movement after at least 5 s of stillness.
    moving = np.abs(np.diff(amplitude)) > 1e-9
    still_before = np.convolve(moving, np.ones(500), mode="full")[: moving.size] == moving
    starts = t[1:][moving & still_before & calm[1:]]
    calm_hours = hours - 1.0
    expected = rate_per_h * calm_hours
    assert abs(len(starts) - expected) < 4 * np.sqrt(expected)  # Poisson count
    assert not np.any((starts >= gust.start_s) & (starts < gust.end_s))
    # The split after a slip has the stated spread and settles within a second or two.
    plateaus = np.array([amplitude[np.searchsorted(t, s + 3.0)] for s in starts])
    assert np.std(plateaus) == pytest.approx(slip.split_std_n, rel=0.4)


def test_redistribution_family_leaves_larger_splits_after_gusts() -> None:
    def rest_splits(parameters: CdprParameters) -> np.ndarray:
        quiet = replace(parameters.without_disturbances(), record_decimals=12,
                        turbulence_intensity=0.0)
        pattern = null_space_pattern(quiet)
        return np.array([
            (simulate_schedule((FanInterval(5.0, 60.0, 3),), 160.0, 5.0, seed=s,
                               parameters=quiet).torque_nm[-1] / WINCH_RADIUS_M
             - PAPER_TENSIONS_N) @ pattern for s in range(12)])

    default = rest_splits(CdprParameters())
    larger = rest_splits(family_parameters("redistribution"))
    assert np.all(np.abs(larger) > 0)  # never unchanged
    assert np.sqrt(np.mean(larger**2)) > 3 * np.sqrt(np.mean(default**2))


def test_ambient_sway_moves_the_platform_slowly_in_calm() -> None:
    parameters = replace(family_parameters("ambient-sway").without_disturbances(),
                         ambient_sway=family_parameters("ambient-sway").ambient_sway,
                         record_decimals=12)
    recording = simulate_schedule((), 1800.0, 10.0, seed=3, parameters=parameters)
    change = recording.torque_nm / WINCH_RADIUS_M - PAPER_TENSIONS_N
    along = _steady_force_n(parameters, 1) / np.linalg.norm(_steady_force_n(parameters, 1))
    cross = np.array([-along[1], along[0], 0.0])
    patterns = np.stack([tension_change_n(parameters, along), tension_change_n(parameters, cross)])
    force, *_ = np.linalg.lstsq(patterns.T, change.T, rcond=None)  # (2, n) restoring forces
    np.testing.assert_allclose(patterns.T @ force, change.T, atol=1e-9)  # nothing else moves
    # In its band, below the sway modes (0.8, 1.23 Hz), the restoring force follows
    # the applied force; the force's tail above the band rings the lightly damped
    # modes too, which adds up to about half as much again.
    force_n = parameters.ambient_sway.force_n
    assert np.all((force.std(axis=1) > force_n) & (force.std(axis=1) < 2.0 * force_n))
    frequencies, power = signal.welch(force, fs=100.0, nperseg=2**14, axis=1)
    in_band = (frequencies >= 0.05) & (frequencies <= 0.3)
    slow = frequencies <= 1.5
    assert np.all(power[:, in_band].sum(axis=1) > 0.3 * power.sum(axis=1))
    assert np.all(power[:, slow].sum(axis=1) > 0.98 * power.sum(axis=1))


@pytest.mark.parametrize("family, tau_s", [("spin-up-0.3", 0.3), ("spin-up-3", 3.0)])
def test_spin_up_families_set_the_gusts_time_constant(family: str, tau_s: float) -> None:
    # Fast, well-damped sway so the restoring force follows the applied force.
    parameters = replace(family_parameters(family), turbulence_intensity=0.0,
                         friction_shift_fraction=0.0, sway_frequency_hz=(20.0, 25.0),
                         sway_damping_ratio=0.7).without_disturbances()
    parameters = replace(parameters, record_decimals=12)
    on_s = 10.0
    recording = simulate_schedule((FanInterval(on_s, 60.0, 2),), 60.0, 5.0,
                                  parameters=parameters)
    force = _sway_restoring_force_n(recording, parameters)
    relative = force / force[(recording.time_s > 55.0)].mean()
    t = recording.time_s - on_s
    rising = (t > 0.2 * tau_s) & (t < 3.0 * tau_s)
    # F / F_final = (1 - exp(-t / tau))^2  ->  tau = -t / ln(1 - sqrt(F / F_final))
    estimates = -t[rising] / np.log(1.0 - np.sqrt(np.clip(relative[rising], 0.0, 0.999)))
    assert np.median(estimates) == pytest.approx(tau_s, rel=0.05)
    half = t[np.argmax((t > 0) & (relative >= 0.5))]
    assert half == pytest.approx(half_force_time_s(tau_s), abs=0.03)


def test_family_parameters_refuse_bad_values_with_the_field_name() -> None:
    with pytest.raises(ValueError, match="per_drive_ar1"):
        ColouredDriveNoise(per_drive_ar1=1.0)
    with pytest.raises(ValueError, match="SharedDriveNoise.gains"):
        SharedDriveNoise(std_nm=1e-3, gains=(1.0, 1.0))
    with pytest.raises(ValueError, match="SupplyRipple.lines"):
        SupplyRipple(lines=((-1.0, 1e-3),))
    with pytest.raises(ValueError, match="StickSlip.settle_s"):
        StickSlip(rate_per_h=1.0, split_std_n=0.01, settle_s=0.0)
    with pytest.raises(ValueError, match="AmbientSway.band_hz"):
        AmbientSway(force_n=0.01, band_hz=(0.3, 0.05))


def test_simulate_command_applies_the_family_and_refuses_an_unknown_one(tmp_path) -> None:
    import subprocess
    import sys
    from dataclasses import replace as replace_field

    from gateway.recordings import read_recording
    from plc_mock.scenarios import get_scenario

    command = [sys.executable, "-m", "plc_mock", "simulate", "--scenario", "paper-09",
               "--hours", "0.02", "--seed", "4", "--out", "x.csv"]
    result = subprocess.run([*command, "--family", "ar1-0.98"], cwd=tmp_path,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "family ar1-0.98" in result.stdout
    preset = get_scenario("paper-09")
    expected = simulate(replace_field(preset, parameters=family_parameters(
        "ar1-0.98", preset.parameters)), seed=4, hours=0.02)
    np.testing.assert_array_equal(read_recording(tmp_path / "x.csv").torque, expected.torque_nm)
    assert not np.array_equal(expected.torque_nm, simulate("paper-09", seed=4, hours=0.02)
                              .torque_nm)

    refused = subprocess.run([*command[:-1], "y.csv", "--family", "windy"], cwd=tmp_path,
                             capture_output=True, text=True, timeout=120)
    assert refused.returncode == 2
    assert "--family" in refused.stderr and "known families" in refused.stderr
    assert not (tmp_path / "y.csv").exists()

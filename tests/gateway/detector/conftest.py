"""Synthetic torque signals for the detector tests (no simulator needed).

The signal has what real CDPR torque data has (docs/DOMAIN.md): noise with a
large part common to the four drives and a smaller per-drive part,
quantisation, slow drift, and "wind" disturbances that move tension from a
cable to its opposite with turbulence and a ~1 Hz sway.
"""

from __future__ import annotations

import numpy as np
import pytest

RATE_HZ = 100.0
BASE_NM = np.array([0.715, 0.504, 0.684, 0.566])
# a disturbance moves tension from one cable to its opposite (1 <-> 3, 2 <-> 4)
WIND_DIRECTION = np.array([1.0, -0.6, -1.0, 0.6])


def make_signal(
    seconds: float,
    seed: int = 0,
    drift_nm_per_h: float = 0.0,
    winds: tuple[tuple[float, float, float], ...] = (),
    offsets: tuple[tuple[float, float], ...] = (),
) -> np.ndarray:
    """n x 4 torques in N·m. ``winds``: (start_s, end_s, strength) with
    strength ~1..3; ``offsets``: (at_s, nm) permanent shifts along the wind
    direction (a new equilibrium), without turbulence."""
    rng = np.random.default_rng(seed)
    n = int(round(seconds * RATE_HZ))
    t = np.arange(n) / RATE_HZ
    common = np.empty(n)
    white = rng.normal(0.0, 0.003, n)
    common[0] = white[0]
    for k in range(1, n):  # AR(1) supply ripple; test signals are short
        common[k] = 0.6 * common[k - 1] + white[k]
    torque = BASE_NM + common[:, None] + rng.normal(0.0, 0.0012, (n, 4))
    torque += (drift_nm_per_h * t / 3600.0)[:, None] * np.array([1.0, 0.5, -0.8, 0.3])
    for start_s, end_s, strength in winds:
        inside = (t >= start_s) & (t < end_s)
        m = int(inside.sum())
        sway = 0.004 * strength * np.sin(2 * np.pi * 1.0 * t[inside] + rng.uniform(0, 6))
        gusts = 0.002 * strength * rng.standard_normal(m)
        mean_force = 0.006 * strength
        torque[inside] += (mean_force + sway + gusts)[:, None] * WIND_DIRECTION
    for at_s, shift_nm in offsets:
        torque[t >= at_s] += shift_nm * WIND_DIRECTION
    return np.round(torque / 1e-4) * 1e-4


@pytest.fixture
def signal():
    return make_signal

"""Coloured measurement noise added to simulated torques.

``plc_mock.simulator`` has AR(1) and 1/f drive-noise families of its own, but they
are part of a simulation (their own random streams, scaled from the physics); this
adds AR(1) noise on top of given torques, scaled to the torques' own sample-to-sample
noise, so one recording can be judged with white and with coloured noise.
"""

from __future__ import annotations

import numpy as np

__all__ = ["coloured"]


def coloured(torque: np.ndarray, seed: int, phi: float = 0.9) -> np.ndarray:
    """``torque`` (n, 4) plus AR(1) noise (coefficient ``phi``) as large as the drives'
    own noise (estimated from the sample-to-sample differences)."""
    rng = np.random.default_rng(seed)
    scale = np.std(np.diff(torque, axis=0), axis=0) / np.sqrt(2.0)
    shocks = rng.normal(size=torque.shape) * np.sqrt(1.0 - phi * phi)
    noise = np.empty_like(shocks)
    noise[0] = shocks[0]
    for k in range(1, len(shocks)):
        noise[k] = phi * noise[k - 1] + shocks[k]
    return torque + noise * scale

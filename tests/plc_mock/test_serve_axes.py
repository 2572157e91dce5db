"""The winch axes over ADS, as on a TwinCAT runtime: ``GVL_IO.aAxis[i].NcToPlc.ActPos`` and
``.ActVelo`` (LREAL) by symbol name, from ``cdpr-plc-mock serve --toolpath`` running the ST.

The client is pyads and knows only the symbol names, the ST_GatewayStatus layout and the
robot's geometry (DOMAIN.md): it plays a healthy gateway until the platform leaves stop 1 and
checks that the four lengths it reads always belong to one platform pose.
"""

from __future__ import annotations

import time

import numpy as np
import pyads
import pytest
from scipy.optimize import least_squares

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from tools import addresses
from tools.waiting import wait_until

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

MONITORING = 2
PULLEYS_M = np.array([[-0.653, -0.397, 1.6], [0.653, -0.397, 1.6],
                      [0.653, 0.397, 1.6], [-0.653, 0.397, 1.6]])
ACT_POS = [f"GVL_IO.aAxis[{i}].NcToPlc.ActPos" for i in range(1, 5)]
ACT_VELO = [f"GVL_IO.aAxis[{i}].NcToPlc.ActVelo" for i in range(1, 5)]


def pose_residual_mm(lengths_mm: np.ndarray) -> float:
    """RMS of the least-squares fit of one platform position to four cable lengths."""
    fit = least_squares(lambda p: 1000.0 * np.linalg.norm(PULLEYS_M - p, axis=1) - lengths_mm,
                        x0=np.array([0.0, 0.0, 0.7]))
    return float(np.sqrt(np.mean(fit.fun ** 2)))


def test_axes_are_readable_by_name_and_move_on_one_pose(mock_plc_start, mock_plc_connect):
    ip = addresses.share(30, 45)[0]
    mock = mock_plc_start(["--scenario", "calm", "--toolpath"], ip=ip)
    plc = mock_plc_connect(mock)
    wait_until(lambda: plc.read_by_name("GVL_CDPR.bAtStop", pyads.PLCTYPE_BOOL), 10,
               "the platform to come to rest at stop 1", poll_s=0.05)
    at_rest = np.array([plc.read_by_name(name, pyads.PLCTYPE_LREAL) for name in ACT_POS])
    park = 1000.0 * np.linalg.norm(PULLEYS_M - [0.0, 0.0, 0.7], axis=1)
    np.testing.assert_allclose(at_rest, park, atol=1e-6)
    assert all(plc.read_by_name(name, pyads.PLCTYPE_LREAL) == 0.0 for name in ACT_VELO)

    heartbeat, residuals, travelled = 0, [], 0.0
    deadline = time.monotonic() + 30
    while time.monotonic() < deadline and travelled < 20.0:
        heartbeat += 1
        count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
        plc.write_by_name("GVL_CDPR.stGateway",
                          GATEWAY_STATUS_STRUCT.pack(heartbeat, max(count - 1, 0), False, True,
                                                     MONITORING, 0.3),
                          pyads.PLCTYPE_BYTE * 16)
        values = plc.read_list_by_name(ACT_POS + ACT_VELO)   # one sum read: one cycle's values
        lengths = np.array([values[name] for name in ACT_POS])
        if any(values[name] != 0.0 for name in ACT_VELO):
            residuals.append(pose_residual_mm(lengths))
            travelled = float(np.max(np.abs(lengths - at_rest)))
        time.sleep(0.05)
    assert travelled >= 20.0, "the platform did not leave stop 1 under a healthy gateway"
    assert len(residuals) >= 5
    assert max(residuals) <= 0.5, f"the four lengths left one pose by {max(residuals):.2f} mm"

"""FB_CdprToolpath through MAIN in simulated time, watched on the simulated axes: the way back
onto the path after an axis stopped dead mid-move, and a stop outside the workspace.

A scripted healthy gateway writes ST_GatewayStatus as raw bytes every 100 ms, as the real
one does over ADS; the checks read the axes (``plc.axes``), not the FB's own variables.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from plc_mock.plc import start_cell
from plc_mock.st import load_project
from tools import REPO

TWINCAT_ST = REPO / "twincat_st"
TOOLPATH_FILE = Path("CDPR/POUs/FB_CdprToolpath.TcPOU")
STOP_TABLE_X = "afStopX  : ARRAY[1..4] OF LREAL := [0.0, 0.10, 0.10, -0.05];"
MONITORING = 2
ERR_OUTSIDE_WORKSPACE = 0x8002
PULLEYS_M = np.array([[-0.653, -0.397, 1.6], [0.653, -0.397, 1.6],
                      [0.653, 0.397, 1.6], [-0.653, 0.397, 1.6]])


class HealthyCell:
    """MAIN with the cell started and a gateway that always says safe."""

    def __init__(self, project) -> None:
        self.plc = project.instantiate()
        start_cell(self.plc)
        self.plc.set("GVL_IO.aiTorqueRaw", [1975, 1372, 1866, 1564])  # 0.72, 0.50, 0.68, 0.57 N·m
        self.heartbeat = 0

    def run_ms(self, duration_ms: int) -> None:
        plc = self.plc
        for _ in range(duration_ms // plc.cycle_ms):
            if plc.cycle_count % 10 == 0:
                self.heartbeat += 1
                seq = max(plc.get("GVL_CDPR.nSampleCount") - 1, 0)
                plc.write_bytes("GVL_CDPR.stGateway",
                                GATEWAY_STATUS_STRUCT.pack(self.heartbeat, seq, False, True,
                                                           MONITORING, 0.3))
            plc.cycle()

    def winches(self) -> list:
        return [self.plc.axes[f"GVL_IO.aAxis[{i}]"] for i in range(1, 5)]

    def lengths(self) -> np.ndarray:
        return np.array([axis.position for axis in self.winches()])


def stop_lengths(x: float, y: float, z: float) -> np.ndarray:
    return 1000.0 * np.linalg.norm(PULLEYS_M - [x, y, z], axis=1)


def test_after_an_axis_stops_dead_the_cables_return_to_one_pose_and_the_stop_is_reached(project):
    cell = HealthyCell(project)
    plc, toolpath = cell.plc, cell.plc.program("MAIN").fbToolpath
    while not any(axis.moving for axis in cell.winches()):
        cell.run_ms(10)
    cell.run_ms(500)                                       # well into the move to stop 2
    plc.axes["GVL_IO.aAxis[2]"].inject_fault()
    cell.run_ms(2_000)
    halted = cell.lengths()
    # Axis 2 stopped dead while the others braked on the path: no pose fits all four.
    assert toolpath.bError
    off_pose = np.abs(halted - stop_lengths(toolpath.fPoseX, toolpath.fPoseY, toolpath.fPoseZ))
    assert off_pose.max() > 0.5
    plc.set("GVL_IO.bReset", True)
    cell.run_ms(10)
    plc.set("GVL_IO.bReset", False)
    for _ in range(1_500):                                 # gate, re-alignment, move: < 15 s
        if plc.get("GVL_CDPR.nStopId") == 2:
            break
        cell.run_ms(10)
    assert plc.get("GVL_CDPR.nStopId") == 2, "the interrupted stop was never reached"
    assert not toolpath.bError
    np.testing.assert_allclose(cell.lengths(), stop_lengths(0.10, 0.0, 0.70), atol=1e-9)
    cell.run_ms(20)                                        # the last step's velocity
    assert all(axis.standstill for axis in cell.winches())


def test_a_stop_outside_the_workspace_is_refused_before_any_motion(tmp_path):
    root = tmp_path / "twincat_st"
    shutil.copytree(TWINCAT_ST, root)
    source = root / TOOLPATH_FILE
    text = source.read_text(encoding="utf-8")
    assert text.count(STOP_TABLE_X) == 1
    # Stop 2 at x = 0.60 m: beyond the pulleys' footprint margin (the cable would go slack).
    source.write_text(text.replace(STOP_TABLE_X, STOP_TABLE_X.replace("0.10, 0.10", "0.60, 0.10")),
                      encoding="utf-8")
    cell = HealthyCell(load_project(root))
    toolpath = cell.plc.program("MAIN").fbToolpath
    cell.run_ms(10_000)
    assert toolpath.bError and toolpath.nErrorId == ERR_OUTSIDE_WORKSPACE
    assert toolpath.nMovesStarted == 0
    assert all(axis.peak_velocity == 0.0 for axis in cell.winches()), "an axis moved"
    np.testing.assert_allclose(cell.lengths(), stop_lengths(0.0, 0.0, 0.70), atol=1e-9)

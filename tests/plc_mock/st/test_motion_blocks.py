"""The executor's Tc2_MC2 blocks on simulated NC axes: their interfaces are the library's,
0 acceleration means the NC's default, the following error, linking, external set points,
homing and the NcToPlc symbols. Programs are compiled from ST text like any project."""

from __future__ import annotations

import math
import struct
from pathlib import Path

import pytest

from plc_mock.st import load_project
from plc_mock.st.stdlib import (
    BUILTIN_FBS,
    ERR_FOLLOWING_ERROR,
    ERR_NOT_LINKED,
    SimAxis,
)

from .conftest import XML_POU, write_plcproj


def program(tmp_path: Path, decl_vars: str, impl: str):
    """A project with PROGRAM P (``decl_vars`` inside VAR..END_VAR): its runtime and P."""
    root = tmp_path / "src"
    root.mkdir(exist_ok=True)
    decl = f"PROGRAM P\nVAR\n{decl_vars}\nEND_VAR"
    (root / "P.TcPOU").write_text(XML_POU.format(name="P", decl=decl, impl=impl))
    write_plcproj(root)
    plc = load_project(root).instantiate(programs=["P"])
    return plc, plc.program("P")


# The Tc2_MC2 interfaces (inputs, in/outs, outputs) as Beckhoff documents them, less the
# Options structs (reserved flags the simulation has no use for).
TC2_MC2 = {
    "MC_Power": ({"Enable", "Enable_Positive", "Enable_Negative", "Override", "BufferMode"},
                 {"Status", "Busy", "Active", "Error", "ErrorID"}),
    "MC_MoveAbsolute": ({"Execute", "Position", "Velocity", "Acceleration", "Deceleration",
                         "Jerk", "BufferMode"},
                        {"Done", "Busy", "Active", "CommandAborted", "Error", "ErrorID"}),
    "MC_Halt": ({"Execute", "Deceleration", "Jerk", "BufferMode"},
                {"Done", "Busy", "Active", "CommandAborted", "Error", "ErrorID"}),
    "MC_Home": ({"Execute", "Position", "HomingMode", "BufferMode", "bCalibrationCam"},
                {"Done", "Busy", "Active", "CommandAborted", "Error", "ErrorID"}),
    "MC_Reset": ({"Execute"}, {"Done", "Busy", "Error", "ErrorID"}),
    "MC_ReadActualPosition": ({"Enable"}, {"Valid", "Busy", "Error", "ErrorID", "Position"}),
    "MC_ReadAxisError": ({"Enable"}, {"Valid", "Busy", "Error", "ErrorID", "AxisErrorID"}),
    "MC_ExtSetPointGenEnable": ({"Execute", "Position", "PositionType"},
                                {"Done", "Busy", "Error", "ErrorID", "Enabled"}),
    "MC_ExtSetPointGenDisable": ({"Execute"}, {"Done", "Busy", "Error", "ErrorID", "Enabled"}),
}


@pytest.mark.parametrize("name", sorted(TC2_MC2))
def test_blocks_have_exactly_the_library_interface(name):
    inputs, outputs = TC2_MC2[name]
    declared = BUILTIN_FBS[name].ST_VARS
    assert {v for v, (d, _) in declared.items() if d == "in"} == inputs
    assert {v for v, (d, _) in declared.items() if d == "out"} == outputs
    assert {v for v, (d, _) in declared.items() if d == "inout"} == {"Axis"}


def test_zero_acceleration_and_deceleration_take_the_nc_defaults(tmp_path):
    plc, p = program(tmp_path, """
        ax : AXIS_REF; pw : MC_Power; mv : MC_MoveAbsolute; h : MC_Halt; bHalt : BOOL;""", """
        pw(Axis := ax, Enable := TRUE, Enable_Positive := TRUE, Enable_Negative := TRUE);
        mv(Axis := ax, Execute := pw.Status, Position := 100.0, Velocity := 400.0,
           Acceleration := 0.0, Deceleration := 0.0);
        h(Axis := ax, Execute := bHalt, Deceleration := 0.0);""")
    axis = plc.axes["P.ax"]
    velocities = []
    for _ in range(100):
        plc.cycle()
        velocities.append(axis.velocity)
    assert p.mv.Done and not p.mv.Error and axis.position == 100.0
    accel = [(b - a) / 0.01 for a, b in zip(velocities, velocities[1:], strict=False)]
    assert max(accel) == pytest.approx(SimAxis.DEFAULT_ACCELERATION)
    assert min(accel) == pytest.approx(-SimAxis.DEFAULT_DECELERATION)
    p.bHalt = True
    plc.cycle()
    assert p.h.Busy or p.h.Done
    assert not p.h.Error


def test_negative_acceleration_is_refused(tmp_path):
    plc, p = program(tmp_path, "ax : AXIS_REF; pw : MC_Power; mv : MC_MoveAbsolute;", """
        pw(Axis := ax, Enable := TRUE);
        mv(Axis := ax, Execute := pw.Status, Position := 10.0, Velocity := 10.0,
           Acceleration := -1.0);""")
    plc.run_cycles(3)
    assert p.mv.Error and p.mv.ErrorID != 0 and plc.axes["P.ax"].position == 0.0


def test_following_error_is_velocity_times_the_dead_time(tmp_path):
    plc, p = program(tmp_path, "ax : AXIS_REF; pw : MC_Power; mv : MC_MoveAbsolute;", """
        pw(Axis := ax, Enable := TRUE);
        mv(Axis := ax, Execute := pw.Status, Position := 1000.0, Velocity := 100.0,
           Acceleration := 1000.0);""")
    plc.run_cycles(100)                                   # cruising at 100 mm/s
    axis = plc.axes["P.ax"]
    assert axis.velocity == pytest.approx(100.0)
    assert axis.following_error == pytest.approx(100.0 * SimAxis.LAG_CYCLES * 0.01)
    assert plc.get("P.ax.NcToPlc.PosDiff") == pytest.approx(axis.following_error)


def test_a_set_point_jump_trips_the_following_error_monitoring(tmp_path):
    plc, p = program(tmp_path, """
        ax : AXIS_REF; pw : MC_Power; on : MC_ExtSetPointGenEnable; rd : MC_ReadAxisError;
        fSet : LREAL; bFed : BOOL;""", """
        pw(Axis := ax, Enable := TRUE);
        on(Axis := ax, Execute := pw.Status, PositionType := E_PositionType.POSITIONTYPE_ABSOLUTE);
        IF on.Enabled THEN
            bFed := MC_ExtSetPointGenFeed(Position := fSet, Velocity := 0.0, Acceleration := 0.0,
                                          Direction := 0, Axis := ax);
        END_IF
        rd(Axis := ax, Enable := TRUE);""")
    plc.run_cycles(5)
    assert p.on.Enabled and p.rd.AxisErrorID == 0 and p.bFed is False
    p.fSet = SimAxis.FOLLOWING_ERROR_LIMIT + 1.0
    plc.run_cycles(2)
    axis = plc.axes["P.ax"]
    assert p.rd.AxisErrorID == ERR_FOLLOWING_ERROR and p.pw.Error and not p.pw.Status
    assert axis.position == 0.0 and not p.on.Enabled        # stopped dead, generator off


def test_external_set_points_drive_the_axis_after_the_dead_time(tmp_path):
    plc, p = program(tmp_path, """
        ax : AXIS_REF; pw : MC_Power; on : MC_ExtSetPointGenEnable; off : MC_ExtSetPointGenDisable;
        fSet : LREAL; bOff : BOOL; bFed : BOOL;""", """
        pw(Axis := ax, Enable := TRUE);
        on(Axis := ax, Execute := pw.Status, PositionType := E_PositionType.POSITIONTYPE_ABSOLUTE);
        IF on.Enabled THEN
            fSet := fSet + 0.5;               (* 50 mm/s *)
            bFed := MC_ExtSetPointGenFeed(fSet, 50.0, 0.0, 1, ax);
        END_IF
        off(Axis := ax, Execute := bOff);""")
    plc.run_cycles(50)
    axis = plc.axes["P.ax"]
    assert axis.set_position == p.fSet
    assert axis.position == pytest.approx(p.fSet - 0.5 * SimAxis.LAG_CYCLES)
    assert axis.velocity == 50.0
    p.bOff = True
    plc.run_cycles(60)
    assert not p.off.Enabled and p.off.Done and axis.standstill
    # It braked from 50 mm/s at the NC's deceleration and stays: no feed moves it any more.
    assert axis.position == pytest.approx(p.fSet + 50.0**2 / (2 * SimAxis.DEFAULT_DECELERATION))
    resting = axis.position
    plc.run_cycles(10)
    assert axis.position == resting


def test_an_unlinked_axis_never_powers_or_moves(tmp_path):
    # An AXIS_REF inside a function block instance is linked to no NC axis (the mock links
    # GVL and PROGRAM variables).
    root = tmp_path / "src"
    root.mkdir()
    (root / "FB_Local.TcPOU").write_text(XML_POU.format(
        name="FB_Local",
        decl="FUNCTION_BLOCK FB_Local\nVAR\nax : AXIS_REF; pw : MC_Power; mv : MC_MoveAbsolute;"
             "\nrs : MC_Reset; rd : MC_ReadActualPosition;\nEND_VAR",
        impl="pw(Axis := ax, Enable := TRUE);\n"
             "mv(Axis := ax, Execute := TRUE, Position := 10.0, Velocity := 10.0);\n"
             "rs(Axis := ax, Execute := TRUE);\nrd(Axis := ax, Enable := TRUE);"))
    (root / "P.TcPOU").write_text(XML_POU.format(
        name="P", decl="PROGRAM P\nVAR\nfb : FB_Local;\nEND_VAR", impl="fb();"))
    write_plcproj(root)
    plc = load_project(root).instantiate(programs=["P"])
    plc.run_cycles(20)
    fb = plc.program("P").fb
    assert plc.axes == {}
    assert not fb.pw.Status and fb.pw.Error and fb.pw.ErrorID == ERR_NOT_LINKED
    assert fb.mv.Error and fb.mv.ErrorID == ERR_NOT_LINKED and not fb.mv.Busy
    assert fb.rs.Error and not fb.rd.Valid and fb.rd.Error
    assert fb.ax.position == 0.0 and fb.ax.peak_velocity == 0.0


def test_homing_direct_sets_the_position_without_a_move(tmp_path):
    plc, p = program(tmp_path, """
        ax : AXIS_REF; pw : MC_Power; hm : MC_Home;""", """
        pw(Axis := ax, Enable := TRUE);
        hm(Axis := ax, Execute := pw.Status, Position := 1180.7,
           HomingMode := MC_HomingMode.MC_Direct);""")
    plc.run_cycles(3)
    axis = plc.axes["P.ax"]
    assert p.hm.Done and axis.homed and axis.position == 1180.7 and axis.peak_velocity == 0.0


def test_axes_serve_their_nc_values_by_symbol(tmp_path):
    plc, p = program(tmp_path, "ax : AXIS_REF; pw : MC_Power; mv : MC_MoveAbsolute;", """
        pw(Axis := ax, Enable := TRUE);
        mv(Axis := ax, Execute := pw.Status, Position := 500.0, Velocity := 80.0,
           Acceleration := 400.0);""")
    plc.run_cycles(60)
    axis = plc.axes["P.ax"]
    info = plc.resolve("P.ax.NcToPlc.ActPos")
    assert (info.type_name, info.size) == ("LREAL", 8)
    assert struct.unpack("<d", plc.read_bytes("P.ax.NcToPlc.ActPos"))[0] == axis.position
    assert struct.unpack("<d", plc.read_bytes("p.AX.nctoplc.actvelo"))[0] == axis.velocity
    assert math.isclose(plc.get("P.ax.NcToPlc.ActVelo"), 80.0)

"""Unit tests of the ST executor on small inline sources (written as real TwinCAT XML files)."""

from __future__ import annotations

import re
import struct
from pathlib import Path

import pytest

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from plc_mock.st import (
    StCompileError,
    StRuntimeError,
    SymbolError,
    UnsupportedConstruct,
    load_project,
)
from plc_mock.st.stdlib import SimAxis
from plc_mock.st.types import f32

from .conftest import XML_POU, write_plcproj

XML_DUT = """<?xml version="1.0" encoding="utf-8"?>
<TcPlcObject Version="1.1.0.1" ProductVersion="3.1.4024.12">
  <DUT Name="{name}" Id="{{00000000-0000-0000-0000-000000000002}}">
    <Declaration><![CDATA[{decl}]]></Declaration>
  </DUT>
</TcPlcObject>
"""
XML_GVL = """<?xml version="1.0" encoding="utf-8"?>
<TcPlcObject Version="1.1.0.1" ProductVersion="3.1.4024.12">
  <GVL Name="{name}" Id="{{00000000-0000-0000-0000-000000000003}}">
    <Declaration><![CDATA[{decl}]]></Declaration>
  </GVL>
</TcPlcObject>
"""


def program(tmp_path: Path, decl_vars: str, impl: str, duts: dict[str, str] | None = None):
    """A project with PROGRAM P (``decl_vars`` inside VAR..END_VAR) and optional DUTs."""
    root = tmp_path / "src"
    root.mkdir(exist_ok=True)
    decl = f"PROGRAM P\nVAR\n{decl_vars}\nEND_VAR"
    (root / "P.TcPOU").write_text(XML_POU.format(name="P", decl=decl, impl=impl))
    for name, text in (duts or {}).items():
        (root / f"{name}.TcDUT").write_text(XML_DUT.format(name=name, decl=text))
    write_plcproj(root)
    plc = load_project(root).instantiate(programs=["P"])
    return plc, plc.program("P")


# --- integers --------------------------------------------------------------------------------
def test_integer_stores_wrap_around_like_twincat(tmp_path):
    plc, p = program(tmp_path, """
        u8 : USINT := 255; i16 : INT := 32767; u32 : UDINT := 0; i32 : DINT := 2147483647;
        s8 : SINT := -128; w : WORD := 16#FFFF; lag : UDINT; bLagBig : BOOL;
        nA : UDINT := 3; nB : UDINT := 5;""", """
        u8 := u8 + 1; i16 := i16 + 1; u32 := u32 - 1; i32 := i32 + 1; s8 := s8 - 1;
        w := w + 2;
        bLagBig := nA - nB > 5;  (* UDINT arithmetic wraps before the comparison *)
        lag := nA - nB;""")
    plc.cycle()
    assert (p.u8, p.i16, p.u32, p.i32, p.s8, p.w) == (0, -32768, 0xFFFFFFFF, -2**31, 127, 1)
    assert p.bLagBig is True and p.lag == 0xFFFFFFFE


def test_integer_division_and_mod_truncate_toward_zero(tmp_path):
    plc, p = program(tmp_path, "q : INT; r : INT; a : INT := -7; b : INT := 2; u : UINT;",
                     "q := a / b; r := a MOD b; u := UINT#7 / UINT#2;")
    plc.cycle()
    assert (p.q, p.r, p.u) == (-3, -1, 3)


def test_real_is_float32_and_lreal_is_float64(tmp_path):
    plc, p = program(tmp_path, "r : REAL; l : LREAL; n : INT; m : INT;",
                     "r := 0.1; l := 0.1; r := r * 3.0; n := REAL_TO_INT(2.5); "
                     "m := REAL_TO_INT(-2.5);")
    plc.cycle()
    assert p.r == f32(f32(0.1) * 3.0) and p.r != 0.1 * 3.0
    assert p.l == 0.1
    assert (p.n, p.m) == (3, -3)   # rounds half away from zero


def test_time_arithmetic_is_unsigned_milliseconds(tmp_path):
    plc, p = program(tmp_path, "a : TIME; b : TIME; c : TIME; f : LREAL; bLess : BOOL;", """
        a := T#1S + T#500MS;
        b := T#100MS - T#200MS;          (* TIME is UDINT ms: wraps *)
        c := T#1M30S * 2;
        f := TIME_TO_LREAL(T#2S500MS);
        bLess := T#999MS < T#1S;""")
    plc.cycle()
    assert (p.a, p.b, p.c, p.f, p.bLess) == (1500, 2**32 - 100, 180_000, 2500.0, True)


def test_control_flow(tmp_path):
    plc, p = program(tmp_path, "i : INT; n : INT; k : INT; s : INT; w : INT; e : INT;", """
        n := 0;
        FOR i := 1 TO 10 BY 2 DO
            IF i = 5 THEN CONTINUE; END_IF
            n := n + i;
        END_FOR
        k := 0;
        WHILE TRUE DO k := k + 1; IF k >= 7 THEN EXIT; END_IF END_WHILE
        REPEAT w := w + 3; UNTIL w > 10 END_REPEAT
        CASE n OF
        0..3: s := 1;
        4, 20: s := 2;
        ELSE s := 3;
        END_CASE""")
    plc.cycle()
    assert (p.n, p.k, p.w, p.s) == (1 + 3 + 7 + 9, 7, 12, 2)


def test_extends_methods_functions_strings_and_2d_arrays(tmp_path):
    root = tmp_path / "src"
    root.mkdir()
    (root / "FB_A.TcPOU").write_text(XML_POU.format(
        name="FB_A", decl="FUNCTION_BLOCK FB_A\nVAR_INPUT\n n : INT;\nEND_VAR\n"
                          "VAR_OUTPUT\n m : INT;\nEND_VAR", impl="m := n * 2;"))
    method = """<Method Name="Twice" Id="{00000000-0000-0000-0000-000000000009}">
      <Declaration><![CDATA[METHOD Twice : INT
VAR_INPUT
    k : INT;
END_VAR]]></Declaration>
      <Implementation>
        <ST><![CDATA[Twice := 2 * k;]]></ST>
      </Implementation>
    </Method>
  </POU>"""
    (root / "FB_B.TcPOU").write_text(XML_POU.format(
        name="FB_B", decl="FUNCTION_BLOCK FB_B EXTENDS FB_A",
        impl="m := n * 3 + THIS^.Twice(k := n);").replace("</POU>", method))
    (root / "F_Sq.TcPOU").write_text(XML_POU.format(
        name="F_Sq", decl="FUNCTION F_Sq : LREAL\nVAR_INPUT\n x : LREAL;\nEND_VAR",
        impl="F_Sq := x * x;"))
    plc, p = program(tmp_path, """
        a2 : ARRAY[1..2, 0..2] OF INT; s : STRING(20) := 'hi'; s2 : STRING; b : BOOL;
        c : BOOL := TRUE; fb : FB_B; x : LREAL; y : INT;""", """
        a2[2, 1] := 7;
        s2 := CONCAT(s, ' there');
        b S= TRUE;
        c R= TRUE;
        fb(n := 5);
        x := F_Sq(x := 3.0) + LIMIT(0.0, 5.0, 3.0) + MAX(1.0, 2.0);
        y := SEL(b, 1, 2) + TRUNC(2.7) + MIN(4, 9);""")
    plc.cycle()
    assert p.a2 == [[0, 0, 0], [0, 7, 0]] and p.s2 == "hi there"
    assert (p.b, p.c, p.fb.m, p.x, p.y) == (True, False, 25, 14.0, 8)
    assert plc.call_function("F_Sq", 4.0) == 16.0


# --- standard FBs ----------------------------------------------------------------------------
def test_timers_and_triggers_in_simulated_time(tmp_path):
    plc, p = program(tmp_path, """
        ton1 : TON; tof1 : TOF; tp1 : TP; rt : R_TRIG; ft : F_TRIG; bIn : BOOL;
        nCycle : INT; nRise : INT; nFall : INT;""", """
        bIn := nCycle >= 5 AND nCycle < 40;
        ton1(IN := bIn, PT := T#100MS);
        tof1(IN := bIn, PT := T#50MS);
        tp1(IN := bIn, PT := T#70MS);
        rt(CLK := bIn);
        ft(CLK := bIn);
        IF rt.Q THEN nRise := nRise + 1; END_IF
        IF ft.Q THEN nFall := nFall + 1; END_IF
        nCycle := nCycle + 1;""")
    trace = []
    for _ in range(60):
        plc.cycle()
        trace.append((p.ton1.Q, p.tof1.Q, p.tp1.Q))
    ton = [i for i, (q, _, _) in enumerate(trace) if q]
    tof = [i for i, (_, q, _) in enumerate(trace) if q]
    tp = [i for i, (_, _, q) in enumerate(trace) if q]
    assert ton == list(range(15, 40))      # IN from cycle 5: Q after 100 ms = 10 cycles
    assert tof == list(range(5, 45))       # falls 50 ms after IN fell at cycle 40
    assert tp == list(range(5, 12))        # a 70 ms pulse
    assert (p.nRise, p.nFall) == (1, 1)
    assert p.ton1.ET == 0 and p.tof1.ET == 50


def test_move_absolute_honours_velocity_and_acceleration(tmp_path):
    plc, p = program(tmp_path, """
        ax : AXIS_REF; pw : MC_Power; mv : MC_MoveAbsolute; nDone : INT; bGo : BOOL;""", """
        pw(Axis := ax, Enable := TRUE, Enable_Positive := TRUE, Enable_Negative := TRUE);
        mv(Axis := ax, Execute := bGo AND pw.Status, Position := 100.0, Velocity := 50.0,
           Acceleration := 200.0, Deceleration := 100.0);
        IF mv.Done THEN nDone := nDone + 1; END_IF""")
    axis = next(iter(plc.axes.values()))
    p.bGo = True
    velocities = []
    for _ in range(400):
        plc.cycle()
        velocities.append(axis.velocity)
        if p.mv.Done:
            break
    assert axis.position == 100.0 and p.mv.Done and not p.mv.Busy
    assert max(velocities) <= 50.0 + 1e-9
    accel = [(b - a) / 0.01 for a, b in zip(velocities, velocities[1:], strict=False)]
    assert max(accel) <= 200.0 + 1e-6 and min(accel) >= -100.0 * 1.05
    # Trapezoid: 0.25 s up, 0.5 s down, 1.625 s at 50 mm/s = 2.375 s, plus the axis' dead time
    # (its following error); allow two cycles.
    assert abs(len(velocities) * 0.01 - (2.375 + SimAxis.LAG_CYCLES * 0.01)) <= 0.03


def test_halt_aborts_a_move_and_unpowered_moves_fail(tmp_path):
    plc, p = program(tmp_path, """
        ax : AXIS_REF; ax2 : AXIS_REF; pw : MC_Power; mv : MC_MoveAbsolute;
        mv2 : MC_MoveAbsolute; h : MC_Halt; bHalt : BOOL;""", """
        pw(Axis := ax, Enable := TRUE);
        mv(Axis := ax, Execute := pw.Status, Position := 500.0, Velocity := 50.0,
           Acceleration := 100.0);
        h(Axis := ax, Execute := bHalt, Deceleration := 100.0);
        mv2(Axis := ax2, Execute := TRUE, Position := 1.0, Velocity := 1.0,
            Acceleration := 1.0);""")
    plc.run_cycles(100)
    assert p.mv.Busy and p.mv2.Error and p.mv2.ErrorID != 0   # ax2 was never powered
    p.bHalt = True
    plc.run_cycles(2)
    assert p.mv.CommandAborted and not p.mv.Busy
    plc.run_cycles(100)
    assert p.h.Done and plc.axes["P.ax"].velocity == 0.0 and plc.axes["P.ax"].position < 500.0


# --- errors ----------------------------------------------------------------------------------
def test_unsupported_construct_names_file_line_and_construct(tmp_path):
    with pytest.raises(UnsupportedConstruct) as info:
        program(tmp_path, "n : INT;\n    p : POINTER TO INT;", "n := 1;")
    text = str(info.value)
    assert "src/P.TcPOU:7:" in text and "IndirectSimpleSpecification" in text


def test_unsupported_statement_names_its_line(tmp_path):
    with pytest.raises(UnsupportedConstruct) as info:
        program(tmp_path, "n : INT;", "n := 1;\nn := 2;\nJMP lbl;\nlbl: n := 3;")
    assert str(info.value) == "src/P.TcPOU:11: unsupported construct JumpStatement"


def test_runtime_error_points_at_the_st_statement(tmp_path):
    plc, p = program(tmp_path, "a : ARRAY[1..4] OF INT; i : INT := 4;",
                     "i := i + 1;\na[i] := 1;")
    with pytest.raises(StRuntimeError) as info:
        plc.cycle()
    assert "src/P.TcPOU:10:" in str(info.value) and "outside [1..4]" in str(info.value)


def test_type_errors_are_refused_at_load(tmp_path):
    with pytest.raises(Exception, match=r"P.TcPOU:\d+: implicit REAL to INT"):
        program(tmp_path, "n : INT; r : REAL;", "n := r;")


# --- memory layout ---------------------------------------------------------------------------
def test_struct_layout_honours_pack_mode(tmp_path):
    duts = {
        "ST_Packed": "{attribute 'pack_mode' := '1'}\nTYPE ST_Packed :\nSTRUCT\n"
                     "b : BOOL; n : UDINT; f : LREAL;\nEND_STRUCT\nEND_TYPE",
        "ST_Natural": "TYPE ST_Natural :\nSTRUCT\nb : BOOL; n : UDINT; f : LREAL;\n"
                      "END_STRUCT\nEND_TYPE",
    }
    plc, p = program(tmp_path, "x : INT;", "x := 1;", duts)
    packed = plc.project.c.types["st_packed"]
    natural = plc.project.c.types["st_natural"]
    assert packed.size == 13 and [f.offset for f in packed.fields] == [0, 1, 5]
    assert natural.size == 16 and [f.offset for f in natural.fields] == [0, 4, 8]


def test_contract_symbols_have_the_interface_layout(project):
    plc = project.instantiate()
    sym = plc.symbols
    assert sym["GVL_CDPR.aTorqueBuffer"].size == 512 * 28
    assert sym["GVL_CDPR.stGateway"].size == 16
    assert [sym[f"GVL_CDPR.stGateway.{n}"].index_offset - sym["GVL_CDPR.stGateway"].index_offset
            for n in ("nHeartbeat", "nEvaluatedSeq", "bAnomaly", "bSafeToProceed", "eState",
                      "fRelDistance")] == [0, 4, 8, 9, 10, 12]
    assert (sym["GVL_CDPR.nSampleCount"].size, sym["GVL_CDPR.bAtStop"].size,
            sym["GVL_CDPR.nStopId"].size, sym["GVL_CDPR.eGateReason"].size) == (4, 1, 2, 2)
    assert sym["GVL_CDPR.bMayProceed"].ads_type == 33          # ADST_BIT
    assert {n.split(".")[1] for n in sym if n.startswith("GVL_CDPR.") and n.count(".") == 1} == {
        "aTorqueBuffer", "nSampleCount", "bAtStop", "nStopId", "stGateway", "bMayProceed",
        "eGateReason"}
    elem = plc.resolve("GVL_CDPR.aTorqueBuffer[3].afTorque[2]")
    assert elem.index_offset - sym["GVL_CDPR.aTorqueBuffer"].index_offset == 3 * 28 + 12 + 4


def test_bytes_written_are_seen_by_the_program_next_cycle(project):
    plc = project.instantiate()
    data = GATEWAY_STATUS_STRUCT.pack(7, 0, False, True, 2, 0.25)
    plc.write_bytes("GVL_CDPR.stGateway", data)
    assert plc.read_bytes("GVL_CDPR.stGateway") == data
    plc.set("GVL_IO.fMotorRatedCurrent", 1.0)    # one count: 1 mN·m
    plc.set("GVL_IO.fMotorTorqueConstant", 1.0)
    plc.set("GVL_IO.aiTorqueRaw", [500, 250, 750, 1000])
    plc.cycle()
    gate = plc.program("MAIN").fbGate
    assert gate.stGatewayStatus.nHeartbeat == 7 and gate.stGatewayStatus.fRelDistance == 0.25
    ring = plc.read_bytes("GVL_CDPR.aTorqueBuffer")
    seq, dc, *torque = struct.unpack_from("<IQ4f", ring, 0)
    assert seq == 0 and torque == pytest.approx([0.5, 0.25, 0.75, 1.0], abs=1e-6) and dc > 0
    assert plc.get("GVL_CDPR.nSampleCount") == 1


def test_memory_api_refuses_bad_paths_sizes_and_values(project):
    plc = project.instantiate()
    with pytest.raises(SymbolError, match="16"):
        plc.write_bytes("GVL_CDPR.stGateway", b"\0" * 15)
    with pytest.raises(SymbolError, match="no member"):
        plc.get("GVL_CDPR.nNoSuchThing")
    with pytest.raises(SymbolError, match=r"outside \[0..511\]"):
        plc.resolve("GVL_CDPR.aTorqueBuffer[512]")
    with pytest.raises(SymbolError, match="out of range"):
        plc.set("GVL_CDPR.nStopId", 70000)
    assert plc.get("gvl_cdpr.stgateway.nheartbeat") == 0      # names are case-insensitive


# --- integer semantics against a two's-complement reference --------------------------------
_INT_TYPES = {"SINT": (8, True), "INT": (16, True), "DINT": (32, True), "LINT": (64, True),
              "USINT": (8, False), "UINT": (16, False), "UDINT": (32, False),
              "ULINT": (64, False)}


def _wrap(value: int, bits: int, signed: bool) -> int:
    value &= (1 << bits) - 1
    return value - (1 << bits) if signed and value >> (bits - 1) else value


def _trunc_div(a: int, b: int) -> int:
    q = abs(a) // abs(b)
    return q if (a >= 0) == (b >= 0) else -q


@pytest.fixture(scope="module")
def arithmetic(tmp_path_factory):
    decls, body = [], []
    for t in _INT_TYPES:
        decls.append(f"a{t}, b{t}, s{t}, d{t}, p{t}, q{t}, r{t} : {t};")
        body.append(f"s{t} := a{t} + b{t}; d{t} := a{t} - b{t}; p{t} := a{t} * b{t};")
        body.append(f"IF b{t} <> 0 THEN q{t} := a{t} / b{t}; r{t} := a{t} MOD b{t}; END_IF")
    return program(tmp_path_factory.mktemp("arith"), "\n".join(decls), "\n".join(body))


@pytest.mark.parametrize("type_name", list(_INT_TYPES))
def test_integer_arithmetic_matches_twos_complement(arithmetic, type_name):
    hypothesis = pytest.importorskip("hypothesis")
    st = hypothesis.strategies
    plc, p = arithmetic
    bits, signed = _INT_TYPES[type_name]
    lo, hi = (-(1 << (bits - 1)), (1 << (bits - 1)) - 1) if signed else (0, (1 << bits) - 1)

    @hypothesis.settings(max_examples=150, deadline=None)
    @hypothesis.given(st.integers(lo, hi), st.integers(lo, hi))
    def check(a, b):
        setattr(p, f"a{type_name}", a)
        setattr(p, f"b{type_name}", b)
        plc.cycle()
        assert getattr(p, f"s{type_name}") == _wrap(a + b, bits, signed)
        assert getattr(p, f"d{type_name}") == _wrap(a - b, bits, signed)
        assert getattr(p, f"p{type_name}") == _wrap(a * b, bits, signed)
        if b != 0:
            assert getattr(p, f"q{type_name}") == _wrap(_trunc_div(a, b), bits, signed)
            assert getattr(p, f"r{type_name}") == _wrap(a - b * _trunc_div(a, b), bits, signed)

    check()


# --- TcUnit as strict as TcUnit ---------------------------------------------------------------
def suite_project(tmp_path: Path, decl_vars: str, body: str):
    """A project with one TcUnit suite FB_S (``body`` between TEST and TEST_FINISHED) run by
    PROGRAM P; returns the results of one TcUnit run."""
    root = tmp_path / "suite"
    root.mkdir(exist_ok=True)
    (root / "FB_S.TcPOU").write_text(XML_POU.format(
        name="FB_S", decl=f"FUNCTION_BLOCK FB_S EXTENDS FB_TestSuite\nVAR\n{decl_vars}\nEND_VAR",
        impl=f"TEST('T');\n{body}\nTEST_FINISHED();"))
    (root / "P.TcPOU").write_text(XML_POU.format(
        name="P", decl="PROGRAM P\nVAR\n    fbSuite : FB_S;\nEND_VAR", impl="TcUnit.RUN();"))
    (root / "E_Colour.TcDUT").write_text(XML_DUT.format(
        name="E_Colour", decl="{attribute 'qualified_only'}\n{attribute 'strict'}\n"
                              "TYPE E_Colour :\n(\n    RED := 0,\n    GREEN := 1\n) INT;\n"
                              "END_TYPE"))
    write_plcproj(root)
    return load_project(root).instantiate(programs=["P"]).run_tcunit(max_cycles=5)


@pytest.mark.parametrize(("decl", "call", "reason"), [
    ("n : INT;", "AssertEquals(Expected := 3, Actual := n, Message := 'm');",
     "Expected is a literal, constant or expression"),
    ("e : E_Colour;", "AssertEquals(Expected := e, Actual := E_Colour.GREEN, Message := 'm');",
     "Actual is a literal, constant or expression"),
    ("n : INT; k : INT;", "AssertEquals(Expected := n + 1, Actual := k, Message := 'm');",
     "Expected is a literal, constant or expression"),
    ("n : INT; u : UINT;", "AssertEquals(Expected := n, Actual := u, Message := 'm');",
     "Expected is INT and Actual is UINT"),
    ("r : REAL;", "AssertEquals_REAL(Expected := 1.0, Actual := r, Message := 'm');",
     "AssertEquals_REAL needs delta"),
    ("n : INT;", "AssertEquals_INT(Expected := 70000, Actual := n, Message := 'm');",
     "70000 does not fit INT"),
    ("n : INT;", "AssertEquals_INT(Expected := 1, Actual := n, Msg := 'm');",
     "AssertEquals_INT has no input Msg"),
    ("d : DATE;", "AssertEquals_DATE(Expected := d, Actual := d, Message := 'm');",
     "unknown type DATE"),
])
def test_tcunit_refuses_what_tcunit_refuses(tmp_path, decl, call, reason):
    with pytest.raises(StCompileError) as info:
        suite_project(tmp_path, decl, call)
    text = str(info.value)
    assert text.startswith("suite/FB_S.TcPOU:") and reason in text, text


def test_typed_asserts_take_tcunits_parameters_and_compare(tmp_path):
    results = suite_project(tmp_path, """
        n : INT := 3; u : UDINT := 16#FFFFFFFF; e : E_Colour := E_Colour.GREEN; r : REAL := 0.1;
        l : LREAL := 0.1; s : STRING := 'abc'; t : TIME := T#1S; b : BOOL := TRUE; n2 : INT := 3;
        w : WORD := 16#FFFF; q : ULINT := 5;""", """
        AssertEquals_INT(Expected := 3, Actual := n, Message := 'int');
        AssertEquals_UDINT(Expected := 16#FFFFFFFF, Actual := u, Message := 'udint');
        AssertEquals_INT(Expected := E_Colour.GREEN, Actual := e, Message := 'enum as its INT');
        AssertEquals_REAL(Expected := 0.1, Actual := r, Delta := 0.0, Message := 'real');
        AssertEquals_LREAL(Expected := 0.1, Actual := l, Delta := 0.0, Message := 'lreal');
        AssertEquals_STRING(Expected := 'abc', Actual := s, Message := 'string');
        AssertEquals_TIME(Expected := T#1000MS, Actual := t, Message := 'time');
        AssertEquals_BOOL(Expected := TRUE, Actual := b, Message := 'bool');
        AssertEquals_WORD(Expected := 16#FFFF, Actual := w, Message := 'word');
        AssertEquals_ULINT(Expected := ULINT#5, Actual := q, Message := 'ulint');
        AssertEquals(Expected := n2, Actual := n, Message := 'two variables of one type');
        AssertEquals_INT(Expected := 4, Actual := n, Message := 'this one fails');""")
    (result,) = results
    assert result.finished and result.assertions == 12
    assert len(result.failures) == 1 and "Expected 4, Actual 3, this one fails" in \
        result.failures[0]


# --- x64 integer intermediates, float32 REAL --------------------------------------------------
def test_integer_intermediates_are_64_bit_and_stores_truncate(tmp_path):
    plc, p = program(tmp_path, """
        w1 : WORD := 65535; w2 : WORD := 0; w3 : WORD; u8 : USINT := 0; i16 : INT := 32767;
        d : DINT := 2147483647; l : LINT; nA : UDINT := 3; nB : UDINT := 5; nCut : LINT;
        bSumIsZero, bStoredIsZero, bByteUnderflow, bNoIntOverflow, bUnsignedDiffHuge : BOOL;
        bWrapped : BOOL;""", """
        bSumIsZero := (w1 + 1) = w2;           (* 65536 in the register: FALSE *)
        w3 := w1 + 1;                          (* truncated on the store: 0 *)
        bStoredIsZero := w3 = w2;
        bByteUnderflow := u8 - 1 <> 255;       (* 2^64 - 1, not 255: TRUE *)
        bNoIntOverflow := i16 + 1 > i16;       (* 32768 in the register: TRUE *)
        l := d + 1;                            (* 2^31: DINT + DINT is not cut to DINT *)
        bUnsignedDiffHuge := nA - nB > 16#FFFFFFFF;  (* 2^64 - 2 as an unsigned register *)
        nCut := UDINT_TO_LINT(nA - nB);        (* a conversion cuts to UDINT first *)
        bWrapped := UDINT_TO_LINT(nA - nB) = 16#FFFFFFFE;""")
    plc.cycle()
    assert (p.bSumIsZero, p.w3, p.bStoredIsZero, p.bByteUnderflow, p.bNoIntOverflow) == \
        (False, 0, True, True, True)
    assert p.l == 2**31 and p.bUnsignedDiffHuge is True
    assert p.nCut == 2**32 - 2 and p.bWrapped is True


def test_real_operations_round_to_float32_each_time(tmp_path):
    plc, p = program(tmp_path, """
        r : REAL := 16777216.0; rDiff : REAL; bSame : BOOL; l : LREAL := 16777216.0;
        lDiff : LREAL; n : DINT := 16777217; rN : REAL; r3 : REAL := 3.0; rOneThird : REAL;
        lFromReal : LREAL;""", """
        rDiff := r + 1.0 - r;       (* 2^24 + 1 is not a float32: (r + 1.0) = r *)
        bSame := (r + 1.0) = r;
        lDiff := l + 1.0 - l;
        rN := n + r3 - r3;          (* DINT -> REAL rounds the operand, too *)
        rOneThird := 1.0 / r3;
        lFromReal := REAL_TO_LREAL(1.0 / r3);""")
    plc.cycle()
    assert p.rDiff == 0.0 and p.bSame is True and p.lDiff == 1.0
    assert p.rN == 16777216.0
    assert p.rOneThird == f32(1.0 / 3.0) and p.lFromReal == f32(1.0 / 3.0) != 1.0 / 3.0


# --- BOOL bytes and MEMCPY ------------------------------------------------------------------
def test_a_bool_keeps_the_byte_ads_wrote_and_memcpy_sees_it(tmp_path):
    duts = {"ST_Flags": "{attribute 'pack_mode' := '1'}\nTYPE ST_Flags :\nSTRUCT\n"
                        "b1 : BOOL; b2 : BOOL; n : UDINT;\nEND_STRUCT\nEND_TYPE"}
    root = tmp_path / "src"
    root.mkdir()
    (root / "GVL_X.TcGVL").write_text(XML_GVL.format(
        name="GVL_X", decl="{attribute 'qualified_only'}\nVAR_GLOBAL\n    stFlags : ST_Flags;\n"
                           "    bRaw : BOOL;\nEND_VAR"))
    plc, p = program(tmp_path, "nByte1 : BYTE; nByte2 : BYTE; nRawByte : BYTE; "
                               "aCopy : ARRAY[0..5] OF BYTE;", """
        MEMCPY(destAddr := ADR(nByte1), srcAddr := ADR(GVL_X.stFlags.b1), n := SIZEOF(nByte1));
        MEMCPY(destAddr := ADR(nByte2), srcAddr := ADR(GVL_X.stFlags.b2), n := 1);
        MEMCPY(destAddr := ADR(nRawByte), srcAddr := ADR(GVL_X.bRaw), n := 1);
        MEMCPY(destAddr := ADR(aCopy), srcAddr := ADR(GVL_X.stFlags), n := SIZEOF(aCopy));""",
                     duts)
    plc.write_bytes("GVL_X.stFlags", bytes([2, 255, 7, 0, 0, 0]))
    plc.write_bytes("GVL_X.bRaw", bytes([1]))
    assert plc.read_bytes("GVL_X.stFlags") == bytes([2, 255, 7, 0, 0, 0])
    assert plc.get("GVL_X.stFlags.b1") == 2 and plc.get("GVL_X.bRaw") is True
    plc.cycle()
    assert (p.nByte1, p.nByte2, p.nRawByte) == (2, 255, 1)
    assert p.aCopy == [2, 255, 7, 0, 0, 0]


@pytest.mark.parametrize(("impl", "reason"), [
    ("MEMCPY(destAddr := nByte, srcAddr := ADR(nWord), n := 1);",
     "destAddr must be ADR(variable)"),
    ("MEMCPY(destAddr := ADR(nByte), srcAddr := ADR(nWord), n := 2);",
     "n must be a constant of 1..1"),
    ("MEMCPY(ADR(nByte), ADR(nWord), 1);", "ADR outside MEMCPY"),
    ("MEMCPY(destAddr := ADR(nByte), srcAddr := ADR(nWord));", "MEMCPY needs destAddr"),
    ("nByte := SIZEOF(fbTon);", "SIZEOF of TON"),
])
def test_memcpy_refuses_what_it_cannot_do_exactly(tmp_path, impl, reason):
    with pytest.raises(StCompileError, match=re.escape(reason)):
        program(tmp_path, "nByte : BYTE; nWord : WORD; fbTon : TON;", impl)


# --- task timing ----------------------------------------------------------------------------
def test_cycle_timing_jitters_and_skips_ticks_reproducibly(tmp_path):
    from plc_mock.st.runtime import CycleTiming

    def starts(timing):
        plc, p = program(tmp_path, "nCycles : UDINT;", "nCycles := nCycles + 1;")
        plc = plc.project.instantiate(programs=["P"], timing=timing)
        seen = []
        for _ in range(400):
            seen.append(plc.now_ms)
            plc.cycle()
        return seen, plc.program("P").nCycles

    timing = CycleTiming(jitter_ms=4, overrun_share=0.05, max_skipped_ticks=2, seed=7)
    seen, cycles = starts(timing)
    steps = [b - a for a, b in zip(seen, seen[1:], strict=False)]
    assert cycles == 400 and seen == starts(timing)[0]
    assert all(b > a for a, b in zip(seen, seen[1:], strict=False))
    assert all(s % 10 <= 4 for s in seen) and max(steps) > 20 and min(steps) < 10
    with pytest.raises(ValueError, match="jitter_ms must be 0..9"):
        plc, _ = program(tmp_path, "n : INT;", "n := 1;")
        plc.project.instantiate(programs=["P"], timing=CycleTiming(jitter_ms=10))

"""Unit tests of the ST executor on small inline sources (written as real TwinCAT XML files)."""

from __future__ import annotations

import struct
from pathlib import Path

import pytest

from plc_mock.st import StRuntimeError, SymbolError, UnsupportedConstruct, load_project
from plc_mock.st.stdlib import SimAxis
from plc_mock.st.types import f32

XML_POU = """<?xml version="1.0" encoding="utf-8"?>
<TcPlcObject Version="1.1.0.1" ProductVersion="3.1.4024.12">
  <POU Name="{name}" Id="{{00000000-0000-0000-0000-000000000001}}" SpecialFunc="None">
    <Declaration><![CDATA[{decl}]]></Declaration>
    <Implementation>
      <ST><![CDATA[{impl}]]></ST>
    </Implementation>
  </POU>
</TcPlcObject>
"""
XML_DUT = """<?xml version="1.0" encoding="utf-8"?>
<TcPlcObject Version="1.1.0.1" ProductVersion="3.1.4024.12">
  <DUT Name="{name}" Id="{{00000000-0000-0000-0000-000000000002}}">
    <Declaration><![CDATA[{decl}]]></Declaration>
  </DUT>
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
    data = struct.pack("<II??hf", 7, 0, False, True, 2, 0.25)
    plc.write_bytes("GVL_CDPR.stGateway", data)
    assert plc.read_bytes("GVL_CDPR.stGateway") == data
    plc.set("GVL_IO.afActTorque", [0.5, 0.25, 0.75, 1.0])
    plc.cycle()
    gate = plc.program("MAIN").fbGate
    assert gate.stGatewayStatus.nHeartbeat == 7 and gate.stGatewayStatus.fRelDistance == 0.25
    ring = plc.read_bytes("GVL_CDPR.aTorqueBuffer")
    seq, dc, *torque = struct.unpack_from("<IQ4f", ring, 0)
    assert seq == 0 and torque == [0.5, 0.25, 0.75, 1.0] and dc > 0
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

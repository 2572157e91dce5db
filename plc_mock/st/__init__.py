"""Structured Text executor: runs the TwinCAT 3 sources of ``twincat_st/`` in simulated time.

The executor parses every .TcPOU/.TcGVL/.TcDUT once with blark, compiles the
``blark.transform`` dataclasses into one generated Python module (one class per
FUNCTION_BLOCK/PROGRAM, one function per FUNCTION) and runs programs cyclically
in a simulated 10 ms task. Constructs it does not implement fail at load time
with ``file:line: unsupported construct <Name>``; nothing is skipped silently.

API (what the ADS/OPC-UA servers and the tests use)::

    from plc_mock.st import load_project
    project = load_project(Path("twincat_st"))       # parse + compile, once
    plc = project.instantiate(programs=["MAIN"])     # fresh memory, axes, clock
    plc.cycle()                                      # one 10 ms task cycle
    plc.run_for_ms(2000)                             # many cycles
    plc.now_ms                                       # simulated task time

    plc.symbols["GVL_CDPR.nSampleCount"]             # SymbolInfo(name, type_name, size,
                                                     #   index_group, index_offset, ads_type, ...)
    plc.read_bytes("GVL_CDPR.aTorqueBuffer")         # 14336 bytes, TwinCAT layout
    plc.write_bytes("GVL_CDPR.stGateway", data16)    # seen by the program on the next cycle
    plc.get("GVL_CDPR.bMayProceed")                  # -> False
    plc.set("GVL_IO.aiTorqueRaw", [1372, 1646, 1920, 1372])
    plc.resolve("GVL_CDPR.aTorqueBuffer[3].nSeq")    # SymbolInfo of any sub-path
    plc.program("MAIN").fbGate.bHold                 # program instances, for tests
    plc.axes                                         # {"GVL_IO.aAxis[1]": SimAxis, ...}
    plc.call_function("F_CableLength", 0.0, 0.0, 0.7, 1)   # an ST FUNCTION, from Python
    project.instantiate(programs=["PRG_TEST"]).run_tcunit()  # TcUnit results

Modules, by stage: ``plcproj`` (the .plcproj and its task), ``project`` (loading:
parse, compile, link), ``types`` (ST types, layout, codec), ``declarations``
(variables, FBs, methods, functions, scopes), ``compiler`` (a project's types and POU
signatures), ``values`` (typed code, TwinCAT's arithmetic and conversion rules),
``expressions``, ``builtins`` (standard functions), ``statements`` (POU bodies ->
Python), ``tcunit_asserts`` (TcUnit's asserts checked at compile time); at run time
``memory`` (symbols, bytes), ``stdlib`` (TON..F_TRIG, MC_* on ``SimAxis``), ``tcunit``
(FB_TestSuite and the runner), ``runtime`` (one PLC).

Memory model: globals are Python values (see ``types``); bytes are produced and
consumed on demand in the declared layout (pack_mode honoured, little-endian:
ST_TorqueSample 28 bytes, ST_GatewayStatus 16, BOOL 1, INT enum 2, UDINT 4,
ULINT 8, REAL 4). ``symbols`` lists every GVL variable with a memory image and,
recursively, every struct member (array elements via ``resolve``); it is built
from the GVL/DUT files, there is no other list of names. Index groups follow
TwinCAT: 0x4040 for VAR_GLOBAL, 0xF020 for ``AT %I*``, 0xF030 for ``AT %Q*``;
offsets are consecutive per group with natural alignment. ``ads_type`` is the
pyads ``ADST_*`` id (BOOL 33, REAL 4, UDINT 19, ...; structs/arrays of structs
65 = ADST_BIGTYPE, arrays of scalars their element's id). Every access takes
``plc.lock`` (an RLock also held for a whole ``cycle()``), so one
``write_bytes`` of ``stGateway`` is atomic with respect to the program.
Symbols without a memory image (AXIS_REF, FB instances) are not listed.
"""

from .errors import StCompileError, StError, StRuntimeError, SymbolError, UnsupportedConstruct
from .memory import SymbolInfo

__all__ = [
    "load_project",
    "Project",
    "Runtime",
    "SymbolInfo",
    "StError",
    "StCompileError",
    "StRuntimeError",
    "SymbolError",
    "UnsupportedConstruct",
]


def __getattr__(name: str):
    # The compiler pulls in blark (slow to import); load it only when asked for.
    if name in ("load_project", "Project"):
        from . import project

        return getattr(project, name)
    if name == "Runtime":
        from .runtime import Runtime

        return Runtime
    raise AttributeError(name)

"""Toolpath + gate (MAIN) in simulated time, with a scripted gateway writing ST_GatewayStatus
as raw bytes, exactly as the real gateway does over ADS.

The observations come from the simulated plant (axis commands), not from the gate's own
variables, and each check is also run against deliberately broken copies of FB_AnomalyGate
(made from the real file by text substitution) to show that it detects them. The gateway
writes by task time (every 100 ms), so the same checks also run with a jittering task
whose cycles overrun and skip ticks: the gate counts time with TON, not cycles.
"""

from __future__ import annotations

import shutil
import struct
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import pytest

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from plc_mock.st import load_project
from plc_mock.st.runtime import CycleTiming
from tools import REPO

TWINCAT_ST = REPO / "twincat_st"
GATE_FILE = Path("CDPR/POUs/FB_AnomalyGate.TcPOU")
RELEASE_LINE = "bMayProceed := bAtStop AND NOT bFault AND bVerdictSafe AND tonSafe.Q;"
MONITORING, FAULT = 2, 4
HEARTBEAT_LOST, STALE_VERDICT, MAX_HOLD = 10, 11, 13
WRITE_PERIOD_MS = 100                     # the gateway writes every 100 ms
MIN_SAFE_MS = 2000                         # GVL_Config.tMinSafeTime default
HEARTBEAT_TIMEOUT_MS = 300


@dataclass
class Run:
    """One MAIN run with a scripted gateway; records what the plant saw."""

    plc: object
    anomaly: Callable[[int], bool] = lambda t_ms: False
    gateway_alive: Callable[[int], bool] = lambda t_ms: True
    detector_stalled: Callable[[int], bool] = lambda t_ms: False
    heartbeat: int = 0
    evaluated_seq: int = 0
    last_write: tuple = (0, 0, False, False, 0, 0.0)
    move_starts_ms: list[int] = field(default_factory=list)
    unsafe_at_start: list[str] = field(default_factory=list)
    last_unsafe_ms: int = -10**9
    last_write_ms: int | None = None
    slack_ms: int = 10                    # the longest gap between two cycle starts

    def __post_init__(self) -> None:
        for i, axis in enumerate(self.plc.axes.values(), start=1):
            axis.position = self.plc.call_function("F_CableLength", 0.0, 0.0, 0.7, i)
        self.plc.set("GVL_IO.aiTorqueRaw", [1975, 1372, 1866, 1564])  # 0.72, 0.50, 0.68, 0.57 N·m
        self.plc.set("GVL_IO.bMachineEnable", True)   # the cell's enable chain grants it

    def step(self) -> None:
        plc = self.plc
        t = plc.now_ms
        period = t // WRITE_PERIOD_MS
        due = self.last_write_ms is None or period != self.last_write_ms // WRITE_PERIOD_MS
        if due and self.gateway_alive(t):
            self.last_write_ms = t
            self.heartbeat = self.heartbeat % 0xFFFFFFFF + 1
            if not self.detector_stalled(t):
                self.evaluated_seq = max(plc.get("GVL_CDPR.nSampleCount") - 1, 0)
            bad = self.anomaly(t)
            self.last_write = (self.heartbeat, self.evaluated_seq, bad, not bad, MONITORING, 0.5)
            plc.write_bytes("GVL_CDPR.stGateway", GATEWAY_STATUS_STRUCT.pack(*self.last_write))
        verdict_unsafe = self.last_write[2] or not self.last_write[3]
        if verdict_unsafe or not self.gateway_alive(t) or self.detector_stalled(t):
            self.last_unsafe_ms = t
        moving = [axis.moving for axis in plc.axes.values()]
        plc.cycle()
        started = [a.moving and not m for a, m in zip(plc.axes.values(), moving, strict=True)]
        if any(started):
            self.move_starts_ms.append(t)
            if t - self.last_unsafe_ms < MIN_SAFE_MS:
                self.unsafe_at_start.append(f"move at {t} ms, {t - self.last_unsafe_ms} ms after "
                                            "the last unsafe moment")

    def run_until_ms(self, end_ms: int) -> None:
        while self.plc.now_ms < end_ms:
            self.step()


def _anomaly_windows(t_ms: int) -> bool:
    # Gusts of 3 to 7 s, every 11 s: some fall on stops, some on moves.
    return (t_ms % 11_000) < 3_000 + (t_ms // 11_000 % 3) * 2_000


def _run(project, **script) -> Run:
    """A Run of MAIN; ``project`` may be a _Jittery one (then its timing's slack counts)."""
    run = Run(project.instantiate(), **script)
    timing = run.plc.timing
    run.slack_ms = run.plc.cycle_ms * (1 + (timing.max_skipped_ticks if timing.overrun_share
                                            else 0)) + timing.jitter_ms
    return run


@dataclass
class _Jittery:
    """A project whose runtimes start cycles late and overrun (skipping ticks)."""

    project: object
    timing: CycleTiming

    def instantiate(self, **kwargs):
        return self.project.instantiate(timing=self.timing, **kwargs)


# --- the checks (each takes a project so it can run on mutated sources) ------------------------
def check_never_starts_a_move_while_unsafe(project) -> None:
    run = _run(project, anomaly=_anomaly_windows)
    run.run_until_ms(120_000)
    assert len(run.move_starts_ms) >= 8, f"only {len(run.move_starts_ms)} moves in 120 s"
    assert not run.unsafe_at_start, run.unsafe_at_start[:3]


def check_resumes_after_the_hold_clears(project) -> None:
    # Anomaly from 0.5 s to 20 s while the platform rests on stop 1.
    run = _run(project, anomaly=lambda t: 500 <= t < 20_000)
    run.run_until_ms(30_000)
    assert run.move_starts_ms, "never moved on after the anomaly cleared"
    first = run.move_starts_ms[0]
    assert first >= 20_000 + MIN_SAFE_MS, f"moved at {first} ms, during the hold"
    # Verdict written every 100 ms: the safe one arrives <= 100 ms (and a cycle) after the
    # anomaly ends; the toolpath starts the move in a cycle after the release.
    late_ms = 20_000 + WRITE_PERIOD_MS + MIN_SAFE_MS + 2 * run.slack_ms
    assert first <= late_ms, f"resumed late, at {first} ms"


def check_heartbeat_loss_trips_within_the_timeout(project) -> None:
    run = _run(project, gateway_alive=lambda t: t < 10_000)
    run.run_until_ms(10_000 + 2_000)
    reasons = run.plc.get("GVL_CDPR.eGateReason")
    assert reasons == HEARTBEAT_LOST, f"eGateReason {reasons} 2 s after the gateway died"
    # Find when the gate tripped, after the last write (at or before 10 s).
    run2 = _run(project, gateway_alive=lambda t: t < 10_000)
    run2.run_until_ms(10_000)
    while run2.plc.get("GVL_CDPR.eGateReason") != HEARTBEAT_LOST:
        assert run2.plc.now_ms < 12_000, "no trip within 2 s"
        tripped_ms = run2.plc.now_ms          # the start of the cycle that tripped
        run2.step()
    elapsed = tripped_ms - run2.last_write_ms
    assert elapsed <= HEARTBEAT_TIMEOUT_MS + 2 * run2.slack_ms, f"tripped {elapsed} ms late"
    assert not run2.plc.get("GVL_CDPR.bMayProceed")


def check_stale_verdict_trips(project) -> None:
    run = _run(project, detector_stalled=lambda t: t >= 5_000)
    run.run_until_ms(5_000)
    while run.plc.get("GVL_CDPR.eGateReason") != STALE_VERDICT:
        assert run.plc.now_ms < 5_000 + 1_000, "a stalled detector was not detected within 1 s"
        run.step()
    assert not run.plc.get("GVL_CDPR.bMayProceed")
    assert not [t for t in run.move_starts_ms if t >= 5_000]


def check_fault_latches_and_resets(project) -> None:
    # The gateway is down from 3 s to 4 s, then healthy again.
    run = _run(project, gateway_alive=lambda t: not 3_000 <= t < 4_000)
    run.run_until_ms(15_000)
    plc = run.plc
    assert plc.get("GVL_CDPR.eGateReason") == HEARTBEAT_LOST, "fault did not latch"
    assert not [t for t in run.move_starts_ms if t >= 3_300], "moved while latched"
    plc.set("GVL_IO.bReset", True)
    run.step()
    plc.set("GVL_IO.bReset", False)
    run.run_until_ms(25_000)
    assert plc.get("GVL_CDPR.eGateReason") != HEARTBEAT_LOST, "reset did not clear the fault"
    later = [t for t in run.move_starts_ms if t >= 15_000]
    assert later and later[0] >= 15_000 + MIN_SAFE_MS, f"no resume, or too early: {later[:1]}"


CHECKS = [check_never_starts_a_move_while_unsafe, check_resumes_after_the_hold_clears,
          check_heartbeat_loss_trips_within_the_timeout, check_stale_verdict_trips,
          check_fault_latches_and_resets]


@pytest.mark.parametrize("check", CHECKS, ids=[c.__name__[6:] for c in CHECKS])
def test_behaviour(project, check):
    check(project)


JITTER = CycleTiming(jitter_ms=6, overrun_share=0.05, max_skipped_ticks=3, seed=11)


@pytest.mark.parametrize("check", CHECKS, ids=[c.__name__[6:] for c in CHECKS])
def test_behaviour_does_not_depend_on_exact_cycle_times(project, check):
    check(_Jittery(project, JITTER))


def _gate_after(project, writes: list[tuple], cycles_between: int = 10):
    """Run MAIN with the given stGateway writes, one every ``cycles_between`` cycles
    (an ``nEvaluatedSeq`` of None means: up to date)."""
    plc = project.instantiate()
    for heartbeat, seq, *rest in writes:
        if seq is None:
            seq = max(plc.get("GVL_CDPR.nSampleCount") - 1, 0)
        plc.write_bytes("GVL_CDPR.stGateway", GATEWAY_STATUS_STRUCT.pack(heartbeat, seq, *rest))
        plc.run_cycles(cycles_between)
    return plc


def test_heartbeat_wrap_is_not_a_loss(project):
    near_wrap = [0xFFFFFFFE, 0xFFFFFFFF, 1, 2, 3, 4, 5]
    plc = _gate_after(project, [(hb, None, False, True, MONITORING, 0.1) for hb in near_wrap])
    gate = plc.program("MAIN").fbGate
    assert not gate.bFault, f"fault {gate.eReason} across the heartbeat wrap"


def test_heartbeat_back_to_zero_is_a_loss(project):
    plc = _gate_after(project, [(1, None, False, True, MONITORING, 0.1),
                                (2, None, False, True, MONITORING, 0.1)] +
                      [(0, None, False, True, MONITORING, 0.1)] * 5)
    assert plc.get("GVL_CDPR.eGateReason") == HEARTBEAT_LOST


def test_unknown_detector_state_is_a_gateway_fault(project):
    plc = _gate_after(project, [(1, 0, False, True, 7, 0.1)], cycles_between=2)
    assert plc.get("GVL_CDPR.eGateReason") == 12          # GATEWAY_FAULT
    assert not plc.get("GVL_CDPR.bMayProceed")


def test_parameters_written_over_ads_cannot_disable_the_gate(project):
    """GVL_Config is writable over ADS: zero and huge values are clamped by the gate."""
    run = _run(project, anomaly=lambda t: 500 <= t < 5_000, gateway_alive=lambda t: t < 20_000)
    for name, value in (("tMinSafeTime", 0), ("tHeartbeatTimeout", 0xFFFFFFFF),
                        ("nMaxSeqLag", 0xFFFFFFFF), ("tMaxHold", 1)):
        run.plc.write_bytes(f"GVL_Config.{name}", struct.pack("<I", value))
    reasons = set()
    while run.plc.now_ms < 20_000:
        run.step()
        reasons.add(run.plc.get("GVL_CDPR.eGateReason"))
    assert not reasons & {HEARTBEAT_LOST, STALE_VERDICT, MAX_HOLD}, reasons
    first = min(t for t in run.move_starts_ms if t >= 5_000)
    # tMinSafeTime 0 is raised to its floor of 1 s (not the 2 s default, not 0).
    assert 5_000 + 1_000 <= first <= 5_000 + WRITE_PERIOD_MS + 1_000 + 2 * run.slack_ms, first
    # A 49-day heartbeat timeout is capped at 1 s: the dead gateway still trips.
    run.run_until_ms(20_000 + WRITE_PERIOD_MS + 1_000 + 2 * run.slack_ms)
    assert run.plc.get("GVL_CDPR.eGateReason") in (HEARTBEAT_LOST, STALE_VERDICT)
    assert not run.plc.get("GVL_CDPR.bMayProceed")


def test_axis_error_halts_every_axis_and_the_redo_waits_for_reset_and_gate(project):
    run = Run(project.instantiate())
    plc = run.plc
    toolpath = plc.program("MAIN").fbToolpath
    run.run_until_ms(4_000)
    assert run.move_starts_ms, "the platform never left stop 1"
    while not any(a.moving for a in plc.axes.values()):
        run.step()
    run.run_until_ms(plc.now_ms + 300)                   # well into the move
    plc.axes["GVL_IO.aAxis[2]"].inject_fault()
    run.run_until_ms(plc.now_ms + 3_000)
    assert toolpath.bError and toolpath.nErrorId != 0
    assert all(a.standstill for a in plc.axes.values()), "an axis kept moving after the error"
    assert not plc.get("GVL_CDPR.bAtStop"), "a halted platform is not at a stop"
    starts_before_reset = len(run.move_starts_ms)
    run.run_until_ms(plc.now_ms + 5_000)
    assert len(run.move_starts_ms) == starts_before_reset, "moved again without a reset"
    plc.set("GVL_IO.bReset", True)
    run.step()
    plc.set("GVL_IO.bReset", False)
    reset_ms = plc.now_ms
    run.run_until_ms(reset_ms + 6_000)
    redo = [t for t in run.move_starts_ms if t >= reset_ms]
    assert redo, "the interrupted move was never redone"
    assert redo[0] >= reset_ms + MIN_SAFE_MS - 10, "redo started before the gate released"
    assert not run.unsafe_at_start


# --- mutations: the same checks must catch a broken gate ------------------------------------
def _mutated(tmp_path: Path, old: str, new: str):
    root = tmp_path / "twincat_st"
    shutil.copytree(TWINCAT_ST, root)
    gate = root / GATE_FILE
    text = gate.read_text(encoding="utf-8")
    assert text.count(old) == 1, f"mutation target {old!r} not found once in {GATE_FILE}"
    gate.write_text(text.replace(old, new), encoding="utf-8")
    return load_project(root)


MUTANTS = {
    "always_proceeds": (RELEASE_LINE, "bMayProceed := TRUE;",
                        [check_never_starts_a_move_while_unsafe, check_stale_verdict_trips]),
    "never_proceeds": (RELEASE_LINE, "bMayProceed := FALSE;",
                       [check_resumes_after_the_hold_clears, check_fault_latches_and_resets]),
    "ignores_min_safe_time": ("AND tonSafe.Q;", ";",
                              [check_never_starts_a_move_while_unsafe,
                               check_resumes_after_the_hold_clears]),
    "heartbeat_never_lost": ("bHeartbeatLost := tonHeartbeat.Q;", "bHeartbeatLost := FALSE;",
                             [check_heartbeat_loss_trips_within_the_timeout,
                              check_fault_latches_and_resets]),
    "never_stale": ("bStale := bHeartbeatSeen AND", "bStale := FALSE AND",
                    [check_stale_verdict_trips]),
    "fault_does_not_latch": ("ELSIF rtReset.Q AND bHealthy THEN", "ELSIF TRUE THEN",
                             [check_fault_latches_and_resets]),
}


@pytest.mark.parametrize("mutant", list(MUTANTS))
def test_checks_detect_a_broken_gate(tmp_path, mutant):
    old, new, checks = MUTANTS[mutant]
    broken = _mutated(tmp_path, old, new)
    for check in checks:
        with pytest.raises(AssertionError):
            check(broken)

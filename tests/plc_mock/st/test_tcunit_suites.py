"""Every TcUnit test in twincat_st/**/Tests, run through the executor, reported one by one."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from plc_mock.st import load_project
from tools import REPO

TWINCAT_ST = REPO / "twincat_st"
# Collected from the sources themselves (TEST('...') calls); the session fixture reuses the
# in-process parse cache, so the project is parsed once.
_TESTS = load_project(TWINCAT_ST).tcunit_tests()


@pytest.fixture(scope="module")
def results(project):
    plc = project.instantiate(programs=["PRG_TEST"])
    return {(r.suite, r.name): r for r in plc.run_tcunit(max_cycles=10_000)}


def test_suites_exist_for_every_function_block():
    suites = {suite for suite, _ in _TESTS}
    assert {"FB_AnomalyGate_Test", "FB_TorqueSampler_Test", "FB_CdprToolpath_Test"} <= suites


@pytest.mark.parametrize(("suite", "name"), _TESTS, ids=[f"{s}.{n}" for s, n in _TESTS])
def test_tcunit(results, suite, name):
    result = results.get((suite, name))
    assert result is not None, f"{suite}.{name} never ran its TEST()"
    assert result.finished, f"{suite}.{name} did not call TEST_FINISHED()"
    assert result.assertions > 0, f"{suite}.{name} asserted nothing"
    assert not result.failures, "\n".join(result.failures)


# --- the gate suite must catch a broken gate ------------------------------------------------
GATE = Path("CDPR/POUs/FB_AnomalyGate.TcPOU")
PRG_TEST = Path("CDPR/Tests/PRG_TEST.TcPOU")
# mutant: (text in FB_AnomalyGate, its replacement, tests of FB_AnomalyGate_Test that must fail)
GATE_MUTANTS = {
    "no_heartbeat_check": (
        "bHeartbeatLost := tonHeartbeat.Q;", "bHeartbeatLost := FALSE;",
        {"HeartbeatThatStopsRisingTripsWithinTheTimeoutAndLatches",
         "ResetClearsAFaultOnlyWhenTheGatewayIsHealthy"}),
    "no_flag_byte_check": (
        "bFlagsValid := nAnomalyByte <= 1 AND nSafeByte <= 1;", "bFlagsValid := TRUE;",
        {"FlagByteOtherThanZeroOrOneIsAFault"}),
    "flags_read_as_bool": (
        "bSafeFlag := nSafeByte = 1;", "bSafeFlag := stGatewayStatus.bSafeToProceed;",
        {"FlagByteOtherThanZeroOrOneIsAFault"}),
    "no_restart_check": (
        "bHeartbeatBack := bHeartbeatSeen AND (", "bHeartbeatBack := FALSE AND (",
        {"GatewayRestartStartsTheSafeTimeAgain"}),
    "min_safe_time_unclamped": (
        "tMinSafeTimeUsed := LIMIT(T_MIN_SAFE_TIME_MIN, tMinSafeTime, T_MIN_SAFE_TIME_MAX);",
        "tMinSafeTimeUsed := tMinSafeTime;", {"ParametersOverAdsCannotDisableTheChecks"}),
    "timeout_and_lag_unclamped": (
        "nMaxSeqLagUsed := LIMIT(N_MAX_SEQ_LAG_MIN, nMaxSeqLag, N_MAX_SEQ_LAG_MAX);",
        "nMaxSeqLagUsed := nMaxSeqLag;", {"ParametersOverAdsCannotDisableTheChecks"}),
    "zero_max_hold_clamped": (
        "    tMaxHoldUsed := T#0S;", "    tMaxHoldUsed := T_MAX_HOLD_MIN;",
        {"ZeroMaxHoldMeansNoLimitAndStillHolds"}),
    "reset_by_level": (
        "ELSIF rtReset.Q AND bHealthy THEN", "ELSIF bReset AND bHealthy THEN",
        {"ResetButtonStuckTrueClearsNothing"}),
    "no_wrap_arithmetic": (
        "bCoversStop := nCoverage < 16#80000000;",
        "bCoversStop := stGatewayStatus.nEvaluatedSeq >= nArrivalSeq;",
        {"SequenceAndHeartbeatWrapAt2Pow32"}),
}


def _gate_suite_results(root: Path) -> dict[str, object]:
    plc = load_project(root).instantiate(programs=["PRG_TEST"])
    return {r.name: r for r in plc.run_tcunit(max_cycles=10_000)
            if r.suite == "FB_AnomalyGate_Test"}


@pytest.mark.parametrize("mutant", list(GATE_MUTANTS))
def test_gate_suite_fails_on_a_broken_gate(tmp_path, mutant):
    old, new, must_fail = GATE_MUTANTS[mutant]
    root = tmp_path / "twincat_st"
    shutil.copytree(TWINCAT_ST, root)
    gate = root / GATE
    text = gate.read_text(encoding="utf-8")
    assert text.count(old) == 1, f"mutation target {old!r} not found once in {GATE}"
    gate.write_text(text.replace(old, new), encoding="utf-8")
    # Only the gate's suite runs (the other suites do not use the gate).
    prg = root / PRG_TEST
    lines = [line for line in prg.read_text(encoding="utf-8").splitlines(keepends=True)
             if "fbTorqueSamplerTest" not in line and "fbCdprToolpathTest" not in line]
    prg.write_text("".join(lines), encoding="utf-8")
    results = _gate_suite_results(root)
    assert must_fail <= set(results), f"unknown tests {must_fail - set(results)}"
    still_passing = {name for name in must_fail if results[name].passed}
    assert not still_passing, f"{mutant}: these tests still pass: {sorted(still_passing)}"

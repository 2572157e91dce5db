"""Property test of FB_AnomalyGate through the real ST program (MAIN in the ST executor).

Hypothesis writes random ST_GatewayStatus byte patterns to ``GVL_CDPR.stGateway``,
mixed with well-formed gateway writes (heartbeat rising, fresh nEvaluatedSeq)
so that a "proceed" is reachable at all. An oracle that knows only the rules
of docs/PLC.md watches every 10 ms cycle: ``bMayProceed`` may be TRUE only
while the status last written is healthy (heartbeat seen and rising within
300 ms, state MONITORING or UPDATING, safe and not anomalous, lag at most 50
samples, flag bytes exactly 0 or 1) and has been so for the whole of
``tMinSafeTime`` (2 s), and never again after a latched fault (nobody presses reset):
the heartbeat lost, or, once a heartbeat was seen, a flag byte other than 0/1 or an
unknown detector state. The flag bytes 2 and 255 reach the ST as they are, since the
executor stores the bytes ADS writes.
"""

from __future__ import annotations

from pathlib import Path

import pytest
from hypothesis import HealthCheck, Phase, example, given, settings
from hypothesis import strategies as st

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from plc_mock.plc import start_cell
from plc_mock.st import load_project

TWINCAT_ST = Path(__file__).resolve().parents[2] / "twincat_st"
HEARTBEAT_TIMEOUT_MS = 300
MIN_SAFE_MS = 2000
MAX_SEQ_LAG = 50
CYCLE_MS = 10


@pytest.fixture(scope="module")
def project():
    return load_project(TWINCAT_ST)


healthy_write = st.fixed_dictionaries({
    "kind": st.just("healthy"),
    "lag": st.sampled_from([1, 1, 1, 2, 10, 50, 51, 80, 0, 2**32 - 3]),
    "anomaly": st.sampled_from([0, 0, 0, 1, 2, 255]),
    "safe": st.sampled_from([1, 1, 1, 0, 2, 255]),
    "state": st.sampled_from([2, 2, 3, 0, 1, 4, 5, -1, 7]),
    "heartbeat_step": st.sampled_from([1, 1, 1, 0, 2, 2**32 - 1]),
    "cycles": st.integers(1, 40),
})
raw_write = st.fixed_dictionaries({
    "kind": st.just("raw"), "data": st.binary(min_size=16, max_size=16),
    "cycles": st.integers(1, 40)})
silence = st.fixed_dictionaries({"kind": st.just("silence"), "cycles": st.integers(1, 60)})
steady = st.fixed_dictionaries({"kind": st.just("steady"), "cycles": st.integers(100, 320)})
scripts = st.lists(st.one_of(steady, healthy_write, raw_write, silence), min_size=1, max_size=8)


def _healthy(status: tuple, sample_count: int) -> bool:
    heartbeat, seq, anomaly, safe, state, _ = status
    lag = (sample_count - seq) % 2**32
    return heartbeat != 0 and anomaly == 0 and safe == 1 and state in (2, 3) and \
        lag <= MAX_SEQ_LAG


def _malformed(status: tuple) -> bool:
    """Flag bytes other than 0/1, or a detector state outside E_DetectorState: a fault."""
    _, _, anomaly, safe, state, _ = status
    return anomaly > 1 or safe > 1 or state not in (0, 1, 2, 3)


@settings(max_examples=25, deadline=None, phases=[Phase.explicit, Phase.generate, Phase.shrink],
          suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(script=scripts)
# found by this test in CI: a heartbeat of 0 (then backwards) after one was seen used to
# count towards tMinSafeTime while the heartbeat timeout ran
@example(script=[
    {"kind": "healthy", "lag": 1, "anomaly": 0, "safe": 1, "state": 2, "heartbeat_step": 1,
     "cycles": 2},
    {"kind": "healthy", "lag": 1, "anomaly": 0, "safe": 1, "state": 2,
     "heartbeat_step": 2**32 - 1, "cycles": 27},
    {"kind": "steady", "cycles": 174},
])
# released, then flag bytes of 2 and 255 from a gateway that is otherwise healthy
@example(script=[
    {"kind": "steady", "cycles": 250},
    {"kind": "healthy", "lag": 1, "anomaly": 0, "safe": 2, "state": 2, "heartbeat_step": 1,
     "cycles": 40},
    {"kind": "healthy", "lag": 1, "anomaly": 255, "safe": 1, "state": 2, "heartbeat_step": 1,
     "cycles": 40},
])
def test_may_proceed_only_on_fresh_healthy_evidence(project, script) -> None:
    plc = project.instantiate(programs=["MAIN"])
    start_cell(plc)
    plc.set("GVL_IO.bHoldAtStop", True)
    plc.set("GVL_IO.aiTorqueRaw", [1975, 1372, 1866, 1564])  # 0.72, 0.50, 0.68, 0.57 N·m
    heartbeat = 0
    written = (0, 0, 0, 0, 0, 0.0)
    last_rise_ms: int | None = None  # when the heartbeat last stepped forward
    unhealthy_ms = 0  # last cycle the written status (or its freshness) was not healthy
    latched = False
    heartbeat_seen = False
    proceeded = 0

    def write(data: bytes) -> None:
        nonlocal written, last_rise_ms
        new = GATEWAY_STATUS_STRUCT.unpack(data)
        step = (new[0] - written[0]) % 2**32
        if new[0] != 0 and 0 < step < 2**31:
            last_rise_ms = plc.now_ms
        written = new
        plc.write_bytes("GVL_CDPR.stGateway", data)

    for step in script:
        for cycle in range(step["cycles"]):
            kind = step["kind"]
            count = plc.get("GVL_CDPR.nSampleCount")
            if kind == "steady" and cycle % 10 == 0:
                heartbeat = heartbeat % 0xFFFFFFFF + 1
                write(GATEWAY_STATUS_STRUCT.pack(heartbeat, max(count - 1, 0), 0, 1, 2, 0.5))
            elif kind == "healthy" and cycle % 10 == 0:
                heartbeat = (heartbeat + step["heartbeat_step"]) % 2**32
                seq = (count + 1 - step["lag"]) % 2**32  # lag as the gate will see it
                write(GATEWAY_STATUS_STRUCT.pack(heartbeat, seq, step["anomaly"], step["safe"],
                                                 step["state"], 0.5))
            elif kind == "raw" and cycle == 0:
                write(step["data"])
                heartbeat = written[0]
            plc.cycle()
            heartbeat_seen = heartbeat_seen or written[0] != 0
            if heartbeat_seen and _malformed(written):
                latched = True
            now = plc.now_ms
            count = plc.get("GVL_CDPR.nSampleCount")
            # The gate sees a write one cycle after it lands: one cycle of tolerance.
            rising = (last_rise_ms is not None
                      and now - last_rise_ms <= HEARTBEAT_TIMEOUT_MS + CYCLE_MS)
            lost_after_ms = HEARTBEAT_TIMEOUT_MS + 2 * CYCLE_MS
            if last_rise_ms is not None and now - last_rise_ms > lost_after_ms:
                latched = True
            if not (_healthy(written, count) and rising):
                unhealthy_ms = now
            if plc.get("GVL_CDPR.bMayProceed"):
                proceeded += 1
                context = f"at {now} ms: written={written} count={count} script={script}"
                assert not latched, "proceeds after a latched fault " + context
                assert _healthy(written, count), "proceeds on an unhealthy status " + context
                assert rising, "proceeds without a rising heartbeat " + context
                assert now - unhealthy_ms >= MIN_SAFE_MS - CYCLE_MS, \
                    f"proceeds {now - unhealthy_ms} ms after an unhealthy moment " + context


def test_the_oracle_is_not_vacuous(project) -> None:
    """A steady healthy gateway does get bMayProceed (so the property above can fail)."""
    plc = project.instantiate(programs=["MAIN"])
    start_cell(plc)
    plc.set("GVL_IO.bHoldAtStop", True)
    heartbeat = 0
    for cycle in range(300):
        if cycle % 10 == 0:
            heartbeat += 1
            count = plc.get("GVL_CDPR.nSampleCount")
            plc.write_bytes("GVL_CDPR.stGateway",
                            GATEWAY_STATUS_STRUCT.pack(heartbeat, max(count - 1, 0), 0, 1, 2, 0.5))
        plc.cycle()
    assert plc.get("GVL_CDPR.bMayProceed")

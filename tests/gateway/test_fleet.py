"""A fleet: four mock PLCs (``--no-program``) and ONE ``cdpr-gateway run`` over all four.

For 20 s of PLC time at 1x, every robot's samples must be judged (the
gateway's ``cdpr_samples_processed_total`` keeps pace with the PLC's own
``nSampleCount``), none lost (``cdpr_samples_lost_total`` stays 0), and
every robot's verdict must reach its own PLC: an independent pyads client
(its own connections; the status bytes taken apart with the layout's raw struct)
sees each ``stGateway`` heartbeat rise about ten times a second, a fresh
``nEvaluatedSeq`` and a MONITORING verdict. On SIGTERM every PLC gets a
last not-safe verdict.

Addresses 127.0.0.195..199 belong to this file (gateway 195, mocks 196..199);
the fleet harness is ``tools/fleet.py`` (``benchmarks/bench_fleet.py`` measures
the same fleet at 1..30 robots).
"""

from __future__ import annotations

import re
import time

import pyads
import pytest

from tools.fleet import Fleet
from tools.plc_watcher import read_gateway_status
from tools.recordings import simulate

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

GATEWAY_IP = "127.0.0.195"
MOCK_IPS = ("127.0.0.196", "127.0.0.197", "127.0.0.198", "127.0.0.199")
RUN_SAMPLES = 2000  # 20 s at 100 samples/s
OFFLINE, MONITORING = 0, 2
MAX_SEQ_LAG = 50  # FB_AnomalyGate.nMaxSeqLag: an older verdict trips the gate


def _look(plc: pyads.Connection) -> tuple[int, tuple]:
    """(nSampleCount, ST_GatewayStatus fields), the verdict read first."""
    status = read_gateway_status(plc)
    count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
    return count, status


@pytest.fixture(scope="module")
def fleet_run(tmp_path_factory):
    folder = tmp_path_factory.mktemp("fleet")
    # One calm recording (simulated once) replayed by every mock: a mock given --scenario
    # would spend seconds of CPU importing the simulator's scipy, four at once.
    recording = simulate(folder / "calm.csv", "calm", 0.1, 1)
    fleet = Fleet(MOCK_IPS, folder, GATEWAY_IP, folder / "models", recording=recording,
                  calibration_s=4.0)
    plcs = []
    with fleet:
        for ip in MOCK_IPS:
            plc = pyads.Connection(f"{ip}.1.1", 851, ip)
            plc.open()
            plcs.append(plc)
        try:
            fleet.wait_until(fleet.all_monitoring, timeout_s=60, what="every robot MONITORING")
            first = [_look(plc) for plc in plcs]
            before = fleet.scrape()
            deadline = time.monotonic() + 40
            last = first
            while time.monotonic() < deadline:  # until every PLC ran 20 s more
                last = [_look(plc) for plc in plcs]
                if all(c - c0 >= RUN_SAMPLES for (c, _), (c0, _) in zip(last, first, strict=True)):
                    break
                time.sleep(0.1)
            after = fleet.scrape()
            final = [_look(plc) for plc in plcs]
            exit_code = fleet.stop_gateway()
            shutdown = [_look(plc) for plc in plcs]
        finally:
            for plc in plcs:
                plc.close()
    return {"fleet": fleet, "first": first, "last": last, "final": final, "before": before,
            "after": after, "exit_code": exit_code, "shutdown": shutdown, "log": fleet.log()}


def test_every_robots_samples_are_judged_and_none_lost(fleet_run):
    fleet = fleet_run["fleet"]
    before, after, log = fleet_run["before"], fleet_run["after"], fleet_run["log"]
    for i, robot in enumerate(fleet.robots):
        produced = fleet_run["last"][i][0] - fleet_run["first"][i][0]
        assert produced >= RUN_SAMPLES, f"{robot}: the PLC ran only {produced} samples"
        processed = (after.counter("cdpr_samples_processed", robot)
                     - before.counter("cdpr_samples_processed", robot))
        # Scrapes and PLC reads are not simultaneous: allow a second's worth either way.
        assert abs(processed - produced) <= 100, (robot, processed, produced, log[-3000:])
        assert after.counter("cdpr_samples_lost", robot) == 0, (robot, log[-3000:])
    assert "event=gap" not in log


def test_every_robots_verdict_reaches_its_own_plc(fleet_run):
    fleet = fleet_run["fleet"]
    for i, robot in enumerate(fleet.robots):
        count0, (hb0, *_) = fleet_run["first"][i]
        count, (hb, seq, anomaly, safe, state, _) = fleet_run["final"][i]
        seconds = (count - count0) / 100
        # every 100 ms, plus at once on changes: at least 8 writes a second on each PLC
        assert hb - hb0 >= 8 * seconds, (robot, hb0, hb, seconds)
        assert state == MONITORING and safe == 1 and anomaly == 0, (robot, state, safe)
        assert 0 <= count - 1 - seq <= MAX_SEQ_LAG, (robot, count, seq)


def test_the_robots_poll_on_phases_spread_over_one_poll_interval(fleet_run):
    robots = fleet_run["fleet"].robots
    phases = {}
    for line in fleet_run["log"].splitlines():
        if match := re.search(r"event=robot_start robot=(\S+) .*poll_s=(\S+) poll_phase_s=(\S+)",
                              line):
            phases[match[1]] = (float(match[2]), float(match[3]))
    assert sorted(phases) == sorted(robots), fleet_run["log"][-3000:]
    for i, robot in enumerate(robots):
        poll_s, phase_s = phases[robot]
        assert phase_s == pytest.approx(i / len(robots) * poll_s), (robot, phases)


def test_sigterm_leaves_every_plc_not_safe(fleet_run):
    assert fleet_run["exit_code"] == 0, fleet_run["log"][-3000:]
    for i, robot in enumerate(fleet_run["fleet"].robots):
        _, (hb, _, _, safe, state, _) = fleet_run["shutdown"][i]
        assert safe == 0 and state == OFFLINE, (robot, safe, state)
        assert hb > fleet_run["final"][i][1][0]

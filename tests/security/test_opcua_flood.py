"""A flood of sessions, subscriptions and idle sockets stays bounded, and the 100 Hz
publish path keeps going.

The flood comes from another process (``tools/opcua_flood.py``) with a
trusted certificate and a valid viewer login, the strongest flood an insider
could send; meanwhile this process publishes a rising heartbeat every 10 ms,
as the runtime's write path does (at ten times its rate). The bounds are
deliberately loose (timings are not pass/fail material on a shared 2-core
machine); the measured figures are in docs/RELIABILITY.md.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import sys
import time

import numpy as np
import pytest

from gateway.opcua.server import node_id_string
from gateway.status import DetectorState, RobotStatus
from tools import REPO
from tools.opcua_pki import VIEWER_PASSWORD, Production, connected, detector_node, namespace

pytestmark = [pytest.mark.slow, pytest.mark.asyncio(loop_scope="module"), pytest.mark.timeout(90)]

FLOOD_SCRIPT = REPO / "tools" / "opcua_flood.py"
PERIOD_S = 0.01
HOLD_S = 3.0


@dataclasses.dataclass
class PublishLoop:
    heartbeat: int = 0
    durations_s: list[float] = dataclasses.field(default_factory=list)
    gaps_s: list[float] = dataclasses.field(default_factory=list)

    async def run(self, production: Production, stop: asyncio.Event) -> None:
        status = RobotStatus(state=DetectorState.MONITORING, stop_id=1)
        last = time.monotonic()
        while not stop.is_set():
            self.heartbeat += 1
            started = time.monotonic()
            await production.server.publish(
                "cdpr1", dataclasses.replace(status, heartbeat=self.heartbeat))
            done = time.monotonic()
            self.durations_s.append(done - started)
            self.gaps_s.append(started - last)
            last = started
            await asyncio.sleep(max(0.0, PERIOD_S - (done - started)))


async def test_flood_is_bounded_and_publishing_goes_on(production: Production) -> None:
    limits = production.config.opcua
    namespace_index = production.server.namespace_index
    args = {
        "endpoint": production.endpoint,
        "certificate": str(production.trusted.certificate),
        "private_key": str(production.trusted.private_key),
        "application_uri": production.trusted.application_uri,
        "server_certificate": str(limits.certificate),
        "user": "hmi", "password": VIEWER_PASSWORD,
        "sessions": limits.max_sessions + 2,
        "subscriptions_per_session": 3,
        "idle_sockets": 20,
        "hold_s": HOLD_S,
        "heartbeat_node": f"ns={namespace_index};s={node_id_string('cdpr1', 'Heartbeat')}",
    }
    baseline, flooded = PublishLoop(), PublishLoop()
    stop = asyncio.Event()
    baseline_task = asyncio.create_task(baseline.run(production, stop))
    await asyncio.sleep(1.0)
    stop.set()
    await baseline_task

    stop = asyncio.Event()
    flooded.heartbeat = baseline.heartbeat
    publisher = asyncio.create_task(flooded.run(production, stop))
    flood = await asyncio.create_subprocess_exec(
        sys.executable, str(FLOOD_SCRIPT), json.dumps(args),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE)
    out, err = await asyncio.wait_for(flood.communicate(), 60)
    stop.set()
    await publisher
    assert flood.returncode == 0, err.decode()
    result = json.loads(out.decode().strip().splitlines()[-1])

    # Bounded: sessions and subscriptions stop at the configured limits.
    assert result["sessions_ok"] <= limits.max_sessions
    assert len(result["session_errors"]) >= args["sessions"] - limits.max_sessions
    assert result["subscriptions_ok"] <= limits.max_subscriptions
    assert result["subscriptions_refused"] >= 1
    assert result["idle_accepted"] == 0, "a socket beyond max_sessions was served"
    # Publishing went on: every publish completed, none stalled for long, and the
    # flood's own subscribers saw the heartbeat keep rising while it held.
    seen = [values for values in result["heartbeats_during_hold"] if values]
    assert seen, "no subscription saw a heartbeat while the flood held"
    for values in seen:
        assert all(b > a for a, b in zip(values, values[1:], strict=False)), values[:20]
    assert max(max(values) for values in seen) > flooded.heartbeat - 2 / PERIOD_S
    assert max(flooded.durations_s) < 1.0
    assert max(flooded.gaps_s) < 1.0
    assert len(flooded.durations_s) >= 0.3 * HOLD_S / PERIOD_S
    # Once the flood is gone, an HMI gets in again and sees the newest heartbeat.
    async with connected(production.endpoint, identity=production.trusted, user="hmi",
                         password=VIEWER_PASSWORD) as client:
        idx = await namespace(client)
        assert await detector_node(client, idx, "Heartbeat").read_value() == flooded.heartbeat
    print(f"\nflood: sessions_ok={result['sessions_ok']} refused={len(result['session_errors'])}"
          f" subs_ok={result['subscriptions_ok']} refused={result['subscriptions_refused']}"
          f" idle_refused={result['idle_refused']} setup_s={result['flood_setup_s']:.2f}"
          f"\npublish baseline: median={np.median(baseline.durations_s) * 1e3:.2f} ms"
          f" max={max(baseline.durations_s) * 1e3:.1f} ms; gap p99="
          f"{np.percentile(baseline.gaps_s, 99) * 1e3:.1f} ms"
          f"\npublish flooded: median={np.median(flooded.durations_s) * 1e3:.2f} ms"
          f" max={max(flooded.durations_s) * 1e3:.1f} ms; gap p99="
          f"{np.percentile(flooded.gaps_s, 99) * 1e3:.1f} ms max={max(flooded.gaps_s) * 1e3:.0f} ms"
          f" n={len(flooded.durations_s)} notifications={sum(map(len, seen))}")

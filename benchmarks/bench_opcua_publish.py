"""OPC-UA flag server: cost of one ``FlagServer.publish`` and of a login.

The server runs in this process's asyncio loop, as in the gateway, on a
loopback endpoint with the demo security (None, anonymous, read-only).
Variants, each timed per call with ``time.perf_counter``:

- ``publish_idle``: one robot's ten variables written, nobody subscribed;
- ``publish_subscribed``: the same while a real asyncua client in another
  process holds a subscription on all ten variables at a 20 ms publishing
  interval (the server then also encodes and sends notifications);

Besides the wall time of each call, the CPU time of this whole process
(``time.process_time``, so including asyncua's subscription and socket work
between calls) is divided by the number of publishes.
- ``verify_password``: one PBKDF2-SHA256 check at the default 100 000
  iterations, which a username login costs (in a worker thread);
- ``server_start``: ``FlagServer.start()`` (asyncua loads its standard
  address space).

``python -m benchmarks opcua_publish``.
"""

from __future__ import annotations

import asyncio
import statistics
import subprocess
import sys
import time

from asyncua import Client, ua

from gateway.config import OpcUaConfig
from gateway.opcua.passwords import hash_password, verify_password
from gateway.opcua.server import VARIABLES, FlagServer, node_id_string
from gateway.status import DetectorState, RobotStatus
from tools.addresses import free_port

CALLS_PER_RUN = 2000
RUNS = 5
LOGIN_CALLS = 20


def _status(i: int) -> RobotStatus:
    return RobotStatus(
        anomaly=False,
        safe_to_proceed=True,
        relative_distance=0.5 + (i % 100) / 1000,
        state=DetectorState.MONITORING,
        heartbeat=i + 1,
        samples_processed=10 * i,
        stop_id=1,
        motor_contribution=(0.25, 0.25, 0.25, 0.25),
    )


async def _time_publishes(server: FlagServer) -> dict:
    per_call_us: list[float] = []
    run_means_us: list[float] = []
    cpu_per_call_us: list[float] = []
    for _ in range(RUNS):
        run: list[float] = []
        cpu_started = time.process_time()
        for i in range(CALLS_PER_RUN):
            status = _status(i)
            started = time.perf_counter()
            await server.publish("cdpr1", status)
            run.append((time.perf_counter() - started) * 1e6)
            await asyncio.sleep(0.001)  # the gateway publishes between samples, not back to back
        cpu_per_call_us.append((time.process_time() - cpu_started) / CALLS_PER_RUN * 1e6)
        per_call_us += run
        run_means_us.append(statistics.fmean(run))
    per_call_us.sort()
    return {
        "median_of_run_means_us": round(statistics.median(run_means_us), 1),
        "p50_us": round(per_call_us[len(per_call_us) // 2], 1),
        "p99_us": round(per_call_us[int(len(per_call_us) * 0.99)], 1),
        "process_cpu_per_publish_us": round(statistics.median(cpu_per_call_us), 1),
        "calls": len(per_call_us),
    }


async def _subscriber(endpoint: str) -> None:
    """Child process: subscribe to every variable, print READY, count until stdin closes."""
    changes = 0

    class Handler:
        def datachange_notification(self, node, value, data) -> None:
            nonlocal changes
            changes += 1

    async with Client(endpoint) as client:
        idx = await client.get_namespace_index("urn:cdpr-gateway")
        subscription = await client.create_subscription(20, Handler())
        nodes = [client.get_node(ua.NodeId(node_id_string("cdpr1", n), idx)) for n in VARIABLES]
        await subscription.subscribe_data_change(nodes)
        print("READY", flush=True)
        await asyncio.get_running_loop().run_in_executor(None, sys.stdin.read)
        print(changes, flush=True)


async def _run() -> dict:
    config = OpcUaConfig(
        endpoint=f"opc.tcp://127.0.0.1:{free_port()}/cdpr-gateway",
        allow_insecure_read=True,
        security_policies=(),
    )
    starts_s = []
    for _ in range(3):
        server = FlagServer(config, ["cdpr1"])
        started = time.perf_counter()
        await server.start()
        starts_s.append(time.perf_counter() - started)
        await server.stop()

    async with FlagServer(config, ["cdpr1"]) as server:
        idle = await _time_publishes(server)
        endpoint = config.endpoint
        child = subprocess.Popen(
            [sys.executable, "-m", "benchmarks.bench_opcua_publish", "--subscribe", endpoint],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        try:
            loop = asyncio.get_running_loop()
            ready = await asyncio.wait_for(loop.run_in_executor(None, child.stdout.readline), 30)
            if ready.strip() != "READY":
                raise RuntimeError(f"subscriber did not start: {ready!r}")
            subscribed = await _time_publishes(server)
            await asyncio.sleep(0.2)  # last notifications out
            child.stdin.close()
            received = await asyncio.wait_for(loop.run_in_executor(None, child.stdout.readline), 30)
            subscribed["notifications_received"] = int(received)
        finally:
            child.kill()
            child.wait()

    password_hash = hash_password("benchmark")
    login_ms = []
    for _ in range(LOGIN_CALLS):
        started = time.perf_counter()
        verify_password("benchmark", password_hash)
        login_ms.append((time.perf_counter() - started) * 1e3)

    return {
        "publish_idle": idle,
        "publish_subscribed": subscribed,
        "verify_password_ms_median": round(statistics.median(login_ms), 1),
        "server_start_s_median": round(statistics.median(starts_s), 2),
        "variables_per_publish": len(VARIABLES),
    }


def run() -> dict:
    return asyncio.run(_run())


def _row(variant: dict) -> str:
    keys = ("median_of_run_means_us", "p50_us", "p99_us", "process_cpu_per_publish_us")
    return " | ".join(str(variant[key]) for key in keys)


def markdown(result: dict) -> str:
    idle, sub = result["publish_idle"], result["publish_subscribed"]
    return f"""## OPC-UA flag server (`bench_opcua_publish`)

One `FlagServer.publish()` writes one robot's {result["variables_per_publish"]} variables
straight into asyncua's address space (no client round trip). Per call, {idle["calls"]}
calls per variant ({RUNS} runs of {CALLS_PER_RUN}); "mean" is the median of the run means.
Machine: {result.get("machine", "?")}, {result.get("measured_on", "?")}.

| variant | call mean µs | call p50 µs | call p99 µs | process CPU per publish µs |
| --- | ---: | ---: | ---: | ---: |
| nobody subscribed | {_row(idle)} |
| a client (other process) subscribed to all variables, 20 ms | {_row(sub)} |

Each publish changes Heartbeat, SamplesProcessed and RelativeDistance (only
changed variables are written). "Process CPU" includes the 1 ms idle sleep's
loop overhead and, when subscribed, asyncua encoding and sending the
notifications ({sub.get("notifications_received", "?")} received). Publishing at the
write-back rate (every 100 ms) costs a tenth of publishing every 10 ms sample.
A username login costs one PBKDF2 check, {result["verify_password_ms_median"]} ms
(median) inside the event loop; only clients with a trusted certificate get that far.
`FlagServer.start()` takes {result["server_start_s_median"]} s (median of 3; asyncua
loads its standard address space); `stop()` about 1 s (asyncua's clock task).

Reproduce: `python -m benchmarks opcua_publish`.
"""


if __name__ == "__main__":
    if sys.argv[1:2] == ["--subscribe"]:
        asyncio.run(_subscriber(sys.argv[2]))
    else:
        import json

        print(json.dumps(run(), indent=2))

"""OPC-UA abuse: what a too-large Read or Browse and a 0.001 ms subscription cost the loop.

The same three requests, from an asyncua client in another process, against
two servers in this process's asyncio loop (as the gateway runs it), both on
loopback with SecurityPolicy None and anonymous access:

- ``asyncua``: a stock ``asyncua.Server`` with our ten variables (what the
  flag server was without its limits);
- ``flag_server``: :class:`gateway.opcua.server.FlagServer` (demo security,
  shipped limits).

Requests: a Read of 50 000 nodes, a Browse of 20 000, and a subscription
asking for a 0.001 ms publishing interval with one monitored item, held 5 s.
Measured: the longest stall of this loop (a 5 ms sleeper's overshoot) during
each request, the status the client got, the revised interval, and this
process's CPU share while the subscription is held.

``python -m benchmarks opcua_abuse``.
"""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import time

from asyncua import Server, ua

from gateway.config import OpcUaConfig
from gateway.opcua.server import FlagServer
from tools.addresses import free_port

HOLD_S = 5.0
TICK_S = 0.005

_ATTACK = r"""
import asyncio, json, sys, time
from asyncua import Client, ua

async def main(url, hold_s):
    # A fresh connection for each request: a stock server may drop the one it choked on.
    out = {}
    nodes = [ua.NodeId(ua.ObjectIds.Server_ServerStatus_CurrentTime)] * 50_000
    for name, call in (
        ("read", lambda c: c.uaclient.read_attributes(nodes, ua.AttributeIds.Value)),
        ("browse", lambda c: c.uaclient.browse(browse_params())),
    ):
        async with Client(url, timeout=60) as client:
            print(f"start {name}", flush=True); sys.stdin.readline()
            started = time.perf_counter()
            try:
                await call(client); status = "Good"
            except Exception as error:  # a status code, or a failure to answer at all
                status = type(error).__name__
            out[name] = {"status": status, "client_s": time.perf_counter() - started}
            print(f"done {name}", flush=True); sys.stdin.readline()
    params = ua.CreateSubscriptionParameters(RequestedPublishingInterval=0.001,
        RequestedLifetimeCount=10000, RequestedMaxKeepAliveCount=1000, PublishingEnabled=True)
    async with Client(url, timeout=60) as client:
        print("start subscription", flush=True); sys.stdin.readline()
        result = await client.uaclient.create_subscription(params, lambda _r: None)
        out["revised_ms"] = result.RevisedPublishingInterval
        await asyncio.sleep(hold_s)
        await client.uaclient.delete_subscriptions([result.SubscriptionId])
        print("done subscription", flush=True); sys.stdin.readline()
    print(json.dumps(out), flush=True)

def browse_params():
    params = ua.BrowseParameters()
    description = ua.BrowseDescription()
    description.NodeId = ua.NodeId(ua.ObjectIds.ObjectsFolder)
    params.NodesToBrowse = [description] * 20_000
    return params

asyncio.run(main(sys.argv[1], float(sys.argv[2])))
"""


class _Stalls:
    """The longest overshoot of a TICK_S sleep in this loop since :meth:`reset`."""

    def __init__(self) -> None:
        self.worst = 0.0

    def reset(self) -> None:
        self.worst = 0.0

    async def run(self) -> None:
        while True:
            started = time.perf_counter()
            await asyncio.sleep(TICK_S)
            self.worst = max(self.worst, time.perf_counter() - started - TICK_S)


async def _stock_server(url: str) -> Server:
    server = Server()
    await server.init()
    server.set_endpoint(url)
    server.set_security_policy([ua.SecurityPolicyType.NoSecurity])
    await server.start()
    return server


async def _attack(url: str, stalls: _Stalls) -> dict:
    process = await asyncio.create_subprocess_exec(
        sys.executable, "-c", _ATTACK, url, str(HOLD_S), stdin=subprocess.PIPE,
        stdout=subprocess.PIPE)
    measured: dict = {}
    cpu_started = wall_started = 0.0
    while True:
        line = (await process.stdout.readline()).decode().strip()
        if line.startswith("{"):
            measured |= json.loads(line)
            break
        what, name = line.split(" ", 1)
        if what == "start":
            stalls.reset()
            cpu_started, wall_started = time.process_time(), time.perf_counter()
        else:
            measured[f"{name}_stall_s"] = stalls.worst
            if name == "subscription":
                measured["subscription_cpu_pct"] = 100 * (time.process_time() - cpu_started) / (
                    time.perf_counter() - wall_started)
        process.stdin.write(b"\n")
        await process.stdin.drain()
    await process.wait()
    return measured


async def _measure() -> dict:
    stalls = _Stalls()
    ticker = asyncio.create_task(stalls.run())
    results = {}
    try:
        url = f"opc.tcp://127.0.0.1:{free_port()}/stock"
        stock = await _stock_server(url)
        try:
            results["asyncua"] = await _attack(url, stalls)
        finally:
            await stock.stop()
        config = OpcUaConfig(endpoint=f"opc.tcp://127.0.0.1:{free_port()}/cdpr-gateway",
                             allow_insecure_read=True, security_policies=())
        async with FlagServer(config, ["cdpr1"]):
            results["flag_server"] = await _attack(config.endpoint, stalls)
    finally:
        ticker.cancel()
    return results


def run() -> dict:
    return asyncio.run(_measure())


def markdown(result: dict) -> str:
    rows = ["| server | Read 50 000: status, loop stall | Browse 20 000: status, loop stall "
            "| 0.001 ms subscription: revised, server CPU |", "| --- | --- | --- | --- |"]
    for name in ("asyncua", "flag_server"):
        r = result[name]
        rows.append(
            f"| {name} | {r['read']['status']}, {r['read_stall_s'] * 1e3:.0f} ms "
            f"| {r['browse']['status']}, {r['browse_stall_s'] * 1e3:.0f} ms "
            f"| {r['revised_ms']:g} ms, {r['subscription_cpu_pct']:.0f} % |")
    return ("### OPC-UA abuse (`python -m benchmarks opcua_abuse`)\n\n"
            "Longest stall of the server's event loop while it handles each request from "
            "another process, and the server process's CPU share while a subscription that "
            f"asked for 0.001 ms is held {HOLD_S:g} s (docs/OPCUA.md, Limits).\n\n"
            + "\n".join(rows) + f"\n\n{result.get('machine', '')}\n")

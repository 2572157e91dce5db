"""FlagServerProcess: the flag server in a child process, seen by real asyncua clients.

Real child processes (``python -m gateway.opcua.process``), real OPC-UA on
loopback (127.0.0.80..89), real signals: statuses arrive in write order, the
child says "not safe" by itself when the gateway's statuses stop, a killed
child is restarted with the newest status, a Recalibrate is relayed to the
gateway with the caller and the answer, and the child exits when its gateway
is killed.
"""

from __future__ import annotations

import asyncio
import dataclasses
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio
from asyncua import Client, ua

from gateway.config import OpcUaConfig, load_config
from gateway.errors import FlagServerError, RecalibrationRefused
from gateway.opcua.process import FlagServerProcess
from gateway.opcua.server import node_id_string
from gateway.status import DetectorState, RobotStatus
from tools import addresses
from tools.addresses import free_port
from tools.opcua_pki import (
    OPERATOR_PASSWORD,
    connected,
    make_client_identity,
    production_config_file,
)
from tools.waiting import wait_until, wait_until_async

pytestmark = [pytest.mark.slow, pytest.mark.timeout(180)]

_ADDRESSES = addresses.cycle(80, 89)
STALE_S = 0.6
SAFE = RobotStatus(state=DetectorState.MONITORING, safe_to_proceed=True, stop_id=1,
                   relative_distance=0.4)


def insecure_config() -> OpcUaConfig:
    ip = next(_ADDRESSES)
    return OpcUaConfig(endpoint=f"opc.tcp://{ip}:{free_port(ip)}/cdpr-gateway",
                       allow_insecure_read=True, security_policies=[])


async def read_flags(endpoint: str) -> dict[str, object]:
    async with Client(endpoint, timeout=5) as client:
        idx = await client.get_namespace_index("urn:cdpr-gateway")
        names = ("Heartbeat", "SafeToProceed", "State")
        values = await client.read_values(
            [client.get_node(ua.NodeId(node_id_string("cdpr1", n), idx)) for n in names])
        return dict(zip(names, values, strict=True))


@pytest_asyncio.fixture
async def server() -> AsyncIterator[FlagServerProcess]:
    restarts: list[float] = []
    flags = FlagServerProcess(insecure_config(), ["cdpr1"], stale_after_s={"cdpr1": STALE_S},
                              on_restart=lambda: restarts.append(time.monotonic()))
    flags.restart_times = restarts  # type: ignore[attr-defined]
    await flags.start()
    yield flags
    await flags.stop()


async def publish_for(flags: FlagServerProcess, status: RobotStatus, seconds: float,
                      first_heartbeat: int = 1) -> int:
    """Publish ``status`` with a rising heartbeat every 20 ms; the last heartbeat."""
    heartbeat = first_heartbeat
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        await flags.publish("cdpr1", dataclasses.replace(status, heartbeat=heartbeat))
        heartbeat += 1
        await asyncio.sleep(0.02)
    return heartbeat - 1


async def test_statuses_arrive_in_write_order(server: FlagServerProcess) -> None:
    seen: list[int] = []

    class Handler:
        def datachange_notification(self, node, value, data) -> None:
            seen.append(int(value))

    async with Client(server.endpoint, timeout=5) as client:
        idx = await client.get_namespace_index("urn:cdpr-gateway")
        subscription = await client.create_subscription(10, Handler())
        await subscription.subscribe_data_change(
            client.get_node(ua.NodeId(node_id_string("cdpr1", "Heartbeat"), idx)))
        # a burst with no pause at all, then a paced stretch
        for heartbeat in range(1, 501):
            await server.publish("cdpr1", dataclasses.replace(SAFE, heartbeat=heartbeat))
        last = await publish_for(server, SAFE, 1.0, first_heartbeat=501)
        await wait_until_async(
            lambda: asyncio.sleep(0, result=bool(seen) and seen[-1] == last), 10,
            f"heartbeat {last} at the subscriber")
    rising = [h for h in seen if h]
    assert all(b > a for a, b in zip(rising, rising[1:], strict=False)), rising[:50]
    assert (await read_flags(server.endpoint))["Heartbeat"] == last


async def test_the_child_says_not_safe_when_the_gateway_goes_quiet(
        server: FlagServerProcess) -> None:
    last = await publish_for(server, SAFE, 0.5)
    flags = await read_flags(server.endpoint)
    assert flags["SafeToProceed"] is True and flags["Heartbeat"] == last
    # nothing published for longer than stale_after_s: as if the gateway were stopped
    flags = await wait_until_async(lambda: _flags_if(server, safe=False), 5 * STALE_S + 5,
                                   "SafeToProceed FALSE after the statuses stopped")
    assert flags["Heartbeat"] == last  # the liveness signal stands still
    last = await publish_for(server, SAFE, 0.3, first_heartbeat=last + 1)
    assert (await read_flags(server.endpoint))["SafeToProceed"] is True


async def _flags_if(server: FlagServerProcess, *, safe: bool):
    flags = await read_flags(server.endpoint)
    return flags if flags["SafeToProceed"] is safe else None


async def test_a_killed_child_is_restarted_with_the_newest_status(
        server: FlagServerProcess) -> None:
    last = await publish_for(server, dataclasses.replace(SAFE, safe_to_proceed=False,
                                                         state=DetectorState.CALIBRATING), 0.3)
    first_pid = server.pid
    os.kill(first_pid, signal.SIGKILL)
    # The gateway keeps publishing meanwhile (publish never waits on the child).
    publisher = asyncio.create_task(publish_for(server, SAFE, 4.0, first_heartbeat=last + 1))
    await wait_until_async(
        lambda: asyncio.sleep(0, result=server.pid not in (None, first_pid)), 60,
        "a new OPC-UA process")
    newest = await publisher
    assert len(server.restart_times) == 1 and server.restarts == 1
    flags = await wait_until_async(lambda: _flags_if(server, safe=True), 60,
                                   "the new child serving")
    assert flags["Heartbeat"] == newest and flags["State"] == "MONITORING"


async def test_publish_refuses_an_unknown_robot_and_a_stopped_server(
        server: FlagServerProcess) -> None:
    with pytest.raises(FlagServerError, match="unknown robot 'cdpr9'"):
        await server.publish("cdpr9", SAFE)
    await server.stop()
    with pytest.raises(FlagServerError, match="after stop"):
        await server.publish("cdpr1", SAFE)


async def test_a_start_failure_names_the_reason(tmp_path: Path) -> None:
    config = OpcUaConfig(endpoint=insecure_config().endpoint, security_policies=["Basic256Sha256"],
                         trusted_dir=tmp_path / "empty", allow_insecure_read=False,
                         certificate=tmp_path / "c.der", private_key=tmp_path / "k.pem")
    with pytest.raises(FlagServerError, match="holds no client certificate"):
        await FlagServerProcess(config, ["cdpr1"], stale_after_s={"cdpr1": 1.0}).start()


async def test_recalibrate_is_relayed_with_the_user_and_the_answer(tmp_path: Path) -> None:
    ip = next(_ADDRESSES)
    (tmp_path / "pki" / "trusted").mkdir(parents=True)
    operator = make_client_identity(tmp_path, "lead")
    (tmp_path / "pki" / "trusted" / operator.certificate.name).write_bytes(
        operator.certificate.read_bytes())
    config = load_config(production_config_file(tmp_path, ip, free_port(ip))).opcua
    calls: list[tuple[str, str]] = []

    def on_recalibrate(robot: str, user: str) -> str:
        calls.append((robot, user))
        if len(calls) > 1:
            raise RecalibrationRefused("no stop visited yet")
        return "deferred: stop 1 is not calm"

    flags = FlagServerProcess(config, ["cdpr1"], on_recalibrate=on_recalibrate,
                              stale_after_s={"cdpr1": 5.0})
    await flags.start()
    try:
        async with connected(config.endpoint, identity=operator, user="shift-lead",
                             password=OPERATOR_PASSWORD) as client:
            idx = await client.get_namespace_index("urn:cdpr-gateway")
            detector = client.get_node(ua.NodeId(node_id_string("cdpr1"), idx))
            method = ua.NodeId(node_id_string("cdpr1", "Recalibrate"), idx)
            assert await detector.call_method(method) == "deferred: stop 1 is not calm"
            with pytest.raises(ua.uaerrors.BadInvalidState):
                await detector.call_method(method)
    finally:
        await flags.stop()
    assert calls == [("cdpr1", "shift-lead"), ("cdpr1", "shift-lead")]


def test_the_child_exits_when_its_gateway_is_killed() -> None:
    endpoint = insecure_config().endpoint
    script = textwrap.dedent(f"""
        import asyncio, sys
        from gateway.config import OpcUaConfig
        from gateway.opcua.process import FlagServerProcess

        async def main():
            config = OpcUaConfig(endpoint={endpoint!r}, allow_insecure_read=True,
                                 security_policies=[])
            flags = FlagServerProcess(config, ["cdpr1"], stale_after_s={{"cdpr1": 1.0}})
            await flags.start()
            print(flags.pid, flush=True)
            await asyncio.sleep(600)

        asyncio.run(main())
    """)
    parent = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        child_pid = int(parent.stdout.readline())
        os.kill(child_pid, 0)  # alive
        parent.kill()
        parent.wait(10)
        wait_until(lambda: not _alive(child_pid), 30, "the OPC-UA process to end with its gateway",
                   poll_s=0.05)
    finally:
        if parent.poll() is None:
            parent.kill()


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    # a zombie of an init that does not reap counts as gone
    stat = Path(f"/proc/{pid}/stat").read_text() if Path(f"/proc/{pid}/stat").exists() else ""
    return bool(stat) and stat.rsplit(")", 1)[1].split()[0] != "Z"

"""Flood an OPC-UA server with sessions, subscriptions and idle sockets; print JSON results.

Run as a separate process (so the flood's own crypto does not share the
server's interpreter): ``python tools/opcua_flood.py ARGS_JSON``, where
the JSON object holds ``endpoint``, ``certificate``, ``private_key``,
``application_uri``, ``server_certificate``, ``user``, ``password``,
``sessions``, ``subscriptions_per_session``, ``idle_sockets``, ``hold_s`` and
``heartbeat_node``. Prints one JSON line: how many sessions and
subscriptions the server accepted and refused, and the heartbeat values the
subscriptions saw while the flood held, one list per subscription.
"""

from __future__ import annotations

import asyncio
import json
import sys
import time
from urllib.parse import urlparse

from asyncua import Client, ua
from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256


async def _session(args: dict, seen: list[list[int]], result: dict) -> Client | None:
    client = Client(args["endpoint"], timeout=3)
    client.application_uri = args["application_uri"]
    await client.set_security(SecurityPolicyBasic256Sha256, args["certificate"],
                              args["private_key"], server_certificate=args["server_certificate"],
                              mode=ua.MessageSecurityMode.SignAndEncrypt)
    client.set_user(args["user"])
    client.set_password(args["password"])
    try:
        await client.connect()
    except Exception as error:  # refused: what kind is recorded
        result["session_errors"].append(type(error).__name__)
        return None
    result["sessions_ok"] += 1

    class Handler:
        def __init__(self) -> None:
            self.values: list[int] = []
            seen.append(self.values)

        def datachange_notification(self, node, value, data) -> None:
            self.values.append(int(value))

    node = client.get_node(args["heartbeat_node"])
    for _ in range(args["subscriptions_per_session"]):
        try:
            subscription = await client.create_subscription(10, Handler())
            await subscription.subscribe_data_change(node)
        except ua.uaerrors.BadTooManySubscriptions:
            result["subscriptions_refused"] += 1
        except Exception as error:
            result["subscription_errors"].append(type(error).__name__)
        else:
            result["subscriptions_ok"] += 1
    return client


async def _idle_socket(host: str, port: int, result: dict) -> asyncio.StreamWriter | None:
    """A TCP connection that says HEL and then nothing (holds a slot if it gets one)."""
    try:
        reader, writer = await asyncio.open_connection(host, port)
    except OSError:
        result["idle_refused"] += 1
        return None
    hello = ua.Hello()
    hello.EndpointUrl = f"opc.tcp://{host}:{port}"
    body = ua.ua_binary.struct_to_binary(hello)
    writer.write(b"HELF" + (8 + len(body)).to_bytes(4, "little") + body)
    try:
        data = await asyncio.wait_for(reader.read(8), 1.0)
    except (TimeoutError, OSError):
        data = b""
    if data[:3] == b"ACK":
        result["idle_accepted"] += 1
    else:
        result["idle_refused"] += 1
    return writer


async def main(args: dict) -> dict:
    result = {"sessions_ok": 0, "session_errors": [], "subscriptions_ok": 0,
              "subscriptions_refused": 0, "subscription_errors": [], "idle_accepted": 0,
              "idle_refused": 0}
    seen: list[list[int]] = []  # heartbeats seen, one list per subscription
    url = urlparse(args["endpoint"])
    started = time.monotonic()
    clients = [await _session(args, seen, result) for _ in range(args["sessions"])]
    sockets = await asyncio.gather(*(_idle_socket(url.hostname, url.port, result)
                                     for _ in range(args["idle_sockets"])))
    result["flood_setup_s"] = time.monotonic() - started
    first_seen = [len(values) for values in seen]
    await asyncio.sleep(args["hold_s"])
    result["heartbeats_during_hold"] = [
        values[n:] for values, n in zip(seen, first_seen, strict=True)]
    for writer in sockets:
        if writer is not None:
            writer.close()
    for client in clients:
        if client is not None:
            try:
                await asyncio.wait_for(client.disconnect(), 3)
            except Exception:  # the server may have dropped it already
                pass
    return result


if __name__ == "__main__":
    print(json.dumps(asyncio.run(main(json.loads(sys.argv[1])))), flush=True)

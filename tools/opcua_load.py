"""One read-only OPC-UA client that works an OPC-UA server as hard as it can; prints JSON.

Run as a separate process: ``python tools/opcua_load.py ARGS_JSON``, where
the JSON object holds ``endpoint`` (SecurityPolicy None, anonymous: what any
client on the network may do where ``allow_insecure_read`` is set), ``robot``,
``subscriptions``, ``publishing_interval_ms``, ``browse_nodes`` and ``hold_s``.
It opens ``subscriptions`` subscriptions at ``publishing_interval_ms`` (0.001:
as fast as the server allows), each monitoring every variable of the robot's
Detector folder at sampling interval 0, then sends Browse requests of
``browse_nodes`` nodes back to back until ``hold_s`` have passed. A server
that refuses a request that large is browsed in requests of 1,000 nodes
instead, so the load stays; the request in flight when ``hold_s`` ends is cut
off. Prints one JSON line: what was accepted, sent and served.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import sys
import time

from asyncua import Client, ua

_FALLBACK_BROWSE_NODES = 1000


async def _browse(client: Client, node_id: ua.NodeId, count: int) -> None:
    description = ua.BrowseDescription()
    description.NodeId = node_id
    description.BrowseDirection = ua.BrowseDirection.Forward
    description.ReferenceTypeId = ua.NodeId(ua.ObjectIds.HierarchicalReferences)
    description.IncludeSubtypes = True
    description.ResultMask = ua.BrowseResultMask.All
    params = ua.BrowseParameters()
    params.NodesToBrowse = [description] * count
    await client.uaclient.browse(params)


async def _load(client: Client, args: dict, result: dict) -> None:
    idx = await client.get_namespace_index("urn:cdpr-gateway")
    folder = client.get_node(ua.NodeId(f"CDPR.{args['robot']}.Detector", idx))
    variables = [node for node in await folder.get_children()
                 if await node.read_node_class() == ua.NodeClass.Variable]

    class Handler:
        def datachange_notification(self, node, value, data) -> None:
            result["notifications"] += 1

    for _ in range(args["subscriptions"]):
        try:
            subscription = await client.create_subscription(
                args["publishing_interval_ms"], Handler())
            handles = await subscription.subscribe_data_change(variables, sampling_interval=0)
        except Exception as error:  # refused: what kind is recorded
            result["subscription_errors"].append(type(error).__name__)
            continue
        result["subscriptions_ok"] += 1
        result["monitored_items"] += sum(1 for h in handles if isinstance(h, int))
    batch = args["browse_nodes"]
    deadline = time.monotonic() + args["hold_s"]
    while time.monotonic() < deadline:
        result["browse_sent"] += 1
        try:
            # the last request is cut off at the end of the hold, not waited for
            await asyncio.wait_for(_browse(client, folder.nodeid, batch),
                                   max(0.1, deadline - time.monotonic()))
        except TimeoutError:
            break
        except Exception as error:
            result["browse_errors"].append(type(error).__name__)
            if batch == _FALLBACK_BROWSE_NODES:
                await asyncio.sleep(0.01)
            batch = _FALLBACK_BROWSE_NODES
            continue
        result["browse_requests"] += 1
        result["browse_nodes_served"] += batch


async def main(args: dict) -> dict:
    result = {"subscriptions_ok": 0, "subscription_errors": [],
              "monitored_items": 0, "browse_sent": 0, "browse_requests": 0,
              "browse_nodes_served": 0,
              "browse_errors": [], "notifications": 0}
    client = Client(args["endpoint"], timeout=300)  # a busy server may take minutes per Browse
    await client.connect()
    try:
        await _load(client, args, result)
    finally:
        with contextlib.suppress(Exception):  # a flooded server may not answer in time
            await asyncio.wait_for(client.disconnect(), 5)
    result["browse_errors"] = sorted(set(result["browse_errors"]))
    return result


if __name__ == "__main__":
    print(json.dumps(asyncio.run(main(json.loads(sys.argv[1])))), flush=True)

"""The OPC-UA source: the same sample batches from a TwinCAT TF6100-style OPC-UA server.

TF6100 publishes PLC symbols as ``ns=<idx>;s=<symbol path>``; ``<idx>`` is
looked up by the namespace URI at every connect, never hard-coded. An array
of structs is one object per element, so sample ``k`` of the ring is the
three variables ``GVL_CDPR.aTorqueBuffer[k MOD 512].nSeq`` (UInt32),
``.nDcTime`` (UInt64) and ``.afTorque`` (Float[4]).

How a poll works:

- A subscription (publishing interval = ``poll_interval_s``) keeps the
  latest ``nSampleCount``, ``bAtStop`` and ``nStopId``; it saves a round trip
  per poll.
- Each poll then reads, in ONE Read service call, the slots from the last
  delivered sample (kept for the restart check) to the newest counted one.
  Since the count is always older than the slots, a slot the PLC has
  overwritten meanwhile shows a newer ``nSeq`` and is counted as lost:
  :class:`~gateway.plc.stream.SequenceTracker` does the accounting, exactly
  as for ADS.
- That Read is also the liveness check: a dead server fails it within
  ``request_timeout_s``.

Errors are mapped onto :mod:`gateway.plc.errors`; after one the client is
closed and the next poll reconnects when the backoff allows. Read only:
nothing is ever written over OPC-UA (the verdict goes back over ADS).

asyncua runs on an event loop; this source keeps its own, in a thread of its
own, so that :meth:`OpcUaSource.poll` blocks like the ADS source's (the
runtime's one job per robot calls either the same way) and no OPC-UA work
ever waits on the gateway's main loop, nor delays it.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import threading
import time
from collections.abc import Coroutine
from typing import Any, TypeVar

import numpy as np
from asyncua import Client, ua
from asyncua.common.subscription import Subscription

from gateway.plc.ads_link import Backoff
from gateway.plc.errors import PlcLinkError, PlcProtocolError, PlcUnreachable
from gateway.plc.layout import (
    AT_STOP,
    RING_LENGTH,
    SAMPLE_COUNT,
    SAMPLE_DTYPE,
    STOP_ID,
    TORQUE_BUFFER,
    UDINT_MODULUS,
)
from gateway.plc.stream import SampleBatch, SequenceTracker

__all__ = ["TF6100_NAMESPACE_URI", "OpcUaSource"]

#: The namespace TwinCAT's TF6100 server (and the mock PLC) puts PLC1's symbols in.
TF6100_NAMESPACE_URI = "urn:BeckhoffAutomation:Ua:PLC1"

_HALF_RANGE = UDINT_MODULUS // 2
_SLOT_FIELDS = ("nSeq", "nDcTime", "afTorque")
_SESSION_TIMEOUT_MS = 60_000  # the server drops our session this long after we vanish
#: A poll makes at most a connect (a few requests of 2 timeouts each) and one Read.
_POLL_TIMEOUTS = 8
_T = TypeVar("_T")


class _LatestValues:
    """Subscription handler: the newest value of each subscribed node."""

    def __init__(self, names: dict[ua.NodeId, str]) -> None:
        self._names = names
        self.values: dict[str, Any] = {}  # as the server sent them
        self.changed = asyncio.Event()

    def datachange_notification(self, node, value, _data) -> None:
        self.values[self._names[node.nodeid]] = value
        self.changed.set()


class OpcUaSource:
    """Batches of new samples from TF6100-style nodes at ``endpoint``, every ``poll_interval_s``.

    ``request_timeout_s`` bounds every OPC-UA request. Anonymous access with
    security policy None (the mock PLC; on a real TF6100 configure
    certificates or use the ADS source).
    """

    def __init__(
        self,
        endpoint: str,
        poll_interval_s: float = 0.05,
        *,
        namespace_uri: str = TF6100_NAMESPACE_URI,
        request_timeout_s: float = 1.0,
        backoff: Backoff | None = None,
    ) -> None:
        if poll_interval_s <= 0:
            raise ValueError(f"poll_interval_s must be > 0, got {poll_interval_s}")
        self.endpoint = endpoint
        self.poll_interval_s = poll_interval_s
        self.namespace_uri = namespace_uri
        self.request_timeout_s = request_timeout_s
        self.backoff = backoff or Backoff()
        self.reconnects = 0
        self._tracker = SequenceTracker()
        self._client: Client | None = None
        self._subscription: Subscription | None = None
        self._latest: _LatestValues | None = None
        self._namespace_index = 0
        self._retry_at_s = 0.0
        self._last_error: PlcLinkError | None = None
        self._ever_connected = False
        self._loop: asyncio.AbstractEventLoop | None = None  # our own, in its own thread
        self._loop_thread: threading.Thread | None = None

    def __repr__(self) -> str:
        return f"OpcUaSource({self.endpoint})"

    @property
    def connected(self) -> bool:
        return self._client is not None

    def seconds_until_retry(self) -> float:
        return max(0.0, self._retry_at_s - time.monotonic())

    def _node(self, path: str) -> ua.NodeId:
        # asyncua annotates NodeId with its wire types (ua.String, ua.Int16: str and int
        # subclasses that pick the encoding); it takes plain str and int
        return ua.NodeId(path, self._namespace_index)  # type: ignore[arg-type]

    async def _connect(self) -> None:
        if self._client is not None:
            return
        if time.monotonic() < self._retry_at_s:
            raise PlcUnreachable(
                f"{self}: link down, next reconnect in {self.seconds_until_retry():.2f} s"
            ) from self._last_error
        client = Client(self.endpoint, timeout=self.request_timeout_s)
        client.session_timeout = _SESSION_TIMEOUT_MS
        try:
            await asyncio.wait_for(client.connect(), self.request_timeout_s * 2)
            namespaces = await client.get_namespace_array()
            if self.namespace_uri not in namespaces:
                raise PlcProtocolError(
                    f"{self}: namespace {self.namespace_uri!r} not served (has {namespaces})"
                )
            self._namespace_index = namespaces.index(self.namespace_uri)
            names = {self._node(name): name for name in (SAMPLE_COUNT, AT_STOP, STOP_ID)}
            latest = _LatestValues(names)
            subscription = await client.create_subscription(self.poll_interval_s * 1000, latest)
            # asyncua types sampling_interval as its wire type ua.Duration (a float
            # subclass); it takes a plain float, as its own examples do
            results = await subscription.subscribe_data_change(  # type: ignore[call-overload]
                [client.get_node(node_id) for node_id in names],
                sampling_interval=self.poll_interval_s * 1000 / 2,
            )
            refused = [
                name for name, result in zip(names.values(), results, strict=True)
                if isinstance(result, ua.StatusCode)
            ]
            if refused:
                raise PlcProtocolError(f"{self}: cannot subscribe to {refused}")
            # The first notification carries the current values; wait for all three.
            async with asyncio.timeout(self.request_timeout_s * 2):
                while len(latest.values) < len(names):
                    await latest.changed.wait()
                    latest.changed.clear()
        except PlcLinkError as error:
            await self._disconnect_quietly(client)
            self._note_failure(error)
            raise
        except Exception as error:
            await self._disconnect_quietly(client)
            mapped = _map_error(error, f"{self}: connect")
            self._note_failure(mapped)
            raise mapped from error
        self._client, self._subscription, self._latest = client, subscription, latest
        if self._ever_connected:
            self.reconnects += 1
        self._ever_connected = True

    def poll(self) -> SampleBatch:
        """Connect if needed (subject to backoff), read the new slots once, return them.

        Raises a PlcLinkError if the server cannot be read. Blocks for at most a
        few request timeouts (the work runs on this source's own event loop).
        """
        return self._run(self._poll(), f"{self}: poll",
                         timeout_s=_POLL_TIMEOUTS * self.request_timeout_s)

    def close(self) -> None:
        """Disconnect and stop this source's event loop (a later poll starts it again)."""
        loop, thread = self._loop, self._loop_thread
        if loop is None or thread is None:
            return
        try:
            self._run(self._aclose(), f"{self}: close", timeout_s=2 * self.request_timeout_s)
        except PlcLinkError:
            pass  # the server is gone; the socket closes with the loop
        finally:
            self._loop = self._loop_thread = None
            loop.call_soon_threadsafe(loop.stop)
            thread.join(timeout=2 * self.request_timeout_s)
            if not thread.is_alive():
                loop.close()

    def _run(self, work: Coroutine[Any, Any, _T], doing: str, *, timeout_s: float) -> _T:
        """Run ``work`` on this source's loop (started on first use) and wait for it."""
        loop = self._loop
        if loop is None:
            loop = asyncio.new_event_loop()
            thread = threading.Thread(target=loop.run_forever, name=f"opcua-{self.endpoint}",
                                      daemon=True)
            thread.start()
            self._loop, self._loop_thread = loop, thread
        future = asyncio.run_coroutine_threadsafe(work, loop)
        try:
            return future.result(timeout_s)
        except concurrent.futures.TimeoutError as error:
            future.cancel()
            mapped = PlcUnreachable(f"{doing}: no answer within {timeout_s:g} s")
            # Start afresh (and back off) rather than reuse a client left half-way.
            dropped = asyncio.run_coroutine_threadsafe(self._drop(mapped), loop)
            try:
                dropped.result(2 * self.request_timeout_s)
            except concurrent.futures.TimeoutError:
                dropped.cancel()
            raise mapped from error

    async def _poll(self) -> SampleBatch:
        await self._connect()
        assert self._client is not None and self._latest is not None
        values = dict(self._latest.values)
        count = int(values[SAMPLE_COUNT]) % UDINT_MODULUS
        slots = self._slots_to_read(count)
        nodes = [
            self._client.get_node(self._node(f"{TORQUE_BUFFER}[{slot}].{field}"))
            for slot in slots
            for field in _SLOT_FIELDS
        ]
        # Never an empty Read: it is also this poll's liveness check.
        liveness = [] if nodes else [self._client.get_node(self._node(SAMPLE_COUNT))]
        try:
            read = await self._client.read_values(nodes or liveness)
        except Exception as error:
            mapped = _map_error(error, f"{self}: read {len(nodes)} nodes")
            await self._drop(mapped)
            raise mapped from error
        ring = np.zeros(RING_LENGTH, dtype=SAMPLE_DTYPE)
        try:
            for position, slot in enumerate(slots):
                seq, dc_time, torque = read[3 * position : 3 * position + 3]
                ring[slot] = (seq, dc_time, torque)
        except (TypeError, ValueError) as error:
            mapped = PlcProtocolError(f"{self}: slot values not as the contract says: {error}")
            await self._drop(mapped)
            raise mapped from error
        self.backoff.reset()
        return self._tracker.take(
            count,
            ring,
            at_stop=bool(values[AT_STOP]),
            stop_id=int(values[STOP_ID]),
            read_monotonic_s=time.monotonic(),
        )

    def _slots_to_read(self, count: int) -> list[int]:
        """Ring slots of the samples the tracker will want, plus our last delivered one
        (the tracker compares its time stamp to notice a PLC restart)."""
        next_seq = self._tracker.next_seq
        if next_seq is None or (new := (count - next_seq) % UDINT_MODULUS) >= _HALF_RANGE:
            # first poll, or a restart
            first, n = count - min(count, RING_LENGTH), min(count, RING_LENGTH)
        elif new >= RING_LENGTH:  # overrun: the newest full ring
            first, n = count - RING_LENGTH, RING_LENGTH
        else:
            first, n = next_seq - 1, new + 1
        return [(first + k) % UDINT_MODULUS % RING_LENGTH for k in range(n)]

    async def _aclose(self) -> None:
        client, self._client = self._client, None
        if client is not None:
            await self._disconnect_quietly(client)

    async def _drop(self, error: PlcLinkError) -> None:
        await self._aclose()
        self._note_failure(error)

    def _note_failure(self, error: PlcLinkError) -> None:
        self._last_error = error
        self._retry_at_s = time.monotonic() + self.backoff.next_delay_s()

    async def _disconnect_quietly(self, client: Client) -> None:
        try:
            await asyncio.wait_for(client.disconnect(), self.request_timeout_s)
        except Exception:  # the server is gone or broken; nothing more to tell it
            client.disconnect_socket()


def _map_error(error: BaseException, doing: str) -> PlcLinkError:
    if isinstance(error, ua.UaStatusCodeError):
        return PlcProtocolError(f"{doing}: server refused: {error}")
    return PlcUnreachable(f"{doing}: no answer from the server: {error!r}")

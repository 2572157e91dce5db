"""The gateway's OPC-UA flags of robot ``cdpr1``, read as an HMI would (None endpoint,
anonymous, read-only): one read (:func:`read_flags`) or a poller thread (:class:`FlagPoller`)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from tools.background import BackgroundThread
from tools.waiting import wait_for_item

__all__ = ["FLAG_NAMES", "FlagPoller", "read_flags"]


FLAG_NAMES = ("SafeToProceed", "State", "Heartbeat", "SamplesLost", "SamplesProcessed")


async def _detector_nodes(client, names: tuple[str, ...]) -> list:
    """The nodes of robot cdpr1's Detector variables ``names`` (node ids as the HMI has them)."""
    ns = await client.get_namespace_index("urn:cdpr-gateway")
    return [client.get_node(f"ns={ns};s=CDPR.cdpr1.Detector.{n}") for n in names]


def read_flags(endpoint: str, names: tuple[str, ...] = FLAG_NAMES,
               timeout_s: float = 5.0) -> dict:
    """One read of the gateway's OPC-UA flags of robot cdpr1 (None endpoint, anonymous)."""
    from asyncua import Client

    async def read() -> dict:
        async with Client(endpoint, timeout=timeout_s) as client:
            nodes = await _detector_nodes(client, names)
            return dict(zip(names, await client.read_values(nodes), strict=True))

    return asyncio.run(read())


class FlagPoller(BackgroundThread):
    """Reads the OPC-UA flags every ``period_s`` in a thread, on one session."""

    join_s = 10.0

    def __init__(self, endpoint: str, period_s: float = 0.02) -> None:
        self.endpoint, self.period_s = endpoint, period_s
        self.samples: list[tuple[float, dict]] = []
        self.errors = 0
        super().__init__("flag-poller")

    def _run(self) -> None:
        asyncio.run(self._poll())

    async def _poll(self) -> None:
        from asyncua import Client

        names = FLAG_NAMES
        while not self._stop.is_set():
            try:
                async with Client(self.endpoint, timeout=2) as client:
                    nodes = await _detector_nodes(client, names)
                    while not self._stop.is_set():
                        values = await client.read_values(nodes)
                        self.samples.append((time.monotonic(),
                                             dict(zip(names, values, strict=True))))
                        await asyncio.sleep(self.period_s)
            except Exception:  # gateway not up yet, or gone: retry
                self.errors += 1
                await asyncio.sleep(0.2)

    def wait_for(self, predicate: Callable[[dict], bool], timeout_s: float, what: str,
                 after_s: float = 0.0) -> tuple[float, dict]:
        """The first (time, flags) sample (at or after ``after_s``) whose flags satisfy
        ``predicate``."""
        return wait_for_item(self.samples, lambda s: s[0] >= after_s and predicate(s[1]),
                             timeout_s, what)

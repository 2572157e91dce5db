"""The gateway's OPC-UA flags of robot ``cdpr1``, read as an HMI would (None endpoint,
anonymous, read-only): one read (:func:`read_flags`) or a poller thread (:class:`FlagPoller`)."""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Callable

__all__ = ["FlagPoller", "read_flags"]


def read_flags(endpoint: str, names: tuple[str, ...] = ("SafeToProceed", "State", "Heartbeat",
                                                        "SamplesLost", "SamplesProcessed"),
               timeout_s: float = 5.0) -> dict:
    """One read of the gateway's OPC-UA flags of robot cdpr1 (None endpoint, anonymous)."""
    from asyncua import Client

    async def read() -> dict:
        async with Client(endpoint, timeout=timeout_s) as client:
            ns = await client.get_namespace_index("urn:cdpr-gateway")
            nodes = [client.get_node(f"ns={ns};s=CDPR.cdpr1.Detector.{n}") for n in names]
            return dict(zip(names, await client.read_values(nodes), strict=True))

    return asyncio.run(read())


class FlagPoller:
    """Reads the OPC-UA flags every ``period_s`` in a thread, on one session."""

    def __init__(self, endpoint: str, period_s: float = 0.02) -> None:
        self.endpoint, self.period_s = endpoint, period_s
        self.samples: list[tuple[float, dict]] = []
        self.errors = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=lambda: asyncio.run(self._run()), daemon=True)

    async def _run(self) -> None:
        from asyncua import Client

        names = ("SafeToProceed", "State", "Heartbeat", "SamplesLost", "SamplesProcessed")
        while not self._stop.is_set():
            try:
                async with Client(self.endpoint, timeout=2) as client:
                    ns = await client.get_namespace_index("urn:cdpr-gateway")
                    nodes = [client.get_node(f"ns={ns};s=CDPR.cdpr1.Detector.{n}")
                             for n in names]
                    while not self._stop.is_set():
                        values = await client.read_values(nodes)
                        self.samples.append((time.monotonic(),
                                             dict(zip(names, values, strict=True))))
                        await asyncio.sleep(self.period_s)
            except Exception:  # gateway not up yet, or gone: retry
                self.errors += 1
                await asyncio.sleep(0.2)

    def start(self) -> FlagPoller:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(10)

    def __enter__(self) -> FlagPoller:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    def wait_for(self, predicate: Callable[[dict], bool], timeout_s: float, what: str,
                 after_s: float = 0.0) -> tuple[float, dict]:
        deadline = time.monotonic() + timeout_s
        checked = 0
        while True:
            samples = self.samples
            for wall_s, flags in samples[checked:]:
                if wall_s >= after_s and predicate(flags):
                    return wall_s, flags
            checked = len(samples)
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                     f"last: {self.samples[-1] if self.samples else None}")
            time.sleep(0.005)

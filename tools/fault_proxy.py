"""An asyncio TCP proxy that injects link faults between a client and a server.

Runs its own event loop in a daemon thread, so synchronous tests can drive it::

    with FaultProxy(("127.0.0.151", 48898), ("127.0.0.150", 48898)) as proxy:
        proxy.set_mode("delay", delay_s=0.2)   # every chunk waits 200 ms each way
        proxy.set_mode("blackhole")            # connections stay open, nothing passes
        proxy.set_mode("reset")                # every connection is reset (RST), new ones too
        proxy.set_mode("drop")                 # every connection is closed (FIN), new ones too
        proxy.set_mode("pass")

Modes apply at once to the connections already open. ``bytes_forwarded``
counts what got through, per direction.
"""

from __future__ import annotations

import asyncio
import socket
import struct
import threading
from dataclasses import dataclass

__all__ = ["FaultProxy"]

MODES = ("pass", "delay", "blackhole", "reset", "drop")


@dataclass
class _Pair:
    client: asyncio.StreamWriter
    server: asyncio.StreamWriter


class FaultProxy:
    """TCP proxy ``listen`` -> ``target`` with switchable faults (see the module docstring)."""

    def __init__(self, listen: tuple[str, int], target: tuple[str, int]) -> None:
        self.listen = listen
        self.target = target
        self.mode = "pass"
        self.delay_s = 0.0
        self.bytes_forwarded = {"to_server": 0, "to_client": 0}
        self.connections_accepted = 0
        self._pairs: list[_Pair] = []
        self._loop = asyncio.new_event_loop()
        self._server: asyncio.AbstractServer | None = None
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True,
                                        name="fault-proxy")

    # ------------------------------------------------------------------ control
    def start(self) -> FaultProxy:
        self._thread.start()
        asyncio.run_coroutine_threadsafe(self._start(), self._loop).result(5)
        return self

    def stop(self) -> None:
        if not self._thread.is_alive():
            return
        asyncio.run_coroutine_threadsafe(self._stop(), self._loop).result(5)
        self._loop.call_soon_threadsafe(self._loop.stop)
        self._thread.join(5)

    def set_mode(self, mode: str, *, delay_s: float = 0.0) -> None:
        if mode not in MODES:
            raise ValueError(f"unknown mode {mode!r}; one of {', '.join(MODES)}")
        self._loop.call_soon_threadsafe(self._apply, mode, delay_s)

    def __enter__(self) -> FaultProxy:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()

    # ------------------------------------------------------------------ loop side
    async def _start(self) -> None:
        self._server = await asyncio.start_server(self._accept, *self.listen)

    async def _stop(self) -> None:
        if self._server is not None:
            self._server.close()
        for pair in self._pairs:
            for writer in (pair.client, pair.server):
                writer.close()

    def _apply(self, mode: str, delay_s: float) -> None:
        self.mode, self.delay_s = mode, delay_s
        if mode in ("reset", "drop"):
            for pair in list(self._pairs):
                self._kill(pair, reset=mode == "reset")

    @staticmethod
    def _abort(writer: asyncio.StreamWriter, reset: bool) -> None:
        sock = writer.get_extra_info("socket")
        if reset and sock is not None:
            # SO_LINGER 0: close() sends RST instead of FIN.
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        writer.transport.abort() if reset else writer.close()

    def _kill(self, pair: _Pair, reset: bool) -> None:
        for writer in (pair.client, pair.server):
            self._abort(writer, reset)
        if pair in self._pairs:
            self._pairs.remove(pair)

    async def _accept(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        self.connections_accepted += 1
        if self.mode in ("reset", "drop"):
            self._abort(writer, reset=self.mode == "reset")
            return
        try:
            server_reader, server_writer = await asyncio.open_connection(*self.target)
        except OSError:
            self._abort(writer, reset=True)
            return
        pair = _Pair(writer, server_writer)
        self._pairs.append(pair)
        await asyncio.gather(self._pump(reader, server_writer, "to_server", pair),
                             self._pump(server_reader, writer, "to_client", pair),
                             return_exceptions=True)
        self._kill(pair, reset=False)

    async def _pump(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter,
                    direction: str, pair: _Pair) -> None:
        while True:
            data = await reader.read(65536)
            if not data:
                break
            while self.mode == "blackhole" and pair in self._pairs:
                await asyncio.sleep(0.01)  # hold the bytes; the peer waits for ever
            if pair not in self._pairs:
                break
            if self.mode == "delay" and self.delay_s > 0:
                await asyncio.sleep(self.delay_s)
            writer.write(data)
            await writer.drain()
            self.bytes_forwarded[direction] += len(data)

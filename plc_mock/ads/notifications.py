"""ADS device notifications: add / delete and the notification stream (AMS command 8).

A client registers a notification (AddDeviceNotification, command 6) on an
address: an index group/offset (PLC memory, a handle via 0xF005, the PLC
state 0xF100 or the symbol version 0xF008) and a length, with a transmission
mode (cyclic or on change), a cycle time and a max delay. The server answers
a notification handle, then sends the stream on the client's own
connection: AMS command 8, flags 0x0004 (a request), invoke id 0, from the
PLC's address to the client's, holding ``length, stamp count`` and per stamp
``FILETIME, sample count, (handle, size, bytes)*``.

How the mock samples (what a client sees):

* PLC memory is sampled by the PLC task right after a cycle (so a value that
  changes every cycle is seen every cycle, whatever the load), every
  ``ceil(cycle time / 10 ms)`` cycles (a cycle time of 0 means every cycle);
  on change sends only a value that differs from the last one sent. The time
  stamp is the PLC clock (``F_GetSystemTime``) after that cycle. While the
  PLC is in STOP its task does not run and no memory sample is taken.
* The PLC state (0xF100: ADS state, device state) and the symbol version
  (0xF008) are sampled when they change (the version never does).
* Every registration sends its current value once, right after the answer
  to its AddDeviceNotification.
* Samples wait at most ``max delay`` (wall time; 0: none) and leave together
  in one stream frame. A client that does not read loses the oldest samples
  beyond ``MAX_PENDING_SAMPLES``, never the connection.

Registrations belong to their connection and end when it closes.
"""

from __future__ import annotations

import itertools
import logging
import socket
import struct
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

__all__ = [
    "AMS_STATE_NOTIFICATION",
    "DeviceNotifications",
    "MAX_PENDING_SAMPLES",
    "MAX_REGISTRATIONS_PER_CONNECTION",
    "Registration",
    "Session",
    "stream_frames",
]

ADSCOMMAND_NOTIFICATION = 8
AMS_STATE_NOTIFICATION = 0x0004   # an ADS command (request), not a response
MAX_PENDING_SAMPLES = 10_000      # per connection (100 s of one 100 Hz value)
MAX_REGISTRATIONS_PER_CONNECTION = 1024
_log = logging.getLogger(__name__)


class Session:
    """One client connection's outgoing side: answers and the notification stream.

    Answers are sent by the connection's own thread (``send``); samples are
    queued and sent by the session's writer thread, so a slow client never
    blocks the PLC task.
    """

    def __init__(self, sock: socket.socket, name: str) -> None:
        self._sock = sock
        self._send_lock = threading.Lock()
        self._ready = threading.Condition()
        self._pending: list[tuple[Registration, int, bytes]] = []
        self._deadline: float | None = None
        self._closed = False
        self.dropped_samples = 0
        self._writer = threading.Thread(target=self._run, name=f"{name}-notify", daemon=True)
        self._writer.start()

    def send(self, frame: bytes) -> None:
        with self._send_lock:
            self._sock.sendall(frame)

    def queue(self, registration: Registration, stamp: int, data: bytes) -> None:
        with self._ready:
            if self._closed:
                return
            if len(self._pending) >= MAX_PENDING_SAMPLES:
                del self._pending[0]
                self.dropped_samples += 1
            self._pending.append((registration, stamp, data))
            due = time.monotonic() + registration.max_delay_s
            if self._deadline is None or due < self._deadline:
                self._deadline = due
            self._ready.notify()

    def close(self) -> None:
        with self._ready:
            self._closed = True
            self._ready.notify()

    def _run(self) -> None:
        while True:
            with self._ready:
                while not self._closed:
                    if self._deadline is not None:
                        left = self._deadline - time.monotonic()
                        if left <= 0:
                            break
                        self._ready.wait(left)
                    else:
                        self._ready.wait()
                if self._closed:
                    return
                batch, self._pending, self._deadline = self._pending, [], None
            try:
                for frame in stream_frames(batch):
                    self.send(frame)
            except OSError as error:  # the connection's own thread sees it close too
                _log.info("notification stream closed: %s", error)
                self.close()
                return


@dataclass(eq=False)
class Registration:
    """One device notification of one connection."""

    handle: int
    session: Session
    reply_to: bytes        # the client's AMS Net ID + port (8 bytes): target of the stream
    source: bytes          # the PLC's AMS Net ID + port the client addressed (8 bytes)
    read: Callable[[], bytes | int]   # the current value, or an ADS error code
    on_change: bool
    every_cycles: int      # memory: sample every this many PLC cycles
    max_delay_s: float
    on_events: bool        # sampled on state changes, not by the PLC cycle
    last: bytes | None = None
    countdown: int = 0
    armed: bool = field(default=False)

    def sample(self, stamp: int) -> None:
        value = self.read()
        if isinstance(value, int):
            return  # the address stopped resolving: nothing to send
        if self.on_change and value == self.last:
            return
        self.last = value
        self.session.queue(self, stamp, value)


def stream_frames(batch: list[tuple[Registration, int, bytes]]) -> list[bytes]:
    """AMS/TCP frames of the notification stream for ``batch`` (one per client address)."""
    by_address: dict[tuple[bytes, bytes], list[tuple[int, int, bytes]]] = {}
    for registration, stamp, data in batch:
        by_address.setdefault((registration.reply_to, registration.source), []).append(
            (stamp, registration.handle, data))
    frames = []
    for (reply_to, source), samples in by_address.items():
        stamps = []
        for stamp, group in itertools.groupby(samples, key=lambda sample: sample[0]):
            items = [struct.pack("<II", handle, len(data)) + data for _, handle, data in group]
            stamps.append(struct.pack("<QI", stamp, len(items)) + b"".join(items))
        stream = struct.pack("<I", len(stamps)) + b"".join(stamps)
        data = struct.pack("<I", len(stream)) + stream
        header = reply_to + source + struct.pack("<HHIII", ADSCOMMAND_NOTIFICATION,
                                                 AMS_STATE_NOTIFICATION, len(data), 0, 0)
        frames.append(struct.pack("<HI", 0, len(header) + len(data)) + header + data)
    return frames


class DeviceNotifications:
    """All registrations of one server, by handle; ``clock()`` gives the FILETIME stamp.

    Every sample is taken under ``cycle_lock`` (the PLC's cycle lock, re-entrant),
    so a registration's samples are in cycle order and none is taken twice.
    """

    def __init__(self, clock: Callable[[], int], cycle_lock: threading.RLock) -> None:
        self.clock = clock
        self.cycle_lock = cycle_lock
        self._lock = threading.Lock()
        self._by_handle: dict[int, Registration] = {}
        self._cycle_sampled: tuple[Registration, ...] = ()
        self._handles = itertools.count(1)

    def add(self, session: Session, **settings) -> Registration | None:
        """Register (``Registration`` fields but handle/session); None if the connection
        has ``MAX_REGISTRATIONS_PER_CONNECTION`` already. It sends nothing until ``arm``."""
        with self._lock:
            mine = sum(1 for r in self._by_handle.values() if r.session is session)
            if mine >= MAX_REGISTRATIONS_PER_CONNECTION:
                return None
            registration = Registration(handle=next(self._handles), session=session, **settings)
            self._by_handle[registration.handle] = registration
            self._refresh()
        return registration

    def delete(self, session: Session, handle: int) -> bool:
        """Remove one of ``session``'s registrations; False if it has no such handle."""
        with self._lock:
            registration = self._by_handle.get(handle)
            if registration is None or registration.session is not session:
                return False
            del self._by_handle[handle]
            self._refresh()
        return True

    def drop_session(self, session: Session) -> None:
        """The connection closed: its registrations end."""
        with self._lock:
            for handle in [h for h, r in self._by_handle.items() if r.session is session]:
                del self._by_handle[handle]
            self._refresh()

    def arm(self, session: Session) -> None:
        """After an answer went out: new registrations send their current value."""
        with self._lock:
            new = [r for r in self._by_handle.values() if r.session is session and not r.armed]
        if not new:
            return
        with self.cycle_lock:  # between two cycles: the next cycle's sample follows this one
            stamp = self.clock()
            for registration in new:
                registration.countdown = registration.every_cycles
                registration.armed = True
                registration.sample(stamp)

    def after_cycle(self) -> None:
        """Called by the PLC task after each cycle, under the cycle lock."""
        registrations = self._cycle_sampled
        if not registrations:
            return
        stamp = self.clock()
        for registration in registrations:
            if not registration.armed:
                continue
            registration.countdown -= 1
            if registration.countdown <= 0:
                registration.countdown = registration.every_cycles
                registration.sample(stamp)

    def on_event(self) -> None:
        """The PLC state changed: event-sampled registrations send if their value did."""
        with self._lock:
            registrations = [r for r in self._by_handle.values() if r.on_events and r.armed]
        with self.cycle_lock:
            stamp = self.clock()
            for registration in registrations:
                registration.sample(stamp)

    def count(self, session: Session | None = None) -> int:
        with self._lock:
            return sum(1 for r in self._by_handle.values()
                       if session is None or r.session is session)

    def _refresh(self) -> None:
        self._cycle_sampled = tuple(r for r in self._by_handle.values() if not r.on_events)

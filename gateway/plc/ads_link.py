"""The ADS link to one TwinCAT PLC: ring-buffer source and verdict sink (pyads).

One :class:`AdsLink` per PLC owns the pyads ``Connection``, the resolved
symbols and the reconnect backoff. Its calls block (each ADS request is
bounded by ``request_timeout_s``) and take the link's lock, so one AMS port
has one pending request at a time whichever thread calls; the runtime makes
them from its robot's job thread, and asyncio code from ``asyncio.to_thread``.
On top of it:

- :class:`AdsSource` polls every ``poll_interval_s`` with ONE ADS request
  while the PLC runs: a sum read, by handle, of ``nSampleCount``,
  ``aTorqueBuffer``, ``bAtStop`` and ``nStopId`` (all four from the same PLC
  cycle; a handle an online change invalidated answers an error), plus the
  symbol version where the PLC serves it in a sum read (a change: symbols
  rebuilt). ADS ReadState (must be RUN; ``is_open`` lies) is asked after a
  poll whose count did not move: a PLC task only counts in RUN. It yields
  :class:`~gateway.plc.stream.SampleBatch` values with exact gap accounting,
  and link events when the link breaks and comes back.
- :class:`AdsSink` writes ``ST_GatewayStatus`` in ONE ADS write by handle,
  owns the heartbeat (+1 on every write, skipping 0), and writes a last
  not-safe verdict on shutdown.

Any failure closes the connection; the next call reconnects when the
jittered exponential backoff (0.1 s doubling to 2 s) allows, re-resolving
symbols and re-creating handles, since a PLC restart or online change makes
them stale. A change of the PLC's symbol version (online change) is treated
the same way. Errors are the ones of :mod:`gateway.plc.errors`.

Only symbols in :data:`gateway.plc.layout.WRITABLE_SYMBOLS` can be written;
anything else raises :class:`~gateway.plc.errors.WriteNotAllowed` before a
byte is sent.
"""

from __future__ import annotations

import ctypes
import logging
import random
import threading
import time
from dataclasses import dataclass

import numpy as np
import pyads
from pyads import constants
from pyads.structs import SAdsSumRequest, SAdsSymbolEntry

from gateway.plc.errors import (
    PlcLinkError,
    PlcNotRunning,
    PlcProtocolError,
    PlcUnreachable,
    WriteNotAllowed,
    from_ads_error,
)
from gateway.plc.layout import (
    AT_STOP,
    GATEWAY_STATUS,
    SAMPLE_COUNT,
    STOP_ID,
    SYMBOL_SIZES,
    TORQUE_BUFFER,
    UDINT_MODULUS,
    WRITABLE_SYMBOLS,
    GatewayStatusRecord,
    decode_ring,
    encode_gateway_status,
)
from gateway.plc.stream import SampleBatch, SequenceTracker
from gateway.status import DetectorState, RobotStatus

__all__ = ["AdsLink", "AdsSink", "AdsSource", "Backoff"]

ADS_STATE_RUN = constants.ADSSTATE_RUN
_POLLED_SYMBOLS = (SAMPLE_COUNT, TORQUE_BUFFER, AT_STOP, STOP_ID)  # sum-read order
# ADS device errors that mean "this server has no symbol version": service not
# supported, invalid index group / offset, symbol not found.
_NOT_SERVED = frozenset({0x701, 0x702, 0x703, 0x710})
_log = logging.getLogger(__name__)


class Backoff:
    """Jittered exponential delays: ``initial_s`` doubling up to ``max_s``.

    Each delay is drawn uniformly from the upper half of the current step, so
    several gateways do not reconnect in lockstep and no delay exceeds ``max_s``.
    """

    def __init__(self, initial_s: float = 0.1, max_s: float = 2.0, seed: int | None = None):
        if not 0 < initial_s <= max_s:
            raise ValueError(f"need 0 < initial_s <= max_s, got {initial_s}, {max_s}")
        self.initial_s = initial_s
        self.max_s = max_s
        self._attempt = 0
        self._random = random.Random(seed)

    def next_delay_s(self) -> float:
        step_s = min(self.max_s, self.initial_s * 2.0**self._attempt)
        self._attempt = min(self._attempt + 1, 64)
        return self._random.uniform(step_s / 2, step_s)

    def reset(self) -> None:
        self._attempt = 0


@dataclass(frozen=True)
class _Snapshot:
    """One consistent read of the polled symbols."""

    sample_count: int
    ring: np.ndarray
    at_stop: bool
    stop_id: int


class _Session:
    """One open pyads connection with its resolved symbols; used under the link's lock."""

    def __init__(self, link: AdsLink) -> None:
        self.connection = pyads.Connection(link.ams_net_id, link.ams_port, link.ip)
        self.connection.open()
        try:
            self.connection.set_timeout(int(link.request_timeout_s * 1000))
            self.check_running()
            self.symbol_version = self._read_symbol_version(link.check_symbol_version)
            self.handles: dict[str, int] = {}
            for name in (*_POLLED_SYMBOLS, *sorted(WRITABLE_SYMBOLS)):
                self._symbol_entry(name)  # size check before we ever read or write
                self.handles[name] = self.connection.get_handle(name)
            # Polled by handle: the PLC resolves a handle to its symbol's current
            # address, and answers an error once an online change invalidated it.
            requests = [(constants.ADSIGRP_SYM_VALBYHND, self.handles[name], SYMBOL_SIZES[name])
                        for name in _POLLED_SYMBOLS]
            self._sizes = [size for _, _, size in requests]
            self._sum_request = self._make_sum_request(requests)
            # The symbol version (bumped when the PLC's symbols are rebuilt) as the last
            # sub-read of the same sum read, where the PLC serves it there (one request
            # per poll); else, only if required, as a plain read after the sum read.
            self.version_in_sum_read = False
            self._version_read_apart = False
            if self.symbol_version is not None:
                self.version_in_sum_read = self._sum_read_serves_version(requests)
                self._version_read_apart = (not self.version_in_sum_read
                                            and link.check_symbol_version is True)
            self._last_count: int | None = None  # nSampleCount of this session's last read
        except BaseException:
            self.close()
            raise

    @staticmethod
    def _make_sum_request(requests: list[tuple[int, int, int]]):
        sum_request = (SAdsSumRequest * len(requests))()
        for slot, (group, offset, size) in zip(sum_request, requests, strict=True):
            slot.iGroup, slot.iOffset, slot.size = group, offset, size
        return sum_request

    def _sum_read(self, sum_request, sizes: list[int]) -> tuple[np.ndarray, list[bytes]]:
        """One ADSIGRP_SUMUP_READ: (error code per sub-read, data per sub-read)."""
        response = self.connection.read_write(
            constants.ADSIGRP_SUMUP_READ,
            len(sum_request),
            None,
            sum_request,
            None,
            check_length=False,
        )
        data = bytes(response)
        n = len(sizes)
        errors = np.frombuffer(data, dtype="<u4", count=n)
        offsets = np.cumsum([4 * n, *sizes])
        return errors, [data[offsets[i] : offsets[i + 1]] for i in range(n)]

    def _sum_read_serves_version(self, requests: list[tuple[int, int, int]]) -> bool:
        """Try the sum read with the symbol version appended; keep it if the PLC serves it.

        A server that refuses that sub-read gets it as a separate request after
        each sum read instead, but only with ``check_symbol_version=True``.
        """
        with_version = [*requests, (constants.ADSIGRP_SYM_VERSION, 0, 1)]
        sum_request = self._make_sum_request(with_version)
        sizes = [*self._sizes, 1]
        try:
            errors, parts = self._sum_read(sum_request, sizes)
        except pyads.ADSError as error:
            if getattr(error, "err_code", None) in _NOT_SERVED:
                return False
            raise
        if errors[-1] or parts[-1][0] != self.symbol_version:
            return False
        self._sum_request, self._sizes = sum_request, sizes
        return True

    def _symbol_entry(self, name: str) -> SAdsSymbolEntry:
        entry = self.connection.read_write(
            constants.ADSIGRP_SYM_INFOBYNAMEEX, 0, SAdsSymbolEntry, name, pyads.PLCTYPE_STRING
        )
        if entry.size != SYMBOL_SIZES[name]:
            raise PlcProtocolError(
                f"{name}: PLC symbol is {entry.size} bytes ({entry.symbol_type}), "
                f"the contract says {SYMBOL_SIZES[name]}"
            )
        return entry

    def _read_symbol_version(self, check: bool | None) -> int | None:
        """The PLC's symbol version, or None if not checked (see AdsLink)."""
        if check is False:
            return None
        try:
            return int(
                self.connection.read(constants.ADSIGRP_SYM_VERSION, 0, pyads.PLCTYPE_USINT)
            )
        except pyads.ADSError as error:
            if check is None and getattr(error, "err_code", None) in _NOT_SERVED:
                _log.warning(
                    "%s:%s does not serve the symbol version (%s): online changes "
                    "are detected only by failing handles", self.connection.ip_address,
                    self.connection.ams_net_port, error,
                )
                return None
            raise

    def check_running(self) -> None:
        ads_state, _device_state = self.connection.read_state()
        if ads_state != ADS_STATE_RUN:
            raise PlcNotRunning(f"PLC ADS state is {ads_state}, not RUN ({ADS_STATE_RUN})")

    def read_snapshot(self) -> _Snapshot:
        errors, parts = self._sum_read(self._sum_request, self._sizes)
        if errors.any():
            refused = ", ".join(
                f"{name}: ADS error {int(code):#x}"
                for name, code in zip((*_POLLED_SYMBOLS, "symbol version"), errors, strict=False)
                if code
            )
            raise PlcProtocolError(f"sum read refused: {refused}")
        count, ring, at_stop, stop_id = parts[:4]
        if self.version_in_sum_read or self._version_read_apart:
            # In the same snapshot, or read right after it: unchanged means the
            # handles just read still belong to the symbols resolved at connect.
            version = parts[4][0] if self.version_in_sum_read else self._read_symbol_version(True)
            if version != self.symbol_version:
                raise PlcProtocolError(
                    f"PLC symbol version changed {self.symbol_version} -> {version} "
                    "(symbols rebuilt): symbols must be resolved again"
                )
        sample_count = int.from_bytes(count, "little")
        if sample_count == self._last_count:
            # No PLC cycle since the last read: stopped, or just polled early. Only
            # then can the ADS state be other than RUN (the PLC task that counts runs
            # only in RUN), so ReadState is asked here, not on every poll.
            self.check_running()
        self._last_count = sample_count
        return _Snapshot(
            sample_count=sample_count,
            ring=decode_ring(ring),
            at_stop=bool(at_stop[0]),
            stop_id=int.from_bytes(stop_id, "little"),
        )

    def write(self, name: str, data: bytes) -> None:
        self.connection.write(
            constants.ADSIGRP_SYM_VALBYHND,
            self.handles[name],
            data,
            ctypes.c_ubyte * len(data),
        )

    def close(self) -> None:
        # Handles die with the PLC-side session; releasing them on a dead link
        # would only wait for timeouts.
        try:
            self.connection.close()
        except (pyads.ADSError, OSError):
            pass


class AdsLink:
    """The ADS connection to one PLC, shared by its source and sink.

    ``ams_net_id``/``ams_port``/``ip`` address the PLC (port 851 = PLC runtime 1).
    ``request_timeout_s`` bounds every ADS request, so a dead PLC is noticed
    within one poll plus this. ``local_ams_net_id`` sets this process's AMS Net
    ID (Linux AdsLib router, process-wide; the PLC needs a route to it).
    ``check_symbol_version``: True requires the PLC's symbol version
    (ADSIGRP_SYM_VERSION, checked with every poll: a change means the symbols were
    rebuilt), as a sub-read of the poll's sum read where the PLC serves it there,
    else as a plain read after it; None (default) uses it when the server serves
    it, but only inside the sum read (TwinCAT and the mock PLC serve it there;
    the handles already catch online changes); False never reads it
    (for servers that drop the connection on unknown index groups, like the stock
    pyads test server).

    One AdsLink per PLC per process: the Linux AdsLib router keeps one route
    per AMS Net ID, and closing a second connection would drop the first's.

    ``lock`` (reentrant) is held for every call; hold it to make several calls
    with no other thread's in between (AdsSource.poll: connect, then read).
    """

    def __init__(
        self,
        ams_net_id: str,
        ip: str,
        ams_port: int = 851,
        *,
        request_timeout_s: float = 0.5,
        check_symbol_version: bool | None = None,
        local_ams_net_id: str | None = None,
        backoff: Backoff | None = None,
    ) -> None:
        self.ams_net_id = ams_net_id
        self.ip = ip
        self.ams_port = ams_port
        self.request_timeout_s = request_timeout_s
        self.check_symbol_version = check_symbol_version
        self.local_ams_net_id = local_ams_net_id
        self.backoff = backoff or Backoff()
        self.reconnects = 0  # successful connects after the first
        self.lock = threading.RLock()  # held for each call: one pending request per port
        self._session: _Session | None = None
        self._retry_at_s = 0.0  # time.monotonic() before which no reconnect is tried
        self._last_error: PlcLinkError | None = None
        self._ever_connected = False

    def __repr__(self) -> str:
        return f"AdsLink({self.ams_net_id}:{self.ams_port} at {self.ip})"

    @property
    def connected(self) -> bool:
        """True between a successful connect and the next failure (our own flag)."""
        return self._session is not None

    def seconds_until_retry(self) -> float:
        return max(0.0, self._retry_at_s - time.monotonic())

    def connect(self, *, ignore_backoff: bool = False) -> None:
        """Connect if not connected, unless the backoff says not yet.

        Raises PlcUnreachable immediately while waiting out the backoff (with
        the last error as cause), or the error of the connect attempt.
        """
        with self.lock:
            if self._session is not None:
                return
            if not ignore_backoff and time.monotonic() < self._retry_at_s:
                raise PlcUnreachable(
                    f"{self}: link down, next reconnect in {self.seconds_until_retry():.2f} s"
                ) from self._last_error
            try:
                self._session = _converted(f"{self}: connect", self._open_session)
            except PlcLinkError as error:
                self._note_failure(error)
                raise
            if self._ever_connected:
                self.reconnects += 1
            self._ever_connected = True

    def read_snapshot(self) -> _Snapshot:
        """One sum read of the polled symbols (ReadState too if the count stood still)."""
        with self.lock:
            session = self._require_session()
            return self._checked(f"{self}: read", session, session.read_snapshot)

    def write_symbol(self, name: str, data: bytes) -> None:
        """Write ``data`` to a whitelisted symbol in one ADS write by handle.

        Raises WriteNotAllowed (nothing sent) for any other symbol, ValueError
        for a wrong size, and the link errors otherwise.
        """
        if name not in WRITABLE_SYMBOLS:
            raise WriteNotAllowed(
                f"{name} is not writable by the gateway (allowed: {sorted(WRITABLE_SYMBOLS)})"
            )
        if len(data) != SYMBOL_SIZES[name]:
            raise ValueError(f"{name}: {len(data)} bytes given, symbol has {SYMBOL_SIZES[name]}")
        with self.lock:
            session = self._require_session()
            self._checked(f"{self}: write {name}", session, session.write, name, data)

    def close(self) -> None:
        """Close the connection (the next call connects again, as the backoff allows)."""
        with self.lock:
            session, self._session = self._session, None
            if session is not None:
                session.close()

    def _open_session(self) -> _Session:
        if self.local_ams_net_id is not None:
            pyads.set_local_address(self.local_ams_net_id)
        return _Session(self)

    def _require_session(self) -> _Session:
        if self._session is None:
            raise PlcUnreachable(f"{self}: not connected") from self._last_error
        return self._session

    def _checked(self, doing: str, session: _Session, fn, *args):
        """``fn(*args)`` of ``session``; on a link error drop the session, then re-raise."""
        try:
            result = _converted(doing, fn, *args)
        except PlcLinkError as error:
            if self._session is session:
                self._session = None
                self._note_failure(error)
            session.close()
            raise
        self.backoff.reset()  # a real exchange worked: the next outage starts small
        return result

    def _note_failure(self, error: PlcLinkError) -> None:
        self._last_error = error
        self._retry_at_s = time.monotonic() + self.backoff.next_delay_s()


def _converted(doing: str, fn, *args):
    """``fn(*args)``, with pyads and socket errors as the link errors of gateway.plc.errors."""
    try:
        return fn(*args)
    except PlcLinkError:
        raise
    except (pyads.ADSError, OSError) as error:
        raise from_ads_error(error, doing) from error


class AdsSource:
    """Batches of new samples from the PLC's ring buffer, every ``poll_interval_s``."""

    def __init__(self, link: AdsLink, poll_interval_s: float = 0.05) -> None:
        if poll_interval_s <= 0:
            raise ValueError(f"poll_interval_s must be > 0, got {poll_interval_s}")
        self.link = link
        self.poll_interval_s = poll_interval_s
        self._tracker = SequenceTracker()

    @property
    def reconnects(self) -> int:
        return self.link.reconnects

    def seconds_until_retry(self) -> float:
        return self.link.seconds_until_retry()

    def poll(self) -> SampleBatch:
        """Connect if needed (subject to backoff), read once, return the new samples.

        Raises a PlcLinkError if the PLC cannot be read; the batch of the next
        successful poll then accounts for whatever was lost meanwhile.
        """
        with self.link.lock:  # connect and read with no write in between
            self.link.connect()
            snapshot = self.link.read_snapshot()
        return self._tracker.take(
            snapshot.sample_count,
            snapshot.ring,
            at_stop=snapshot.at_stop,
            stop_id=snapshot.stop_id,
            read_monotonic_s=time.monotonic(),
        )

    def close(self) -> None:
        """Close the link (shared with the sink, which connects again if it writes)."""
        self.link.close()


class AdsSink:
    """Writes the gateway's verdict to ``GVL_CDPR.stGateway``, with the heartbeat.

    ``last_heartbeat`` is the heartbeat value to continue after (0: none yet).
    The counter advances before each attempt, so a write whose answer was
    lost is never repeated with the same number.
    """

    def __init__(self, link: AdsLink, last_heartbeat: int = 0) -> None:
        if not 0 <= last_heartbeat < UDINT_MODULUS:
            raise ValueError(f"last_heartbeat {last_heartbeat} is not a UDINT")
        self.link = link
        self.heartbeat = last_heartbeat
        self.writes = 0  # successful writes
        self.last_written: GatewayStatusRecord | None = None

    def _next_heartbeat(self) -> int:
        # 1, 2, ..., 2**32 - 1, 1, ...: 0 stays "never written" for the PLC.
        self.heartbeat = self.heartbeat % (UDINT_MODULUS - 1) + 1
        return self.heartbeat

    def write(
        self, status: RobotStatus, evaluated_seq: int, *, ignore_backoff: bool = False
    ) -> GatewayStatusRecord:
        """One ADS write of ST_GatewayStatus; returns what was written.

        ``evaluated_seq`` is the nSeq of the newest sample the verdict covers.
        The status's own ``heartbeat`` is ignored: the sink owns the counter.
        Connects first if needed (subject to backoff unless ``ignore_backoff``).
        Raises a PlcLinkError if the write did not succeed.
        """
        with self.link.lock:  # one writer at a time: heartbeats go out in order
            record = GatewayStatusRecord(
                heartbeat=self._next_heartbeat(),
                evaluated_seq=int(evaluated_seq) % UDINT_MODULUS,
                anomaly=status.anomaly,
                safe_to_proceed=status.safe_to_proceed,
                state=status.state,
                relative_distance=status.relative_distance,
            )
            self.link.connect(ignore_backoff=ignore_backoff)
            self.link.write_symbol(GATEWAY_STATUS, encode_gateway_status(record))
            self.writes += 1
            self.last_written = record
        return record

    def write_final_unsafe(
        self, state: DetectorState = DetectorState.OFFLINE
    ) -> GatewayStatusRecord:
        """Write a last not-safe verdict (OFFLINE, or FAULT) before shutdown.

        Tries once even while the backoff would wait, since there is no later.
        """
        evaluated_seq = self.last_written.evaluated_seq if self.last_written else 0
        status = RobotStatus(anomaly=False, safe_to_proceed=False, state=state)
        return self.write(status, evaluated_seq, ignore_backoff=True)

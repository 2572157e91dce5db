"""Back-off and lock-out of failed OPC-UA logins, per client address and per certificate.

A login is judged under two keys: the client's IP address and the SHA-256
thumbprint of its channel certificate. After each failed password check a key
backs off (0.5 s, doubling); a login arriving while any of its keys backs off
or is locked is refused without checking the password. The
``failures_before_lockout``-th failure in a row (failures further apart than
``lockout_s`` start the count again) locks the key for
``lockout_s``: that is logged once and counted; a successful login clears its
keys. Guessing therefore costs an attacker at most ``failures_before_lockout``
checked passwords per ``lockout_s`` per address and certificate.

A lock-out also holds off the certificate's legitimate holder (an attacker on a
None channel may present a trusted client's public certificate): the log line
names the key, so an operator can tell.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

__all__ = ["BACKOFF_FIRST_S", "LoginGuard", "LoginKey"]

_logger = logging.getLogger("gateway.opcua_server")

#: Back-off after the first failure; it doubles with each further failure.
BACKOFF_FIRST_S = 0.5
#: Keys remembered at most; expired records are dropped first when it is reached.
_MAX_RECORDS = 4096

#: ("address", "10.0.0.7") or ("certificate", "<sha256 hex>").
LoginKey = tuple[str, str]


@dataclass
class _Record:
    failures: int = 0
    not_before: float = 0.0  # monotonic time before which no password is checked
    locked: bool = False


class LoginGuard:
    """Failed-login bookkeeping; not thread-safe (used from the server's event loop)."""

    def __init__(
        self,
        failures_before_lockout: int,
        lockout_s: float,
        *,
        on_lockout: Callable[[str], None] | None = None,
        on_failure: Callable[[], None] | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """``on_lockout(key kind)`` and ``on_failure()`` are called for counting."""
        self.failures_before_lockout = failures_before_lockout
        self.lockout_s = lockout_s
        self._on_lockout = on_lockout
        self._on_failure = on_failure
        self._clock = clock
        self._records: dict[LoginKey, _Record] = {}

    def refusal(self, keys: Sequence[LoginKey]) -> str | None:
        """Why a login under ``keys`` is refused unchecked now (back-off, lock-out), or None."""
        now = self._clock()
        for key in keys:
            record = self._records.get(key)
            if record is None:
                continue
            if now >= record.not_before:
                if record.locked:  # the lock-out is over: a fresh start
                    del self._records[key]
                continue
            what = "locked out" if record.locked else "backing off"
            return f"{key[0]} {key[1]} {what} for {record.not_before - now:.1f} s more"
        return None

    def failed(self, keys: Sequence[LoginKey], user: str) -> None:
        """Count a failed password check under each of ``keys``."""
        now = self._clock()
        if self._on_failure is not None:
            self._on_failure()
        if len(self._records) >= _MAX_RECORDS:
            self._forget_expired(now)
        locked: list[LoginKey] = []
        for key in keys:
            record = self._records.setdefault(key, _Record())
            if now >= record.not_before + self.lockout_s:  # failures long ago do not add up
                record.failures = 0
            record.failures += 1
            if record.failures >= self.failures_before_lockout:
                record.locked = True
                record.not_before = now + self.lockout_s
                locked.append(key)
                if self._on_lockout is not None:
                    self._on_lockout(key[0])
            else:
                backoff = BACKOFF_FIRST_S * 2 ** (record.failures - 1)
                record.not_before = now + min(backoff, self.lockout_s)
        if locked:  # one line per lock-out, however many keys it covers
            _logger.warning(
                "OPC-UA: logins from %s locked out for %.0f s after %d failed logins in a row "
                "(last as %r)", " and ".join(f"{kind} {value}" for kind, value in locked),
                self.lockout_s, self.failures_before_lockout, user)

    def succeeded(self, keys: Sequence[LoginKey]) -> None:
        for key in keys:
            self._records.pop(key, None)

    def _forget_expired(self, now: float) -> None:
        for key in [k for k, r in self._records.items() if r.locked and now >= r.not_before]:
            del self._records[key]
        while len(self._records) >= _MAX_RECORDS:  # still full: drop the oldest
            del self._records[next(iter(self._records))]

"""The login back-off and lock-out rules (gateway.opcua.logins), on a clock the test moves."""

from __future__ import annotations

import logging

import pytest

from gateway.opcua.logins import BACKOFF_FIRST_S, LoginGuard

ADDRESS = ("address", "10.0.0.7")
CERTIFICATE = ("certificate", "ab" * 32)
KEYS = [ADDRESS, CERTIFICATE]


class Clock:
    def __init__(self) -> None:
        self.now = 1000.0

    def __call__(self) -> float:
        return self.now


@pytest.fixture
def clock() -> Clock:
    return Clock()


def guard(clock: Clock, lockouts: list[str] | None = None) -> LoginGuard:
    return LoginGuard(3, 60.0, clock=clock,
                      on_lockout=(lockouts.append if lockouts is not None else None))


def test_each_failure_doubles_the_back_off(clock: Clock) -> None:
    logins = guard(clock)
    assert logins.refusal(KEYS) is None
    logins.failed(KEYS, "op")
    assert "backing off" in logins.refusal(KEYS)
    clock.now += BACKOFF_FIRST_S
    assert logins.refusal(KEYS) is None
    logins.failed(KEYS, "op")
    clock.now += BACKOFF_FIRST_S
    assert "backing off" in logins.refusal(KEYS)  # now 2 x the first back-off
    clock.now += BACKOFF_FIRST_S
    assert logins.refusal(KEYS) is None


def test_the_nth_failure_locks_out_once_and_the_lock_expires(
        clock: Clock, caplog: pytest.LogCaptureFixture) -> None:
    lockouts: list[str] = []
    logins = guard(clock, lockouts)
    with caplog.at_level(logging.WARNING, logger="gateway.opcua_server"):
        for _ in range(3):
            assert logins.refusal(KEYS) is None
            logins.failed(KEYS, "op")
            clock.now += 10.0  # past any back-off
    assert "locked out" in logins.refusal(KEYS)
    assert lockouts == ["address", "certificate"]
    assert len([r for r in caplog.records if "locked out" in r.getMessage()]) == 1
    clock.now += 60.0
    assert logins.refusal(KEYS) is None  # over: a fresh start
    logins.failed(KEYS, "op")
    assert "backing off" in logins.refusal(KEYS)


def test_either_key_holds_a_login(clock: Clock) -> None:
    logins = guard(clock)
    for _ in range(3):
        logins.failed([ADDRESS], "op")
        clock.now += 10.0
    # Another certificate from the locked address, the same certificate from elsewhere.
    assert logins.refusal([ADDRESS, ("certificate", "cd" * 32)]) is not None
    assert logins.refusal([("address", "10.0.0.8"), CERTIFICATE]) is None


def test_a_success_clears_and_failures_far_apart_do_not_add_up(clock: Clock) -> None:
    logins = guard(clock)
    logins.failed(KEYS, "op")
    clock.now += 10.0
    logins.failed(KEYS, "op")
    clock.now += 10.0
    logins.succeeded(KEYS)
    logins.failed(KEYS, "op")
    assert "backing off" in logins.refusal(KEYS)  # one failure, not three
    for _ in range(2):
        clock.now += 61.0 + 10.0  # longer apart than the lock-out
        logins.failed(KEYS, "op")
    clock.now += 10.0
    assert logins.refusal(KEYS) is None

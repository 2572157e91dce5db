"""Wait for a condition instead of sleeping a guessed time."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, Sequence
from typing import TypeVar

__all__ = ["wait_for_item", "wait_until", "wait_until_async"]

T = TypeVar("T")


def wait_until(condition: Callable[[], T], timeout_s: float, what: str,
               poll_s: float = 0.01) -> T:
    """``condition()``'s first truthy value; AssertionError naming ``what`` after ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


async def wait_until_async(condition: Callable[[], Awaitable[T]], timeout_s: float, what: str,
                           poll_s: float = 0.05) -> T:
    """:func:`wait_until` for a coroutine ``condition`` (the event loop runs meanwhile)."""
    deadline = time.monotonic() + timeout_s
    while True:
        value = await condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        await asyncio.sleep(poll_s)


def wait_for_item(items: Sequence[T], matches: Callable[[T], bool], timeout_s: float, what: str,
                  poll_s: float = 0.005) -> T:
    """The first item of ``items`` (a list another thread appends to) that ``matches``,
    looking at each item once; AssertionError naming ``what`` and the last item after
    ``timeout_s``."""
    deadline = time.monotonic() + timeout_s
    checked = 0
    while True:
        new = items[checked:]
        checked += len(new)
        for item in new:
            if matches(item):
                return item
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; "
                                 f"last: {items[-1] if items else None}")
        time.sleep(poll_s)

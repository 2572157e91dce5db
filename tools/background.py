"""A daemon thread that observes something until it is stopped (a context manager)."""

from __future__ import annotations

import threading
from typing import Self

__all__ = ["BackgroundThread"]


class BackgroundThread:
    """Runs :meth:`_run` in a daemon thread from :meth:`start` until :meth:`stop`;
    ``_run`` ends when ``self._stop`` is set. ``with`` starts and stops it."""

    join_s = 5.0  # how long stop() waits for the thread

    def __init__(self, name: str) -> None:
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=name)

    def _run(self) -> None:
        raise NotImplementedError

    def start(self) -> Self:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(self.join_s)

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

"""The PLC runtime's ADS state (port 851), as ReadState reports and WriteControl sets it.

TwinCAT's PLC runtime is RUN or STOP; WriteControl RUN starts its task, STOP
halts it (the variables keep their values), RESET halts it too and leaves it
in STOP until a RUN. The mock's task (``plc_mock.task.PlcTask``) waits while
the state is not RUN; listeners (the 0xF100 state notifications) hear every
change.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

from pyads import constants

__all__ = ["PlcRunState"]


class PlcRunState:
    """ADS state + device state of the PLC runtime, shared by the task and the server."""

    def __init__(self) -> None:
        self._state = constants.ADSSTATE_RUN
        self._device_state = 0
        self._changed = threading.Condition()
        self._listeners: list[Callable[[], None]] = []

    @property
    def ads_state(self) -> int:
        return self._state

    @property
    def device_state(self) -> int:
        return self._device_state

    @property
    def running(self) -> bool:
        return self._state == constants.ADSSTATE_RUN

    def on_change(self, listener: Callable[[], None]) -> None:
        """Call ``listener()`` after every change of state (from the changing thread)."""
        self._listeners.append(listener)

    def set(self, ads_state: int, device_state: int = 0) -> None:
        with self._changed:
            changed = (ads_state, device_state) != (self._state, self._device_state)
            self._state, self._device_state = ads_state, device_state
            self._changed.notify_all()
        if changed:
            for listener in self._listeners:
                listener()

    def wait_running(self, stop: threading.Event, poll_s: float = 0.05) -> None:
        """Block until the state is RUN or ``stop`` is set (checked every ``poll_s``)."""
        with self._changed:
            while not self.running and not stop.is_set():
                self._changed.wait(poll_s)

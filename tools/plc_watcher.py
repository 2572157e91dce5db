"""An independent pyads client of what reaches the PLC (GVL_CDPR and GVL_IO symbols).

- :class:`PlcWatcher` samples the PLC every few ms in a thread, as :class:`PlcView` s;
- :meth:`PlcWatcher.press_reset`, :func:`proceed_after_reset`: the operator's reset button;
- :func:`read_gateway_status`: one read of ``stGateway``, its raw fields;
- :func:`lag_samples`: how far the verdict trails the newest sample.

The bytes of ST_GatewayStatus are taken apart with the layout's raw struct
(``gateway.plc.layout``, whose own test pins it to docs/INTERFACES.md), without its
range checks: an observer reports what the PLC holds, whatever it is. Nothing else
of ``gateway`` is used.
"""

from __future__ import annotations

import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import pyads

from gateway.plc.layout import GATEWAY_STATUS, GATEWAY_STATUS_SIZE, GATEWAY_STATUS_STRUCT
from tools.background import BackgroundThread
from tools.waiting import wait_for_item

__all__ = ["CALIBRATING", "FAULT", "MONITORING", "OFFLINE", "UPDATING", "PlcView", "PlcWatcher",
           "lag_samples", "proceed_after_reset", "read_gateway_status"]

OFFLINE, CALIBRATING, MONITORING, UPDATING, FAULT = range(5)  # E_DetectorState


def read_gateway_status(plc: pyads.Connection) -> tuple[int, int, int, int, int, float]:
    """(nHeartbeat, nEvaluatedSeq, bAnomaly, bSafeToProceed, eState, fRelDistance) as the
    PLC holds them now (flags as the bytes 0/1 they are on the wire)."""
    raw = bytes(plc.read_by_name(GATEWAY_STATUS, pyads.PLCTYPE_BYTE * GATEWAY_STATUS_SIZE))
    return GATEWAY_STATUS_STRUCT.unpack(raw)


def lag_samples(view: PlcView) -> int:
    """``nSampleCount - nEvaluatedSeq`` as a signed number: the two are read one after the
    other, so a write in between can make the verdict look newer than the count (< 0)."""
    return (view.sample_count - view.evaluated_seq + 2**31) % 2**32 - 2**31


@dataclass(frozen=True)
class PlcView:
    """What the PLC held at one moment, read by the independent client."""

    wall_s: float
    sample_count: int
    heartbeat: int
    evaluated_seq: int
    anomaly: bool
    safe: bool
    state: int
    relative_distance: float
    may_proceed: bool
    reason: int
    at_stop: bool | None = None  # read only by watchers that need it
    stop_id: int | None = None

    @property
    def plc_s(self) -> float:
        """PLC time: nSampleCount at 100 samples/s."""
        return self.sample_count / 100.0


class PlcWatcher(BackgroundThread):
    """Reads count, stGateway, bMayProceed and eGateReason every ``period_s`` in a thread
    (one ADS sum-free read each: four plain reads; the mock serves many clients).
    Read errors (PLC down) are recorded as gaps, never raised."""

    def __init__(self, ams_net_id: str, ip: str, period_s: float = 0.005) -> None:
        self.ams_net_id, self.ip, self.period_s = ams_net_id, ip, period_s
        self.views: list[PlcView] = []
        self.errors = 0
        self.error_times: list[float] = []  # when this client's own reads failed
        super().__init__("plc-watcher")
        self._resets: queue.SimpleQueue[threading.Event] = queue.SimpleQueue()

    def _connect(self) -> pyads.Connection:
        plc = pyads.Connection(self.ams_net_id, 851, self.ip)
        plc.open()
        plc.set_timeout(1000)
        return plc

    def look(self, plc: pyads.Connection) -> PlcView:
        count = plc.read_by_name("GVL_CDPR.nSampleCount", pyads.PLCTYPE_UDINT)
        hb, seq, anomaly, safe, state, distance = read_gateway_status(plc)
        may = plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL)
        reason = plc.read_by_name("GVL_CDPR.eGateReason", pyads.PLCTYPE_INT)
        return PlcView(time.monotonic(), count, hb, seq, bool(anomaly), bool(safe), state,
                       distance, bool(may), reason)

    def _run(self) -> None:
        plc = None
        while not self._stop.is_set():
            try:
                if plc is None:
                    plc = self._connect()
                self.views.append(self.look(plc))
                while not self._resets.empty():
                    pressed = self._resets.get()
                    plc.write_by_name("GVL_IO.bReset", True, pyads.PLCTYPE_BOOL)
                    time.sleep(0.05)
                    plc.write_by_name("GVL_IO.bReset", False, pyads.PLCTYPE_BOOL)
                    pressed.set()
            except (pyads.ADSError, OSError, RuntimeError):
                self.errors += 1
                self.error_times.append(time.monotonic())
                if plc is not None:
                    try:
                        plc.close()
                    except (pyads.ADSError, OSError, RuntimeError):
                        pass
                plc = None
                self._stop.wait(0.05)
                continue
            self._stop.wait(self.period_s)
        if plc is not None:
            try:
                plc.close()
            except (pyads.ADSError, OSError, RuntimeError):
                pass

    def press_reset(self, timeout_s: float = 10.0) -> None:
        """The operator's reset button (GVL_IO.bReset rising edge, held 50 ms), as an HMI
        would press it, on this watcher's own connection: a second connection of this
        process would delete the AdsLib route to the PLC when it closes (pyads on Linux),
        under this one's reads."""
        pressed = threading.Event()
        self._resets.put(pressed)
        if not pressed.wait(timeout_s):
            raise AssertionError(f"reset not pressed within {timeout_s} s (PLC unreachable?)")

    def latest(self) -> PlcView | None:
        return self.views[-1] if self.views else None

    def since(self, wall_s: float) -> list[PlcView]:
        return [v for v in list(self.views) if v.wall_s >= wall_s]

    def wait_for(self, predicate: Callable[[PlcView], bool], timeout_s: float, what: str,
                 after_s: float = 0.0) -> PlcView:
        """The first view (at or after ``after_s``) for which ``predicate`` holds."""
        return wait_for_item(self.views, lambda v: v.wall_s >= after_s and predicate(v),
                             timeout_s, what)


def proceed_after_reset(plc: PlcWatcher, timeout_s: float) -> PlcView:
    """Wait for a safe verdict, press reset if a fault latched (start-up stalls on a loaded
    machine can trip the 300 ms heartbeat), and wait for bMayProceed."""
    deadline = time.monotonic() + timeout_s
    plc.wait_for(lambda v: v.safe, timeout_s, "a safe verdict")
    while True:
        view = plc.latest()
        if view.may_proceed:
            return view
        if view.reason >= 10:
            plc.press_reset()
        assert time.monotonic() < deadline, f"no bMayProceed: {view}"
        time.sleep(0.3)

"""Per-stop models on a multi-stop toolpath, over real ADS (in-process gateway).

The mock PLC replays with its toolpath resting at stop 1, so the toolpath's
stops are played here by a GVL_CDPR-like PLC on pyads's own ADS server
(real ADS/AMS over loopback TCP, as in tests/gateway/plc): a producer thread
runs 4 PLC cycles every 10 ms (4x) with simulated torques and moves the
platform stop 1 -> 2 -> 1. The gateway is :func:`run_gateway` in this
process with ``speed=4``; every write it makes is observed.
"""

from __future__ import annotations

import asyncio
import struct
import threading
import time

import numpy as np
import pytest
from pyads import constants
from pyads.testserver import AdsTestServer, AdvancedHandler, PLCVariable
from pyads.testserver.handler import AmsResponseData

from gateway.config import GatewayConfig
from gateway.plc.layout import (
    AT_STOP,
    GATEWAY_STATUS,
    RING_LENGTH,
    SAMPLE_COUNT,
    SAMPLE_DTYPE,
    STOP_ID,
    TORQUE_BUFFER,
)
from gateway.runtime import model_path, run_gateway
from gateway.status import DetectorState

pytestmark = pytest.mark.slow  # real time against subprocesses and servers

SPEED = 4
CALIBRATION_S = 4.0


class _Handler(AdvancedHandler):
    """AdvancedHandler closer to TwinCAT: unknown addresses get ADS error 0x702 (the
    stock one hangs up), and a sum read resolves each sub-read on its own, by handle
    (``ADSIGRP_SYM_VALBYHND``, how the gateway polls) or by address, with an error
    code per sub-read (the stock one knows no handles there)."""

    def handle_request(self, request):
        state = struct.pack("<H", struct.unpack("<H", request.ams_header.state_flags)[0] | 1)
        data = bytes(request.ams_header.data)
        command = struct.unpack("<H", request.ams_header.command_id)[0]
        if (command == constants.ADSCOMMAND_READWRITE
                and struct.unpack_from("<I", data)[0] == constants.ADSIGRP_SUMUP_READ):
            return AmsResponseData(state, bytes(4), self._sum_read(data))
        try:
            return super().handle_request(request)
        except KeyError:
            return AmsResponseData(state, bytes(4), struct.pack("<II", 0x702, 0))

    def _sum_read(self, data: bytes) -> bytes:
        count = struct.unpack_from("<I", data, 4)[0]
        results, values = [], []
        for i in range(count):
            group, offset, size = struct.unpack_from("<III", data, 16 + 12 * i)
            try:
                var = (self.get_variable_by_handle(offset)
                       if group == constants.ADSIGRP_SYM_VALBYHND
                       else self.get_variable_by_indices(group, offset))
            except KeyError:
                results.append(0x702)
                values.append(bytes(size))
            else:
                results.append(0)
                values.append(var.value[:size].ljust(size, b"\0"))
        read_data = struct.pack(f"<{count}I", *results) + b"".join(values)
        return struct.pack("<II", 0, len(read_data)) + read_data


class ToolpathPlc:
    """GVL_CDPR on an AdsTestServer, fed at ``SPEED`` x 100 samples/s by a thread."""

    def __init__(self, ip: str, torque: np.ndarray) -> None:
        self.torque = torque.astype(np.float32)
        self.ring = np.zeros(RING_LENGTH, dtype=SAMPLE_DTYPE)
        self.count = 0
        self.handler = _Handler()
        self.vars = {}
        for name, value, ads_type, type_name in (
            (SAMPLE_COUNT, bytes(4), constants.ADST_UINT32, "UDINT"),
            (TORQUE_BUFFER, bytes(self.ring.nbytes), constants.ADST_BIGTYPE,
             "ARRAY [0..511] OF ST_TorqueSample"),
            (AT_STOP, b"\x00", constants.ADST_BIT, "BOOL"),
            (STOP_ID, bytes(2), constants.ADST_UINT16, "UINT"),
            (GATEWAY_STATUS, bytes(16), constants.ADST_BIGTYPE, "ST_GatewayStatus"),
        ):
            self.vars[name] = PLCVariable(name, value, ads_type, type_name)
            self.handler.add_variable(self.vars[name])
        self.server = AdsTestServer(handler=self.handler, ip_address=ip, logging=False)
        self.server.server.listen(5)
        self.server.start()
        self.plan: list[tuple[float, bool, int]] = []  # (until PLC s, at stop, stop id)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def play(self, plan: list[tuple[float, bool, int]]) -> None:
        self.plan = list(plan)
        self._thread.start()

    @property
    def plc_s(self) -> float:
        return self.count / 100.0

    def _run(self) -> None:
        next_s = time.monotonic()
        while not self._stop.is_set() and self.plan:
            for _ in range(SPEED):
                while self.plan and self.plc_s >= self.plan[0][0]:
                    self.plan.pop(0)
                if not self.plan:
                    break
                _, at_stop, stop_id = self.plan[0]
                k = self.count
                slot = k % RING_LENGTH
                self.ring[slot] = (k, 133_000_000_000_000_000 + k * 100_000,
                                   self.torque[k % len(self.torque)])
                self.vars[TORQUE_BUFFER].value = self.ring.tobytes()
                self.count += 1
                self.vars[SAMPLE_COUNT].value = struct.pack("<I", self.count)
                self.vars[AT_STOP].value = bytes([at_stop])
                self.vars[STOP_ID].value = struct.pack("<H", stop_id if at_stop else 0)
            next_s += 0.01
            time.sleep(max(0.0, next_s - time.monotonic()))

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(5)
        self.server.close()
        self.server.join(timeout=2)


def _config(ip: str, port: int, models) -> GatewayConfig:
    return GatewayConfig.model_validate({
        "opcua": {"endpoint": f"opc.tcp://{ip}:{port}/cdpr-gateway",
                  "allow_insecure_read": True, "security_policies": []},
        "detector": {"calibration_s": CALIBRATION_S},
        "robots": [{"name": "cdpr1", "ip": ip}],
        "metrics": {"enabled": False},
        "models": {"directory": str(models)},
    })


async def _run_for(config, plc: ToolpathPlc, run_plc_s: float, timeout_s: float, plan=None):
    """Run the gateway for ``run_plc_s`` of PLC time after it has started (its OPC-UA server
    takes seconds); ``plan`` starts playing then. Returns the writes (PLC s, status)."""
    writes, robots, start = [], [], []
    stop = asyncio.Event()

    def started(runtimes) -> None:
        robots.extend(runtimes)
        start.append(plc.plc_s)
        if plan is not None:
            plc.play(plan)

    async def stopper():
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and (not start or plc.plc_s < start[0] + run_plc_s):
            await asyncio.sleep(0.05)
        stop.set()

    task = asyncio.create_task(stopper())
    await run_gateway(config, stop=stop, speed=SPEED,
                      on_write=lambda robot, record, status: writes.append((plc.plc_s, status)),
                      on_started=started)
    await task
    return writes, robots[0], start[0]


def _during(writes, start_s: float, end_s: float):
    return [status for t, status in writes if start_s <= t < end_s]


async def test_each_stop_gets_its_model_and_a_restart_reloads_and_trusts_them(
        calm_torques, tmp_path, addresses):
    next_address, free_port = addresses
    ip = next_address()
    models = tmp_path / "models"
    config = _config(ip, free_port(ip), models)
    plc = ToolpathPlc(ip, calm_torques.torque)
    try:
        # stop 1 (calibrate, monitor), move, stop 2 (calibrate, monitor), move, stop 1 again
        plan = [(9.0, True, 1), (10.0, False, 0), (19.0, True, 2), (20.0, False, 0),
                (600.0, True, 1)]  # rests at stop 1 through the restart, however long
        writes, robot, _ = await _run_for(config, plc, 27.0, timeout_s=60, plan=plan)
        at_one = _during(writes, 6.0, 9.0)
        assert at_one and at_one[-1].safe_to_proceed and at_one[-1].stop_id == 1
        moving = _during(writes, 9.3, 10.0)
        assert moving and all(s.state == DetectorState.OFFLINE and not s.safe_to_proceed
                              for s in moving)
        at_two = _during(writes, 10.3, 19.0)  # a write period after the arrival
        assert at_two[0].state == DetectorState.CALIBRATING and not at_two[0].safe_to_proceed
        assert at_two[-1].safe_to_proceed and at_two[-1].stop_id == 2
        back = _during(writes, 20.3, 27.0)
        assert not back[0].safe_to_proceed and back[-1].safe_to_proceed  # refill, then safe
        assert robot.pipeline.model_updates == 2  # one calibration per stop, none on return
        for stop_id in (1, 2):
            assert model_path(models, "cdpr1", stop_id).is_file()

        writes, robot, started = await _run_for(config, plc, 20.0, timeout_s=60)
        assert sorted(robot.pipeline.stops) == [1, 2]
        assert not robot.pipeline.stops[1].on_probation  # checked at stop 1, trusted
        assert robot.pipeline.stops[2].on_probation  # not visited since: not trusted yet
        assert robot.pipeline.model_updates == 0
        first_safe = next(t for t, s in writes if s.safe_to_proceed)
        assert first_safe - started >= CALIBRATION_S  # refill + probation before "safe"
    finally:
        plc.close()

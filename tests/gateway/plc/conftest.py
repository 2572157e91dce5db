"""A GVL_CDPR-like PLC on pyads's own ADS server, in the test process.

``pyads.testserver.AdsTestServer`` with ``AdvancedHandler`` is a real ADS/AMS
server over TCP on loopback; the gateway's link talks to it exactly as to a
TwinCAT runtime. :class:`FakePlc` fills its ring buffer the way the PLC task
does (slot = nSeq MOD 512, then nSampleCount), and can restart, do an online
change (bump ADSIGRP_SYM_VERSION) or leave RUN. Addresses 127.0.0.60..79
keep clear of the other test suites' mock PLCs.
"""

from __future__ import annotations

import collections
import struct

import numpy as np
import pytest
from pyads import constants
from pyads.testserver import AdsTestServer, AdvancedHandler, PLCVariable
from pyads.testserver.handler import AmsResponseData

from gateway.plc.layout import (
    AT_STOP,
    GATEWAY_STATUS,
    RING_LENGTH,
    SAMPLE_COUNT,
    SAMPLE_DTYPE,
    STOP_ID,
    TORQUE_BUFFER,
)
from tools import addresses

_ADDRESSES = addresses.cycle(60, 75)  # 77, 78: test_against_mock
DC_TICKS_PER_SAMPLE = 100_000  # 10 ms in 100 ns units


class _StateHandler(AdvancedHandler):
    """AdvancedHandler made closer to TwinCAT where the gateway relies on it.

    - its ADS state can be set (the stock one always says RUN);
    - unknown addresses get ADS error 0x702 (the stock one drops the connection);
    - a sum read resolves every sub-read on its own, by index group/offset or by
      handle (``ADSIGRP_SYM_VALBYHND``), with an error code per sub-read (the stock
      one knows no handles there and fails the whole request);
    - with ``version_in_sum_read = False`` the symbol version is refused inside a
      sum read (0x702), as the mock PLC does; plain reads still serve it;
    - ``invalid_handles``: handles answered with 0x710 (what TwinCAT does with a
      handle an online change invalidated), until the next handle is created;
    - ``commands`` counts the requests by ADS command id.
    """

    ads_state = constants.ADSSTATE_RUN
    version_in_sum_read = True

    def __init__(self) -> None:
        super().__init__()
        self.commands: collections.Counter[int] = collections.Counter()
        self.invalid_handles: set[int] = set()

    def handle_request(self, request):
        command = struct.unpack("<H", request.ams_header.command_id)[0]
        self.commands[command] += 1
        state = struct.pack("<H", struct.unpack("<H", request.ams_header.state_flags)[0] | 1)
        if command == constants.ADSCOMMAND_READWRITE:
            data = bytes(request.ams_header.data)
            group = struct.unpack_from("<I", data)[0]
            if group == constants.ADSIGRP_SUMUP_READ:
                return AmsResponseData(state, bytes(4), self._sum_read(data))
            if group == constants.ADSIGRP_SYM_HNDBYNAME:
                self.invalid_handles.clear()  # a new session resolves its symbols again
        try:
            response = super().handle_request(request)
        except KeyError:
            return AmsResponseData(state, bytes(4), struct.pack("<II", 0x702, 0))
        if command == constants.ADSCOMMAND_READSTATE:
            data = bytes(response.data[:4]) + struct.pack("<HH", self.ads_state, 0)
            response = response._replace(data=data)
        return response

    def _sum_read(self, data: bytes) -> bytes:
        _group, count, _read_length, _write_length = struct.unpack_from("<IIII", data)
        results, values = [], []
        for i in range(count):
            group, offset, size = struct.unpack_from("<III", data, 16 + 12 * i)
            code, value = self._sub_read(group, offset)
            results.append(code)
            values.append(value[:size] if code == 0 else bytes(size))
        read_data = struct.pack(f"<{count}I", *results) + b"".join(values)
        return struct.pack("<II", 0, len(read_data)) + read_data

    def _sub_read(self, group: int, offset: int) -> tuple[int, bytes]:
        try:
            if group == constants.ADSIGRP_SYM_VALBYHND:
                if offset in self.invalid_handles:
                    return 0x710, b""
                return 0, self.get_variable_by_handle(offset).value
            if group == constants.ADSIGRP_SYM_VERSION and not self.version_in_sum_read:
                return 0x702, b""
            return 0, self.get_variable_by_indices(group, offset).value
        except KeyError:
            return 0x702, b""


class FakePlc:
    """GVL_CDPR on an AdsTestServer; call :meth:`produce` to run PLC cycles."""

    def __init__(
        self,
        ip: str,
        *,
        ring_size: int = RING_LENGTH * SAMPLE_DTYPE.itemsize,
        serve_symbol_version: bool = True,
        version_in_sum_read: bool = True,
    ):
        self.ip = ip
        self.ams_net_id = f"{ip}.1.1"
        self.handler = _StateHandler()
        self.handler.version_in_sum_read = version_in_sum_read
        self.ring = np.zeros(RING_LENGTH, dtype=SAMPLE_DTYPE)
        self.sample_count = 0
        self.dc_base = 133_000_000_000_000_000  # some day in 2022, 100 ns since 1601
        self._vars = {}
        for name, value, ads_type, type_name in (
            (SAMPLE_COUNT, bytes(4), constants.ADST_UINT32, "UDINT"),
            (TORQUE_BUFFER, bytes(ring_size), constants.ADST_BIGTYPE,
             "ARRAY [0..511] OF ST_TorqueSample"),
            (AT_STOP, b"\x01", constants.ADST_BIT, "BOOL"),
            (STOP_ID, struct.pack("<H", 1), constants.ADST_UINT16, "UINT"),
            (GATEWAY_STATUS, bytes(16), constants.ADST_BIGTYPE, "ST_GatewayStatus"),
            ("GVL_CDPR.bMayProceed", b"\x00", constants.ADST_BIT, "BOOL"),
        ):
            self._vars[name] = PLCVariable(name, value, ads_type, type_name)
            self.handler.add_variable(self._vars[name])
        self.symbol_version = PLCVariable(
            "SymbolVersion", b"\x01", constants.ADST_UINT8, "USINT",
            index_group=constants.ADSIGRP_SYM_VERSION, index_offset=0,
        )
        if serve_symbol_version:
            self.handler.add_variable(self.symbol_version)
        self.server = AdsTestServer(handler=self.handler, ip_address=ip, logging=False)

    @staticmethod
    def torque_for(seq: np.ndarray) -> np.ndarray:
        """Deterministic float32-exact torques of sample ``seq`` (n x 4)."""
        seq = np.asarray(seq, dtype=np.float64)
        return np.stack([seq % 1000 / 8 + m for m in range(4)], axis=1).astype(np.float32)

    def start(self) -> FakePlc:
        # AdsTestServer only listens once its thread runs; listen now, so a
        # client connecting right after start() is not refused.
        self.server.server.listen(5)
        self.server.start()
        return self

    def stop(self) -> None:
        self.server.close()
        self.server.join(timeout=2)

    def produce(self, n: int) -> None:
        """Run ``n`` PLC cycles: write samples into the ring, then publish the count."""
        seq = (np.arange(n, dtype=np.uint64) + self.sample_count) % 2**32
        slots = seq % RING_LENGTH
        self.ring["seq"][slots] = seq
        self.ring["dc_time"][slots] = self.dc_base + seq * DC_TICKS_PER_SAMPLE
        self.ring["torque_nm"][slots] = self.torque_for(seq)
        self._vars[TORQUE_BUFFER].value = self.ring.tobytes()
        self.sample_count = int((self.sample_count + n) % 2**32)
        self._vars[SAMPLE_COUNT].value = struct.pack("<I", self.sample_count)

    def jump_to(self, sample_count: int) -> None:
        """Pretend the PLC has run for ``sample_count`` samples (ring empty)."""
        self.sample_count = sample_count

    def restart(self) -> None:
        """PLC cold start: zeroed variables, new time base, counting from 0."""
        self.ring[:] = np.zeros(RING_LENGTH, dtype=SAMPLE_DTYPE)
        self.sample_count = 0
        self.dc_base += 7_777_777
        self._vars[TORQUE_BUFFER].value = self.ring.tobytes()
        self._vars[SAMPLE_COUNT].value = bytes(4)

    def online_change(self) -> None:
        """The PLC's symbols rebuilt: the symbol version goes up (handles kept here, so
        that the version check is what a test of it sees)."""
        self.symbol_version.value = bytes([(self.symbol_version.value[0] + 1) % 256])

    def invalidate_handles(self) -> None:
        """An online change that leaves the symbol version alone, as TwinCAT does on
        port 851: reads by the handles resolved so far fail until new ones are made."""
        self.handler.invalid_handles = {var.handle for var in self.handler._data.values()}

    def set_stop(self, at_stop: bool, stop_id: int) -> None:
        self._vars[AT_STOP].value = bytes([at_stop])
        self._vars[STOP_ID].value = struct.pack("<H", stop_id)

    def value(self, name: str) -> bytes:
        return self._vars[name].value


@pytest.fixture
def plc_address() -> str:
    return next(_ADDRESSES)


@pytest.fixture
def make_plc():
    """Factory of FakePlc (not started); every one made is stopped at teardown."""
    made = []

    def make(ip: str, **kwargs) -> FakePlc:
        made.append(FakePlc(ip, **kwargs))
        return made[-1]

    yield make
    for plc in made:
        plc.stop()


@pytest.fixture
def fake_plc(make_plc, plc_address):
    return make_plc(plc_address).start()

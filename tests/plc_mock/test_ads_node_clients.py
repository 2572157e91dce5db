"""Independent ADS clients against `cdpr-plc-mock serve`: npm ``ads-client`` 2.1 and 1.14.

Each client runs with its own defaults (what it does at connect: TwinCAT
system state, PLC state and symbol version notifications, upload info) and
connects directly to the mock's AMS/TCP port as to a router, with its own
AMS address given (``localAmsNetId`` / ``localAdsPort``, as for any client
without a local router). Script: ``tests/node/ads_client.js`` (the major given).
Expected values come from the recording the mock replays and the ST sources' own
types, and are read back with pyads.
Addresses 127.0.0.170..184.
"""

from __future__ import annotations

import pyads
import pytest

from gateway.plc.layout import GATEWAY_STATUS_STRUCT
from plc_mock.plc import DEFAULT_PROJECT_DIR
from plc_mock.task import dc_time_100ns
from tools import addresses, node_clients

pytestmark = [pytest.mark.slow, pytest.mark.timeout(300)]

_ADDRESSES = addresses.cycle(170, 184)
MAJORS = {"ads-client 2.1": 2, "ads-client 1.14": 1}
ROWS = 60_000  # 10 min of replay: the mock outlives every test
GATEWAY = {"nHeartbeat": 7, "nEvaluatedSeq": 123, "bAnomaly": True, "bSafeToProceed": False,
           "eState": 2, "fRelDistance": 0.75}


@pytest.fixture(scope="module")
def st_types():
    """The ST sources' GVL layouts, as the executor reads them."""
    from plc_mock.st import load_project

    layouts = {name: layout for name, (layout, _groups)
               in load_project(DEFAULT_PROJECT_DIR).gvl_layouts.items()}
    return layouts


@pytest.fixture
def running(mock_plc_recording, mock_plc_start, mock_plc_connect):
    """(recording, mock, pyads connection) of a mock replaying a fresh recording."""
    node_clients.require()
    recording = mock_plc_recording(ROWS)
    mock = mock_plc_start(["--recording", str(recording.path)], ip=next(_ADDRESSES))
    return recording, mock, mock_plc_connect(mock)


def run_client(major: int, mock, step: str, timeout: float = 90.0, **args) -> dict:
    """Run the client script with ads-client ``major``; its JSON result (after checking
    its default connect)."""
    out = node_clients.run("ads_client.js", {
        "major": major, "ip": mock.ip, "amsNetId": mock.ams_net_id,
        "localAmsNetId": "127.0.0.1.1.1", "localAdsPort": 32750, "step": step, **args,
    }, timeout=timeout)
    # What the client set up at connect, with no setting switched off.
    assert out["connected"] is True
    assert out["plcRuntimeState"] == "Run"      # from its 0xF100 read / notification
    assert out["symbolVersion"] == 1            # from its 0xF008 read / notification
    assert out["deviceName"] == "Plc30 App"
    return out


@pytest.mark.parametrize("major", MAJORS.values(), ids=MAJORS.keys())
def test_reads_writes_and_decodes_by_name(major, running, st_types, mock_plc_as_reported):
    recording, mock, plc = running
    slot = 3
    out = run_client(major, mock, "access", slot=slot, gateway=GATEWAY)
    result = out["result"]

    symbols = plc.get_all_symbols()
    assert out["uploadInfo"]["symbolCount"] == len(symbols)
    assert result["sampleCount"] > slot

    # ST_TorqueSample decoded by name: the replayed row as the drives report it, and its DC time
    sample = result["torqueSample"]
    assert sample["nSeq"] == slot
    assert int(sample["nDcTime"]) == dc_time_100ns(recording.start) + slot * 100_000
    reported = mock_plc_as_reported(plc, recording.torque[slot:slot + 1])[0]
    # (the ST's float32 arithmetic may differ in the last bit from the scale's)
    assert sample["afTorque"] == pytest.approx(reported.tolist(), abs=1e-6)

    # ST_GatewayStatus written by name, read back by the client and by pyads
    enum_of_state = st_types["GVL_CDPR"].by_lower["stgateway"].type.by_lower["estate"].type
    state_name = next(name for name, value in enum_of_state.members.items() if value == 2)
    assert result["gateway"] == {**GATEWAY, "eState": {"name": state_name, "value": 2}}
    raw = bytes(plc.read_by_name("GVL_CDPR.stGateway", pyads.PLCTYPE_BYTE * 16))
    assert GATEWAY_STATUS_STRUCT.unpack(raw) == (7, 123, 1, 0, 2, 0.75)

    # handle with TwinCAT 3's extended answer, value read by it
    assert result["handle"] == {"size": 16, "dataType": "ST_GatewayStatus"}
    assert bytes.fromhex(result["rawByHandle"]) == raw

    # enum decoded by name: the members the ST source declares, in order
    reasons = st_types["GVL_CDPR"].by_lower["egatereason"].type
    assert result["eGateReasonType"] == list(reasons.members)

    # errors as TwinCAT returns them
    assert result["refusedWrite"] == 0x704
    assert result["unknownSymbol"] == 0x710
    assert plc.read_by_name("GVL_CDPR.bMayProceed", pyads.PLCTYPE_BOOL) is False


@pytest.mark.parametrize("major", MAJORS.values(), ids=MAJORS.keys())
def test_write_control_stops_and_restarts_the_plc(major, running):
    _recording, mock, plc = running
    out = run_client(major, mock, "control", stoppedMs=500)
    result = out["result"]
    assert result["afterStop"] == "Stop"
    assert result["stoppedAdvance"] == 0          # no cycle ran while stopped
    assert result["afterStart"] == "Run"
    assert result["runningAdvance"] > 0           # the task runs again
    # the 0xF100 notification (ADS state, device state) reported both changes
    assert result["stateNotifications"][-2:] == [pyads.ADSSTATE_STOP, pyads.ADSSTATE_RUN]
    assert plc.read_state() == (pyads.ADSSTATE_RUN, 0)


@pytest.mark.parametrize("major", MAJORS.values(), ids=MAJORS.keys())
def test_on_change_notifications_of_the_sample_count(major, running):
    _recording, mock, _plc = running
    out = run_client(major, mock, "notify", seconds=10, timeout=120)
    values = out["result"]["values"]
    # every cycle's new count, in order, none lost, repeated or merged (on change, cycle
    # time 0: one notification per PLC cycle); at least a second's worth of cycles
    assert len(values) >= 100, values
    assert values == list(range(values[0], values[0] + len(values)))
    rate = len(values) / out["result"]["elapsed"]  # reported, not judged: it is a timing
    print(f"ads-client {major}: {len(values)} notifications in {out['result']['elapsed']:.1f} s"
          f" = {rate:.1f}/s")

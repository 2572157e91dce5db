"""The mock's EL7211 torque path: counts as the drive reports them, and the ST's scaling back."""

from __future__ import annotations

import math
import struct

import pytest

from plc_mock.replay import Replay, TorqueFeed, TorqueScale, TorqueSourceError

AM8112 = TorqueScale(4.5, 0.081)


def test_a_count_is_a_thousandth_of_the_rated_current_times_the_torque_constant():
    assert AM8112.nm_per_count == pytest.approx(0.3645e-3)
    assert AM8112.counts(0.72) == 1975 and AM8112.counts(-0.5) == -1372
    assert AM8112.newton_metres(1000) == pytest.approx(0.3645)
    # nearest count: never more than half a count away
    for torque in (0.50, 0.5001, 0.61234, 0.72):
        assert abs(AM8112.newton_metres(AM8112.counts(torque)) - torque) <= \
            AM8112.nm_per_count / 2


def test_the_int_saturates_and_a_nan_is_refused():
    assert AM8112.counts(1e6) == 32767 and AM8112.counts(-1e6) == -32768
    assert AM8112.counts(math.inf) == 32767 and AM8112.counts(-math.inf) == -32768
    with pytest.raises(ValueError, match="NaN"):
        AM8112.counts(math.nan)


def test_replay_writes_the_counts_and_the_program_records_newton_metres(project_runtime):
    plc = project_runtime
    feed = TorqueFeed.from_array([[0.72, 0.50, 0.68, 0.57], [1e6, -1e6, 0.0, 0.6]])
    replay = Replay(plc, feed, lambda k: k * 100_000)
    scale = TorqueScale.of(plc)
    assert replay(0) and replay(1)
    assert plc.get("GVL_IO.aiTorqueRaw") == [32767, -32768, 0, scale.counts(0.6)]
    ring = plc.read_bytes("GVL_CDPR.aTorqueBuffer")
    _, _, *first = struct.unpack_from("<IQ4f", ring, 0)
    assert first == pytest.approx([scale.newton_metres(scale.counts(v))
                                   for v in (0.72, 0.50, 0.68, 0.57)], abs=1e-6)
    assert replay(2) is False                            # the feed ended


def test_replay_refuses_a_nan_row(project_runtime):
    feed = TorqueFeed.from_array([[0.72, math.nan, 0.68, 0.57]])
    replay = Replay(project_runtime, feed, lambda k: k * 100_000)
    with pytest.raises(TorqueSourceError, match="torque row 0: a NaN torque"):
        replay(0)


@pytest.fixture
def project_runtime():
    from plc_mock.plc import DEFAULT_PROJECT_DIR, place_platform_at_stop_1
    from plc_mock.st import load_project

    runtime = load_project(DEFAULT_PROJECT_DIR).instantiate(programs=["MAIN"])
    place_platform_at_stop_1(runtime)
    return runtime

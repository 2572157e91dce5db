"""Fault: the detector's fit worker process dies (SIGKILL), idle and in the middle of a fit.

The gateway runs every GMM fit in one worker process (``ProcessPoolExecutor``).
Here that worker is killed twice: first while idle, before the first
calibration (the pool is broken when the calibration is submitted), then the
replacement worker right after the calibration fit was handed to it. The
gateway must survive both, name each in the log, stay not safe (CALIBRATING)
until a model is really calibrated, and then reach safe and release the gate.
"""

from __future__ import annotations

import os
import signal

import pytest

from plc_mock.process import start_mock
from tools.gateway_process import GatewayProcess, write_gateway_config
from tools.plc_watcher import CALIBRATING, PlcWatcher, proceed_after_reset
from tools.waiting import wait_until

pytestmark = [pytest.mark.slow, pytest.mark.timeout(150)]


def fit_workers(parent_pid: int) -> list[int]:
    """Child processes of ``parent_pid`` that are multiprocessing spawn workers."""
    workers = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat", encoding="ascii") as stat:
                ppid = int(stat.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as cmdline:
                command = cmdline.read()
        except (OSError, ValueError, IndexError):
            continue
        if ppid == parent_pid and b"spawn_main" in command:
            workers.append(int(entry))
    return workers


def test_fit_worker_killed_idle_and_mid_fit(calm, tmp_path, next_ip) -> None:
    ip = next_ip()
    config = write_gateway_config(tmp_path, plc_ip=ip, ams_net_id=f"{ip}.1.1", opcua_ip=ip)
    with GatewayProcess("--config", str(config)) as gateway:
        gateway.wait_for_line("event=robot_start", timeout_s=90)
        first = wait_until(lambda: fit_workers(gateway.pid), 30, "the fit worker process")
        for pid in first:
            os.kill(pid, signal.SIGKILL)
        with start_mock(["--recording", str(calm), "--ip", ip, "--loop"]) as mock, \
                PlcWatcher(mock.ams_net_id, ip) as plc:
            gateway.wait_for_line("event=fit_worker_failed .*action=new_worker_process", 30)
            fit_line = gateway.wait_for_line(r"event=calibration_fit robot=cdpr1", 10)
            second = wait_until(lambda: [p for p in fit_workers(gateway.pid) if p not in first],
                                10, "the replacement fit worker")
            for pid in second:
                os.kill(pid, signal.SIGKILL)
            gateway.wait_for_line("event=calibration_worker_failed .*action=fit_in_process", 30)
            gateway.wait_for_line("event=calibrated robot=cdpr1", 30)
            safe = proceed_after_reset(plc, 40)
            calibrated_after_seq = int(fit_line.split("last_seq=")[1].split()[0])
            written = [v for v in plc.views if v.heartbeat != 0 and v.wall_s <= safe.wall_s]
            assert any(v.state == CALIBRATING for v in written)
            assert all(v.evaluated_seq > calibrated_after_seq for v in written if v.safe)
            assert safe.may_proceed
        assert gateway.process.poll() is None, gateway.log[-4000:]
        assert not gateway.lines_matching("event=robot_task_failed")

"""The shared harness (``tools/``) itself: addresses per worker, waiting, /proc figures,
the gateway-process wrapper (on a stand-in program), the config writer and log parser."""

from __future__ import annotations

import os
import subprocess
import sys
import time

import pytest

from gateway.config import load_config
from tools import addresses
from tools.gateway_log import verdict_change_ms
from tools.gateway_process import (
    GatewayProcess,
    metrics_url_of,
    opcua_endpoint_of,
    write_gateway_config,
)
from tools.process_usage import child_pids, cpu_s, rss_kib
from tools.waiting import wait_for_item, wait_until


@pytest.mark.parametrize(("worker", "count", "expected"), [
    ("gw0", "2", ["127.0.0.10", "127.0.0.12"]),
    ("gw1", "2", ["127.0.0.11", "127.0.0.13"]),
])
def test_xdist_workers_get_disjoint_shares_of_a_range(monkeypatch, worker, count, expected):
    monkeypatch.setenv("PYTEST_XDIST_WORKER", worker)
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", count)
    assert addresses.share(10, 13) == expected


def test_a_range_too_small_for_the_workers_is_refused(monkeypatch):
    monkeypatch.setenv("PYTEST_XDIST_WORKER", "gw2")
    monkeypatch.setenv("PYTEST_XDIST_WORKER_COUNT", "3")
    with pytest.raises(RuntimeError, match=r"127.0.0.5..6 has no address for worker 2 of 3"):
        addresses.share(5, 6)


def test_wait_until_returns_the_first_truthy_value_and_names_what_timed_out():
    values = iter([0, None, "", 7])
    assert wait_until(lambda: next(values), 5, "a value") == 7
    with pytest.raises(AssertionError, match="waiting for the impossible"):
        wait_until(lambda: False, 0.05, "the impossible")


def test_wait_for_item_looks_at_items_appended_meanwhile():
    items: list[int] = [1, 2]
    seen: list[int] = []

    def matches(item: int) -> bool:
        seen.append(item)
        if item == 2:
            items.append(3)  # as another thread would, while the list is being looked at
        return item == 3

    assert wait_for_item(items, matches, 5, "item 3") == 3
    assert seen == [1, 2, 3]  # each once, none skipped
    with pytest.raises(AssertionError, match="item 9; last: 3"):
        wait_for_item(items, lambda item: item == 9, 0.05, "item 9")


def test_cpu_and_memory_of_a_process_and_its_children():
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"])
    try:
        wait_until(lambda: child.pid in child_pids(os.getpid()), 10, "the child in /proc")
        before = cpu_s(os.getpid())
        deadline = time.process_time() + 0.2
        while time.process_time() < deadline:  # burn CPU in this process
            pass
        assert cpu_s(os.getpid()) > before
        assert cpu_s(os.getpid(), with_children=True) >= cpu_s(os.getpid())
        assert rss_kib(child.pid) > 0
    finally:
        child.kill()
        child.wait(10)
    assert child_pids(child.pid) == []  # an ended process has no children


STAND_IN = ("import sys; print('args', *sys.argv[1:], flush=True); "
            "print('event=robot_start robot=cdpr1', file=sys.stderr, flush=True); "
            "sys.exit(int(sys.argv[-1]))")


def test_the_process_wrapper_collects_the_log_and_returns_the_exit_code(tmp_path):
    log_path = tmp_path / "gateway.log"
    with GatewayProcess("--config", "x.toml", "3", command=(sys.executable, "-c", STAND_IN),
                        log_path=log_path) as process:
        assert process.wait_for_line(r"event=robot_start", timeout_s=30).endswith("cdpr1")
        assert process.wait_for_line(r"^args", timeout_s=30) == "args run --config x.toml 3"
        process.process.wait(30)  # it ends by itself: terminate() only collects the code
        assert process.terminate() == 3
    assert set(log_path.read_text().splitlines()) == set(process.lines)
    assert process.lines_matching("robot_start") == ["event=robot_start robot=cdpr1"]


def test_waiting_for_a_line_the_process_never_prints_fails_with_its_log():
    process = GatewayProcess("0", command=(sys.executable, "-c", STAND_IN))
    with pytest.raises(AssertionError, match=r"no log line matching 'event=never'.*exit code 0"):
        process.wait_for_line("event=never", timeout_s=60)
    assert process.terminate() == 0


def test_the_config_written_loads_and_says_where_it_serves(tmp_path):
    path = write_gateway_config(tmp_path, plc_ip="127.0.0.9", opcua_ip="127.0.0.9",
                                opcua_port=4841, metrics_port=9101, calibration_s=None,
                                detector_extra='method = "no-update"')
    config = load_config(path)
    assert config.robots[0].ip == "127.0.0.9" and config.detector.method == "no-update"
    assert opcua_endpoint_of(path) == config.opcua.endpoint == \
        "opc.tcp://127.0.0.9:4841/cdpr-gateway"
    assert metrics_url_of(path) == "http://127.0.0.9:9101/metrics"
    quiet = load_config(write_gateway_config(tmp_path, plc_ip="127.0.0.9", opcua_ip="127.0.0.9",
                                             metrics=False, ams_net_id="1.2.3.4.1.1"))
    assert not quiet.metrics.enabled and quiet.robots[0].ams_net_id == "1.2.3.4.1.1"


def test_verdict_changes_are_read_from_the_log_from_a_line_on():
    log = "\n".join([
        "t level=INFO event=verdict robot=cdpr1 safe=0 written_after_ms=41.5",
        "t level=INFO event=poll robot=cdpr1 written_after_ms=99",
        "t level=INFO event=verdict robot=cdpr1 safe=1 written_after_ms=12.0",
    ])
    assert verdict_change_ms(log) == [41.5, 12.0]
    assert verdict_change_ms(log, from_line=1) == [12.0]

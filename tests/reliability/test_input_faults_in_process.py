"""Bad inputs and broken storage, through the real pipeline in this process (fast).

A simulated PLC ring buffer (the byte layout of docs/INTERFACES.md section 3, as
numpy records) is read by the gateway's own :class:`SequenceTracker` and fed
to a real :class:`RobotPipeline` with real model files, exactly as the ADS
source does every poll. Faults injected into the ring or the file system:

- **bad sequence numbers**: a slot holding a repeated nSeq, a slot holding a
  sample from the future, the count going backwards (a PLC restart to 0 on a new
  time base, or a step back on the same time base with the ring as it was: both
  need a whole calibration window of fresh samples before "safe");
- **bad torques**: NaN (the mock cannot replay one: recordings refuse NaN, so
  it is put in the ring directly);
- **storage**: the model directory on a read-only filesystem, on a full one
  (a 64 KiB tmpfs mounted here), and below a plain file (cannot be created).

In every case: no batch containing or following the fault is safe until a
fresh moving-average window was judged; a log line names the fault; and
(storage) the detector keeps working, nothing half-written is left, and a
model file accepted before is not damaged.
"""

from __future__ import annotations

import logging
import os
import shutil
import subprocess
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from gateway.config import DetectorConfig
from gateway.plc.layout import RING_LENGTH, SAMPLE_DTYPE
from gateway.plc.stream import SequenceTracker
from gateway.recordings import read_recording
from gateway.runtime.models import model_path
from gateway.runtime.pipeline import RobotPipeline, detector_params
from gateway.status import DetectorState

pytestmark = [pytest.mark.slow, pytest.mark.timeout(120)]
BATCH = 5  # samples per 50 ms poll
S_SAMPLES = 100


class FakeRingPlc:
    """The PLC side of the ring: one sample per cycle into slot nSeq MOD 512."""

    def __init__(self, torque_nm: np.ndarray) -> None:
        self.torque_nm = torque_nm
        self.ring = np.zeros(RING_LENGTH, dtype=SAMPLE_DTYPE)
        self.count = 0
        self.dc_start = 133_000_000_000_000_000

    def cycle(self, n: int = 1) -> None:
        for _ in range(n):
            k = self.count
            slot = self.ring[k % RING_LENGTH]
            slot["seq"] = k
            slot["dc_time"] = self.dc_start + k * 100_000
            slot["torque_nm"] = self.torque_nm[k % len(self.torque_nm)]
            self.count += 1

    def step_back(self, n: int) -> None:
        """The count runs ``n`` back on the same time base, the ring as it was then (a PLC
        whose memory came back from an older state): records already read look valid."""
        self.count -= n
        for k in range(self.count - RING_LENGTH, self.count):
            self.ring[k % RING_LENGTH] = (k, self.dc_start + k * 100_000,
                                          self.torque_nm[k % len(self.torque_nm)])


class Loop:
    """Tracker + pipeline, polled every BATCH samples; records every output."""

    def __init__(self, pipeline: RobotPipeline, plc: FakeRingPlc, stop_id: int = 1) -> None:
        self.pipeline, self.plc, self.stop_id = pipeline, plc, stop_id
        self.tracker = SequenceTracker()
        self.outputs = []

    def poll(self) -> None:
        batch = self.tracker.take(self.plc.count, self.plc.ring.copy(), at_stop=True,
                                  stop_id=self.stop_id, read_monotonic_s=time.monotonic())
        self.outputs.append((batch, self.pipeline.handle([batch])))

    def run(self, samples: int) -> None:
        for _ in range(samples // BATCH):
            self.plc.cycle(BATCH)
            self.poll()

    def until_safe(self, max_samples: int, fit_wait_s: float = 0.002) -> None:
        for _ in range(max_samples // BATCH):
            self.plc.cycle(BATCH)
            self.poll()
            if self.outputs[-1][1].status.safe_to_proceed:
                return
            time.sleep(fit_wait_s)  # the calibration fit runs in the pool meanwhile
        raise AssertionError(f"never safe; last {self.outputs[-1][1].status}")


@pytest.fixture(scope="module")
def torques(calm) -> np.ndarray:
    return np.asarray(read_recording(calm).torque[:30_000], dtype=np.float32)


@pytest.fixture(scope="module")
def fit_pool():
    with ThreadPoolExecutor(max_workers=1) as pool:
        yield pool


@pytest.fixture
def make_loop(torques, fit_pool):
    params = detector_params(DetectorConfig(calibration_s=4.0))

    def make(models_dir: Path | None = None) -> Loop:
        pipeline = RobotPipeline("cdpr1", params, fit_pool, models_dir)
        loop = Loop(pipeline, FakeRingPlc(torques))
        loop.until_safe(3000)
        # a new model is saved once probation_s in a row were calm by every test
        loop.run(3 * pipeline.probation_samples)
        return loop

    return make


def unsafe_for_a_window_after(loop: Loop, fault_index: int) -> None:
    """From the faulty batch on, nothing safe until S samples judged after it."""
    fault_batch, _ = loop.outputs[fault_index]
    fault_seq = int(fault_batch.seq[-1]) if len(fault_batch) else loop.plc.count - 1
    for batch, output in loop.outputs[fault_index:]:
        if output.status.safe_to_proceed:
            assert int(batch.seq[-1]) >= fault_seq + S_SAMPLES, (batch.seq, output.status)
            return
    raise AssertionError("never safe again after the fault")


def test_a_repeated_sequence_number_is_a_gap_and_not_safe(make_loop, caplog) -> None:
    loop = make_loop()
    caplog.set_level(logging.WARNING, logger="gateway.runtime")
    loop.plc.cycle(BATCH)
    loop.plc.ring[(loop.plc.count - 2) % RING_LENGTH]["seq"] = loop.plc.count - 3  # repeated
    loop.poll()
    batch, output = loop.outputs[-1]
    assert batch.lost == 1 and not output.status.safe_to_proceed
    fault = len(loop.outputs) - 1
    loop.run(1000)
    unsafe_for_a_window_after(loop, fault)
    assert "event=gap" in caplog.text and "TORN" in caplog.text


def test_a_sample_from_the_future_is_a_gap_and_not_safe(make_loop, caplog) -> None:
    loop = make_loop()
    caplog.set_level(logging.WARNING, logger="gateway.runtime")
    loop.plc.cycle(BATCH)
    loop.plc.ring[(loop.plc.count - 3) % RING_LENGTH]["seq"] = loop.plc.count + 40
    loop.poll()
    fault = len(loop.outputs) - 1
    assert loop.outputs[fault][0].lost == 1
    assert not loop.outputs[fault][1].status.safe_to_proceed
    loop.run(1000)
    unsafe_for_a_window_after(loop, fault)
    assert "TORN" in caplog.text


def restarted_at_zero(loop: Loop, torques: np.ndarray) -> None:
    restarted = FakeRingPlc(torques)
    restarted.dc_start += 10**9  # another time base
    restarted.cycle(300)  # the PLC restarted; its new count (300) is below ours
    loop.plc = restarted


@pytest.mark.parametrize("signature", ["restart to 0", "step back 1000", "step back 100"])
def test_a_count_running_backwards_is_a_restart_and_needs_a_whole_fresh_window(
        make_loop, torques, caplog, signature) -> None:
    """Either way the PLC's history cannot be trusted: nothing is safe until a whole
    calibration window of samples written after the read that saw it was judged."""
    loop = make_loop()
    caplog.set_level(logging.WARNING, logger="gateway.runtime")
    if signature == "restart to 0":
        restarted_at_zero(loop, torques)
    else:
        step = int(signature.rsplit(" ", 1)[1])
        loop.run(max(0, step + RING_LENGTH + BATCH - loop.plc.count))  # a count to step back from
        loop.plc.step_back(step)
        loop.plc.cycle(BATCH)
    loop.poll()
    fault = len(loop.outputs) - 1
    seen_at = loop.plc.count  # first sample written after the read that saw the restart
    window = loop.pipeline.params.calibration_samples
    assert "RESTART" in loop.outputs[fault][0].gaps.name
    loop.run(window + 400)
    safe = [batch for batch, output in loop.outputs[fault:] if output.status.safe_to_proceed]
    assert safe, "never safe again after the restart"
    assert int(safe[0].seq[-1]) >= seen_at + window - 1, (safe[0].seq, seen_at, window)
    assert "event=gap" in caplog.text and "RESTART" in caplog.text


def test_a_nan_torque_faults_the_detector_and_is_not_safe_for_a_window(make_loop, caplog) -> None:
    loop = make_loop()
    caplog.set_level(logging.ERROR, logger="gateway.runtime")
    loop.plc.cycle(BATCH)
    loop.plc.ring[(loop.plc.count - 2) % RING_LENGTH]["torque_nm"][2] = np.nan
    loop.poll()
    fault = len(loop.outputs) - 1
    loop.run(1000)
    statuses = [output.status for _, output in loop.outputs[fault:]]
    assert statuses[0].state == DetectorState.FAULT and not statuses[0].safe_to_proceed
    # The detector recovers once the NaN has left its windows (the PLC's gate latches
    # GATEWAY_FAULT meanwhile, until an operator reset); never safe before that.
    unsafe_for_a_window_after(loop, fault)
    assert "event=fault" in caplog.text and "non-finite" in caplog.text


# --------------------------------------------------------------------------- storage

@pytest.fixture
def tiny_mount(tmp_path):
    """A mount point for a 64 KiB tmpfs (we run as root in CI); unmounted afterwards.
    Skips the test without root: only root may mount."""
    if os.geteuid() != 0:
        pytest.skip("mounting a tmpfs needs root")
    point = tmp_path / "mnt"
    point.mkdir()
    mounted = []

    def mount(*options: str) -> Path:
        opts = ",".join(("size=64k", *options))
        subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(point)], check=True,
                       capture_output=True)
        mounted.append(point)
        return point

    yield mount
    for path in mounted:
        subprocess.run(["umount", str(path)], check=False, capture_output=True)


def fill(path: Path) -> None:
    """Write ``path`` until the filesystem is full (ENOSPC), to the last block."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT)
    try:
        for size in (4096, 512, 1):
            try:
                while True:
                    os.write(fd, b"\0" * size)
            except OSError as error:
                assert error.errno == 28, error
    finally:
        os.close(fd)


def _model_is_saved_or_refused(loop: Loop, caplog, models: Path, reason: str) -> None:
    assert "event=model_save_failed" in caplog.text and reason in caplog.text, caplog.text
    assert not model_path(models, "cdpr1", 1).exists()
    assert not list(models.rglob("*.npz"))  # nothing half-written under the final name
    loop.run(300)  # the live detector keeps judging
    assert loop.outputs[-1][1].status.state in (DetectorState.MONITORING, DetectorState.UPDATING)


def test_a_read_only_model_directory(make_loop, tiny_mount, caplog) -> None:
    caplog.set_level(logging.ERROR, logger="gateway.runtime")
    models = tiny_mount("ro")
    loop = make_loop(models)
    _model_is_saved_or_refused(loop, caplog, models, "Read-only file system")


def test_a_full_disk(make_loop, tiny_mount, caplog) -> None:
    caplog.set_level(logging.ERROR, logger="gateway.runtime")
    models = tiny_mount()
    fill(models / "filler")
    loop = make_loop(models)
    assert "No space left on device" in caplog.text, caplog.text
    assert not model_path(models, "cdpr1", 1).exists()
    loop.run(300)
    assert loop.outputs[-1][1].status.state in (DetectorState.MONITORING, DetectorState.UPDATING)


def test_a_full_disk_keeps_the_model_accepted_before(make_loop, torques, fit_pool, tiny_mount,
                                                     caplog, tmp_path) -> None:
    """A model of another stop that cannot be saved leaves the accepted file intact."""
    caplog.set_level(logging.ERROR, logger="gateway.runtime")
    make_loop(tmp_path / "models")  # calibrates stop 1 and saves it: the accepted model
    good = model_path(tmp_path / "models", "cdpr1", 1)
    models = tiny_mount("size=48k")
    target = model_path(models, "cdpr1", 1)
    target.parent.mkdir(parents=True)
    shutil.copy(good, target)
    accepted = target.read_bytes()
    fill(models / "filler")
    params = detector_params(DetectorConfig(calibration_s=4.0))
    pipeline = RobotPipeline("cdpr1", params, fit_pool, models)
    assert pipeline.load_models() == [1]
    loop = Loop(pipeline, FakeRingPlc(torques), stop_id=2)
    loop.until_safe(3000)  # stop 2 calibrates; its save fails on the full disk
    loop.run(3 * pipeline.probation_samples)  # (tried once the model is confirmed)
    assert "No space left on device" in caplog.text
    assert not model_path(models, "cdpr1", 2).exists()
    assert target.read_bytes() == accepted


def test_a_model_directory_below_a_file(make_loop, tmp_path, caplog) -> None:
    caplog.set_level(logging.ERROR, logger="gateway.runtime")
    (tmp_path / "not-a-dir").write_text("x")
    models = tmp_path / "not-a-dir" / "models"
    loop = make_loop(models)
    _model_is_saved_or_refused(loop, caplog, tmp_path / "not-a-dir", "Not a directory")
    assert os.path.isfile(tmp_path / "not-a-dir")

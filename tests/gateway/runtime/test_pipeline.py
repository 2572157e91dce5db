"""RobotPipeline: per-stop models, when a verdict may be safe, model files (no network).

Batches are built the way the PLC source cuts them (gap accounting included)
from simulated torques; the detector and the model files are real.
"""

from __future__ import annotations

import logging
import multiprocessing
import time
from concurrent.futures import Executor, Future, ProcessPoolExecutor

import numpy as np
import pytest

from gateway.detector import params_for
from gateway.plc.errors import PlcUnreachable
from gateway.plc.stream import Gap, LinkDown, LinkUp, SampleBatch
from gateway.runtime.pipeline import RobotPipeline, model_path
from gateway.status import DetectorState

PARAMS = params_for("adaptive", calibration_s=4.0)  # 400 samples: short tests
BATCH = 5  # samples per poll, as at 100 Hz every 50 ms


class Feeder:
    """Cuts torques into SampleBatches with rising nSeq and feeds a pipeline."""

    def __init__(self, pipeline: RobotPipeline) -> None:
        self.pipeline = pipeline
        self.seq = 0
        self.first = True
        self.outputs = []

    def feed(self, torque: np.ndarray, *, at_stop: bool = True, stop_id: int = 1,
             lost: int = 0, gaps: Gap = Gap.NONE, batch_size: int = BATCH):
        start = len(self.outputs)
        for i in range(0, len(torque), batch_size):
            part = torque[i:i + batch_size]
            self.seq += lost
            seq = np.arange(self.seq, self.seq + len(part), dtype=np.uint32)
            self.seq += len(part)
            batch_gaps = gaps | (Gap.START if self.first else Gap.NONE)
            batch = SampleBatch(seq=seq, dc_time=seq.astype(np.uint64) * 100_000,
                                torque_nm=part, at_stop=at_stop, stop_id=stop_id, lost=lost,
                                gaps=batch_gaps, read_monotonic_s=0.0)
            self.outputs.append(self.pipeline.handle([batch]))
            self.first, lost, gaps = False, 0, Gap.NONE
        return self.outputs[start:]


def states(outputs) -> set[DetectorState]:
    return {o.status.state for o in outputs}


class InlineExecutor(Executor):
    """Runs each submitted fit at once, so a test knows exactly when it is done."""

    def submit(self, fn, /, *args, **kwargs) -> Future:
        future: Future = Future()
        try:
            future.set_result(fn(*args, **kwargs))
        except Exception as error:  # handed to the pipeline, as a pool would
            future.set_exception(error)
        return future


@pytest.fixture
def pool():
    return InlineExecutor()


@pytest.fixture
def make_pipeline(tmp_path, pool):
    def make() -> RobotPipeline:
        return RobotPipeline("cdpr1", PARAMS, pool, tmp_path / "models")
    return make


def seconds(torque: np.ndarray, start_s: float, length_s: float) -> np.ndarray:
    return torque[int(start_s * 100): int((start_s + length_s) * 100)]


def test_a_new_stop_calibrates_not_safe_then_monitors_safe_and_saves_its_model(
        make_pipeline, calm_torques, tmp_path):
    pipeline = make_pipeline()
    feeder = Feeder(pipeline)
    calibrating = feeder.feed(seconds(calm_torques.torque, 0, 4.0))
    assert not any(o.status.safe_to_proceed for o in calibrating)
    assert states(calibrating) == {DetectorState.CALIBRATING}
    assert not model_path(tmp_path / "models", "cdpr1", 1).exists()
    monitoring = feeder.feed(seconds(calm_torques.torque, 4.0, 5.0))
    assert monitoring[-1].status.state == DetectorState.MONITORING
    assert monitoring[-1].status.safe_to_proceed
    assert monitoring[-1].evaluated_seq == feeder.seq - 1
    assert monitoring[-1].status.stop_id == 1
    assert model_path(tmp_path / "models", "cdpr1", 1).is_file()
    assert pipeline.model_fits == 1


def test_moving_is_offline_and_each_stop_gets_its_own_model(make_pipeline, calm_torques,
                                                             tmp_path):
    pipeline = make_pipeline()
    feeder = Feeder(pipeline)
    t = calm_torques.torque
    assert feeder.feed(seconds(t, 0, 6.0))[-1].status.safe_to_proceed
    moving = feeder.feed(seconds(t, 6.0, 1.0), at_stop=False, stop_id=0)
    assert states(moving) == {DetectorState.OFFLINE}
    assert not any(o.status.safe_to_proceed for o in moving)
    assert moving[-1].evaluated_seq == feeder.seq - 1  # the not-safe verdict covers them
    # (each stop stays long enough for a stretch of probation_s calm by every test: its
    # model is saved only then)
    at_two = feeder.feed(seconds(t, 7.0, 10.0), stop_id=2)
    assert at_two[-1].status.safe_to_proceed and at_two[-1].status.stop_id == 2
    assert pipeline.model_fits == 2
    feeder.feed(seconds(t, 17.0, 1.0), at_stop=False, stop_id=0)
    # Back at stop 1: the model is kept (no new fit), but its history is refilled
    # before it judges again: never safe on the arrival batch or during the refill.
    back = feeder.feed(seconds(t, 18.0, 10.0), stop_id=1)
    refill = [o for o in back if o.status.state == DetectorState.CALIBRATING]
    assert len(refill) * BATCH >= PARAMS.S
    assert not any(o.status.safe_to_proceed for o in back[: len(refill)])
    assert back[-1].status.safe_to_proceed
    assert pipeline.model_fits == 2
    for stop_id in (1, 2):
        assert model_path(tmp_path / "models", "cdpr1", stop_id).is_file()


def test_saved_models_are_checked_on_fresh_data_before_they_are_trusted(
        make_pipeline, calm_torques, caplog):
    first = make_pipeline()
    feeder = Feeder(first)
    t = calm_torques.torque
    feeder.feed(seconds(t, 0, 9.0), stop_id=1)  # long enough to be saved (calm 2 s)
    feeder.feed(seconds(t, 9.0, 1.0), at_stop=False, stop_id=0)
    feeder.feed(seconds(t, 10.0, 9.0), stop_id=2)

    restarted = make_pipeline()
    assert restarted.load_models() == [1, 2]
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    feeder = Feeder(restarted)
    checked = feeder.feed(seconds(t, 20.0, 10.0), stop_id=1)
    first_safe = next(i for i, o in enumerate(checked) if o.status.safe_to_proceed)
    # refill of the history, then the probation run: CALIBRATING, not safe, throughout
    assert first_safe * BATCH >= restarted.probation_samples
    assert states(checked[:first_safe]) == {DetectorState.CALIBRATING}
    assert "event=model_trusted robot=cdpr1 stop=1" in caplog.text
    assert restarted.model_fits == 0  # trusted: no recalibration

    # Stop 2's model meets data it was not made for (tension moved between cables).
    # The refused model's wind tests (an offset does not raise them) find the stop calm:
    # it calibrates afresh after guard_s + calibration_s of that.
    shifted = seconds(t, 30.0, 45.0) + np.array([0.08, -0.08, 0.08, -0.08])
    feeder.feed(seconds(t, 30.0, 0.5), at_stop=False, stop_id=0)
    refused = feeder.feed(shifted, stop_id=2)
    assert "event=model_check_failed robot=cdpr1 stop=2" in caplog.text
    assert restarted.model_fits == 1  # recalibrated on the new data
    first_safe = next(i for i, o in enumerate(refused) if o.status.safe_to_proceed)
    assert first_safe * BATCH >= PARAMS.calibration_samples


def test_lost_samples_reset_the_stream_not_safe_until_the_history_is_refilled(
        make_pipeline, calm_torques):
    pipeline = make_pipeline()
    feeder = Feeder(pipeline)
    t = calm_torques.torque
    assert feeder.feed(seconds(t, 0, 6.0))[-1].status.safe_to_proceed
    after = feeder.feed(seconds(t, 12.0, 6.0), lost=600, gaps=Gap.OVERRUN)
    assert after[0].status.samples_lost == 600
    unsafe = next(i for i, o in enumerate(after) if o.status.safe_to_proceed)
    assert unsafe * BATCH >= PARAMS.S  # at least a full moving average judged after the gap
    assert states(after[:unsafe]) == {DetectorState.CALIBRATING}
    assert after[-1].status.safe_to_proceed
    assert pipeline.model_fits == 1  # the model was kept


def test_a_link_outage_is_offline_then_one_moving_average_before_safe(make_pipeline,
                                                                       calm_torques):
    pipeline = make_pipeline()
    feeder = Feeder(pipeline)
    t = calm_torques.torque
    assert feeder.feed(seconds(t, 0, 6.0))[-1].status.safe_to_proceed
    down = pipeline.handle([LinkDown(PlcUnreachable("test"), 0.0)])
    assert down.status.state == DetectorState.OFFLINE and not down.status.safe_to_proceed
    pipeline.handle([LinkUp(0.0, 1)])
    after = feeder.feed(seconds(t, 6.0, 3.0))  # the ring bridged the outage: no gap
    first_safe = next(i for i, o in enumerate(after) if o.status.safe_to_proceed)
    assert first_safe * BATCH >= PARAMS.S
    assert after[-1].status.safe_to_proceed


def test_a_gust_is_flagged_and_never_safe_while_flagged(make_pipeline, gust_recording):
    pipeline = make_pipeline()
    feeder = Feeder(pipeline)
    outputs = feeder.feed(gust_recording.torque[: 60 * 100])
    start_s, end_s = gust_recording.labels[0]
    flagged = [i * BATCH / 100 for i, o in enumerate(outputs) if o.status.anomaly]
    assert flagged and start_s <= flagged[0] <= start_s + 5.0
    assert not any(o.status.safe_to_proceed for o in outputs if o.status.anomaly)


def test_a_batch_is_safe_only_if_every_sample_in_it_is(make_pipeline, calm_torques):
    pipeline = make_pipeline()
    feeder = Feeder(pipeline)
    t = calm_torques.torque
    assert feeder.feed(seconds(t, 0, 6.0))[-1].status.safe_to_proceed
    # One non-finite sample early in a long batch (a poll after a stall): the detector
    # gives FAULT for it and is safe again by the batch's end; the batch is not safe.
    bad = seconds(t, 6.0, 5.0).copy()
    bad[1] = np.nan
    out = feeder.feed(bad, batch_size=len(bad))[-1]
    assert out.status.state == DetectorState.MONITORING  # the newest sample is fine
    assert out.status.anomaly and not out.status.safe_to_proceed
    assert feeder.feed(seconds(t, 11.0, 0.05))[-1].status.safe_to_proceed


def test_calibration_in_a_worker_process_judges_the_samples_that_waited(tmp_path,
                                                                        calm_torques):
    context = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=1, mp_context=context) as pool:
        pipeline = RobotPipeline("cdpr1", PARAMS, pool, tmp_path / "models")
        feeder = Feeder(pipeline)
        t = calm_torques.torque
        feeder.feed(seconds(t, 0, 4.5))  # C samples collected: the fit is in the worker
        assert pipeline.stops[1].calibration_future is not None
        deadline = time.monotonic() + 60
        position_s = 4.5
        while not feeder.outputs[-1].status.safe_to_proceed:
            assert time.monotonic() < deadline, "the worker never returned the calibration"
            time.sleep(0.05)  # the PLC keeps sampling while the worker fits
            feeder.feed(seconds(t, position_s, 0.05))
            position_s += 0.05
    # every sample after the arrival batch was judged, none skipped while waiting
    assert pipeline.samples_processed == feeder.seq - BATCH
    assert model_path(tmp_path / "models", "cdpr1", 1).is_file()

"""RobotPipeline: per-stop models, when a verdict may be safe, model files (no network).

Batches are built the way the PLC source cuts them (gap accounting included)
from simulated torques; the detector and the model files are real.
"""

from __future__ import annotations

import logging
import multiprocessing
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
import pytest

from gateway.detector import FittedState, load_detector, params_for
from gateway.plc.errors import PlcUnreachable
from gateway.plc.stream import Gap, LinkDown, LinkUp
from gateway.runtime.models import model_path
from gateway.runtime.pipeline import RobotPipeline
from gateway.status import DetectorState

from .conftest import BATCH, PARAMS, Feeder, InlineExecutor


def states(outputs) -> set[DetectorState]:
    return {o.status.state for o in outputs}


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
    assert pipeline.model_updates == 1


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
    assert pipeline.model_updates == 2
    feeder.feed(seconds(t, 17.0, 1.0), at_stop=False, stop_id=0)
    # Back at stop 1: the model is kept (no new fit), but its history is refilled
    # before it judges again: never safe on the arrival batch or during the refill.
    back = feeder.feed(seconds(t, 18.0, 10.0), stop_id=1)
    refill = [o for o in back if o.status.state == DetectorState.CALIBRATING]
    assert len(refill) * BATCH >= PARAMS.S
    assert not any(o.status.safe_to_proceed for o in back[: len(refill)])
    assert back[-1].status.safe_to_proceed
    assert pipeline.model_updates == 2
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
    assert restarted.model_updates == 0  # trusted: no recalibration

    # Stop 2's model meets data it was not made for (tension moved between cables).
    # The refused model's wind tests (an offset does not raise them) find the stop calm:
    # it calibrates afresh after guard_s + calibration_s of that.
    shifted = seconds(t, 30.0, 45.0) + np.array([0.08, -0.08, 0.08, -0.08])
    feeder.feed(seconds(t, 30.0, 0.5), at_stop=False, stop_id=0)
    refused = feeder.feed(shifted, stop_id=2)
    assert "event=model_check_failed robot=cdpr1 stop=2" in caplog.text
    assert restarted.model_updates == 1  # recalibrated on the new data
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
    assert pipeline.model_updates == 1  # the model was kept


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


# ------------------------------------------------- fitted state across streams
WIND = np.array([1.0, -0.6, -1.0, 0.6]) / np.linalg.norm([1.0, -0.6, -1.0, 0.6])
STEP_AT_S = 16.0  # into the stream after the break: past the refill, the onset span, probation


def onset_step(onset) -> np.ndarray:
    """A torque step along the wind direction of twice the onset test's threshold:
    the onset test flags it within its short mean, the moving average does not."""
    per_nm = np.linalg.norm(WIND @ onset.basis @ onset.precision_cholesky) / onset.threshold
    return 2.0 / per_nm * WIND


def break_the_stream(path: str, params, pool, models: Path,
                     calm) -> tuple[RobotPipeline, Feeder, FittedState]:
    """Calibrate stop 1, then break its stream by ``path``: a re-arrival at the stop,
    a gap (lost samples) or a restart of the gateway (its model saved and loaded).
    Returns the pipeline and feeder to go on with, and the fitted state before the break."""
    pipeline = RobotPipeline("cdpr1", params, pool, models)
    feeder = Feeder(pipeline)
    # long enough for the model to be confirmed on calm data and saved
    assert feeder.feed(seconds(calm, 0, 9.0))[-1].status.safe_to_proceed
    assert models is None or model_path(models, "cdpr1", 1).is_file()
    fitted = pipeline.stops[1].detector.fitted_state()
    if path == "re-arrival":
        feeder.feed(seconds(calm, 9.0, 0.5), at_stop=False, stop_id=0)
    elif path == "gap":
        feeder.seq += 600  # the next batch reports them lost
        feeder.feed(seconds(calm, 9.0, 0.05), lost=600, gaps=Gap.OVERRUN)
    else:
        pipeline = RobotPipeline("cdpr1", params, pool, models)
        assert pipeline.load_models() == [1]
        feeder = Feeder(pipeline)
    return pipeline, feeder, fitted


def first_anomaly_s(outputs) -> float | None:
    flagged = [i for i, o in enumerate(outputs) if o.status.anomaly]
    return flagged[0] * BATCH / 100 if flagged else None


@pytest.mark.parametrize("path", ["re-arrival", "gap", "restart"])
def test_every_sub_test_is_active_after_a_re_arrival_a_gap_and_a_restart(
        path, pool, tmp_path, calm_torques):
    calm = calm_torques.torque
    pipeline, feeder, fitted = break_the_stream(path, PARAMS, pool, tmp_path / "models", calm)
    stream = seconds(calm, 10.0, 20.0).copy()
    feeder.feed(stream[:100])  # the arrival batch (skipped), then the fresh stream starts
    detector = pipeline.stops[1].detector
    assert detector.model_ is not None and detector.roughness_ is not None
    assert detector.onset_ is not None
    np.testing.assert_array_equal(detector.onset_.precision_cholesky,
                                  fitted.onset.precision_cholesky)
    np.testing.assert_array_equal(detector.roughness_.precision_cholesky,
                                  fitted.roughness.precision_cholesky)
    np.testing.assert_array_equal(detector.model_.means, fitted.model.means)
    # behaviour: the onset test flags a step only it sees, within its short mean
    stream[int(STEP_AT_S * 100):] += onset_step(fitted.onset)
    outputs = feeder.feed(stream[100:])
    flagged_s = first_anomaly_s(outputs)
    assert flagged_s is not None, "the step was not flagged: a sub-test was left out"
    assert STEP_AT_S - 1.0 <= flagged_s <= STEP_AT_S - 1.0 + PARAMS.onset_s
    assert not any(o.status.safe_to_proceed for o in outputs if o.status.anomaly)
    assert pipeline.model_updates == (1 if path != "restart" else 0)  # the model was kept


def test_the_step_of_the_sub_test_check_is_seen_by_the_onset_test_only(pool, tmp_path,
                                                                        calm_torques):
    """Control of the test above: without the onset test the same step goes unflagged,
    so that test fails if the onset test were lost on the way."""
    calm = calm_torques.torque
    _, _, fitted = break_the_stream("gap", PARAMS, pool, None, calm)
    step = onset_step(fitted.onset)
    without = params_for("adaptive", calibration_s=4.0, onset_threshold=0.0)
    pipeline, feeder, _ = break_the_stream("gap", without, pool, None, calm)
    stream = seconds(calm, 10.0, 20.0).copy()
    stream[int(STEP_AT_S * 100):] += step
    outputs = feeder.feed(stream)
    flagged_s = first_anomaly_s(outputs)
    assert flagged_s is None or flagged_s > STEP_AT_S + PARAMS.onset_s


@pytest.mark.parametrize("path", ["re-arrival", "gap", "restart"])
def test_the_paper_methods_refit_data_survives_a_re_arrival_a_gap_and_a_restart(
        path, pool, tmp_path, calm_torques):
    params = params_for("paper", calibration_s=4.0)
    calm = calm_torques.torque
    pipeline, feeder, fitted = break_the_stream(path, params, pool, tmp_path / "models", calm)
    clean = fitted.clean_windows
    if path == "restart":  # the file has them as they were when it was saved
        clean = load_detector(model_path(tmp_path / "models", "cdpr1", 1)).fitted_state() \
            .clean_windows
    assert clean.shape[0] == params.calibration_samples - params.M + 1
    feeder.feed(seconds(calm, 10.0, 0.1))
    np.testing.assert_array_equal(pipeline.stops[1].detector._clean_windows, clean)


# ------------------------------------------------------------ untrusted model files
def rewrite(change):
    """A damage: the model file rewritten (a real .npz) with ``change`` applied to its arrays."""
    def damage(path: Path) -> None:
        arrays = dict(np.load(path))
        change(arrays)
        np.savez(path, **arrays)
    return damage


def nan_first(x: np.ndarray) -> np.ndarray:
    x = x.copy()
    x.flat[0] = np.nan
    return x


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[:1000])


@pytest.mark.parametrize(("damage", "reason"), [
    (rewrite(lambda a: a.update({"model.threshold": a["model.threshold"] * 1e6})),
     "member model.threshold: threshold"),
    (rewrite(lambda a: a.update({"model.precision_cholesky":
                                 nan_first(a["model.precision_cholesky"])})),
     "member model.precision_cholesky: NaN in it"),
    (rewrite(lambda a: a.update({"model.means": a["model.means"][:, :-1]})),
     "member model.means: shape"),
    (rewrite(lambda a: a.update({"model.means": a["model.means"].astype(np.float32)})),
     "member model.means: dtype float32"),
    (rewrite(lambda a: a.pop("onset.threshold")), "member onset.threshold: missing"),
    (rewrite(lambda a: a.update({"stream.tail": np.zeros((10_000, 4))})),
     "member stream.tail: 320128 bytes uncompressed, more than the"),
    (truncate, "not a readable detector model file"),
], ids=["threshold x 1e6", "NaN precision", "bad shape", "wrong dtype", "missing member",
        "oversized member", "truncated"])
def test_a_damaged_model_file_is_refused_and_the_stop_calibrates_afresh(
        damage, reason, make_pipeline, calm_torques, tmp_path, caplog):
    t = calm_torques.torque
    Feeder(make_pipeline()).feed(seconds(t, 0, 9.0))
    path = model_path(tmp_path / "models", "cdpr1", 1)
    damage(path)
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    restarted = make_pipeline()
    assert restarted.load_models() == []
    assert f"event=model_refused robot=cdpr1 stop=1 file={path}" in caplog.text
    assert reason in caplog.text and "action=recalibrate" in caplog.text
    outputs = Feeder(restarted).feed(seconds(t, 10.0, 9.0))
    first_safe = next(i for i, o in enumerate(outputs) if o.status.safe_to_proceed)
    assert first_safe * BATCH >= PARAMS.calibration_samples  # a whole new calibration
    assert restarted.model_updates == 1
    assert load_detector(path, PARAMS).model_ is not None  # the file is good again


def test_links_planted_in_the_model_folder_are_not_written_through(
        make_pipeline, calm_torques, tmp_path, caplog):
    victim = tmp_path / "victim"
    victim.write_bytes(b"precious")
    folder = tmp_path / "models" / "cdpr1"
    folder.mkdir(parents=True)
    (folder / "stop-1.npz.tmp").symlink_to(victim)  # the temporary name of old versions
    (folder / "stop-2.npz").symlink_to(victim)
    caplog.set_level(logging.INFO, logger="gateway.runtime")
    pipeline = make_pipeline()
    assert pipeline.load_models() == []  # stop-2.npz is a link: refused, not read
    assert "stop=2" in caplog.text and "is a symbolic link" in caplog.text
    feeder = Feeder(pipeline)
    t = calm_torques.torque
    assert feeder.feed(seconds(t, 0, 9.0), stop_id=1)[-1].status.safe_to_proceed
    assert load_detector(folder / "stop-1.npz", PARAMS).model_ is not None
    feeder.feed(seconds(t, 9.0, 0.5), at_stop=False, stop_id=0)
    assert feeder.feed(seconds(t, 9.5, 9.0), stop_id=2)[-1].status.safe_to_proceed
    assert "event=model_save_failed robot=cdpr1 stop=2" in caplog.text
    assert victim.read_bytes() == b"precious"
    assert (folder / "stop-2.npz").is_symlink()

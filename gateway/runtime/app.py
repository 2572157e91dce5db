"""The whole gateway process: config in, robots running, OPC-UA and metrics served, clean exit.

:func:`run_gateway` builds, for each ``[[robots]]`` entry, a PLC link
(:func:`gateway.plc.robot_link`), a :class:`~gateway.runtime.pipeline.RobotPipeline`
(loading the saved models of that robot) and a
:class:`~gateway.runtime.robot.RobotRuntime`, all on one asyncio loop, with
one fit worker process shared by every robot (calibrations and refits). It starts the Prometheus
endpoint and the OPC-UA flag server, in a process of its own
(:class:`~gateway.opcua.process.FlagServerProcess`), first (a bad certificate setup or a
port in use stops the start with :class:`GatewayStartError`), then runs the
robots until ``stop`` is set: SIGTERM and SIGINT set it. On the way out every
PLC gets a last not-safe verdict (OFFLINE), published to OPC-UA too, then the
OPC-UA process stops.

``speed`` is for mock PLCs run with ``--speed X`` (demo, tests, benchmarks):
poll and write intervals and the sample period are divided by it, so that in
PLC time the gateway still writes every ``write_interval_s``.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import signal
from collections.abc import Callable

from gateway.config import GatewayConfig, RobotConfig
from gateway.detector._threads import limit_blas_threads_for_process
from gateway.errors import FlagServerError, GatewayError, RecalibrationRefused
from gateway.logs import configure_logging
from gateway.opcua.process import FlagServerProcess
from gateway.plc import robot_link
from gateway.runtime.metrics import GatewayMetrics
from gateway.runtime.pipeline import (
    RobotPipeline,
    close_fit_pool,
    detector_params,
    fit_worker_pool,
    warm_up,
)
from gateway.runtime.robot import SLOW_WRITE_PERIODS, RobotRuntime, WriteObserver

__all__ = ["GatewayFailed", "GatewayStartError", "configure_logging", "run_gateway", "scaled_robot"]

_log = logging.getLogger("gateway.runtime")
PLC_SAMPLE_PERIOD_S = 0.01
#: The gateway's own AMS Net ID for the AdsLib router (docs/DEPLOY.md); unset: 127.0.0.1.1.1.
LOCAL_AMS_NET_ID_ENV = "CDPR_GATEWAY_AMS_NET_ID"


class GatewayStartError(GatewayError, RuntimeError):
    """The gateway cannot start (OPC-UA server or metrics endpoint setup); says why."""


class GatewayFailed(GatewayError, RuntimeError):
    """A robot's task died of an unexpected error; raised after the shutdown writes."""


def scaled_robot(robot: RobotConfig, speed: float) -> RobotConfig:
    """``robot`` with poll and write intervals divided by ``speed`` (mock PLC time)."""
    if speed == 1.0:
        return robot
    return robot.model_copy(update={"poll_interval_s": robot.poll_interval_s / speed,
                                    "write_interval_s": robot.write_interval_s / speed})


async def run_gateway(
    config: GatewayConfig,
    *,
    stop: asyncio.Event | None = None,
    speed: float = 1.0,
    on_write: WriteObserver | None = None,
    on_started: Callable[[list[RobotRuntime]], None] | None = None,
) -> None:
    """Run the gateway until ``stop`` is set (or SIGTERM/SIGINT); see the module docstring.

    Raises GatewayStartError when the OPC-UA server or the metrics endpoint
    cannot start, ValueError for detector parameters the method refuses.
    """
    if not speed > 0:
        raise ValueError(f"speed must be > 0, got {speed}")
    stop = stop or asyncio.Event()
    loop = asyncio.get_running_loop()
    for signum in (signal.SIGTERM, signal.SIGINT):
        with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
            loop.add_signal_handler(signum, _on_signal, stop, signum)
    params = detector_params(config.detector)
    # This process is ours: one BLAS thread for good, instead of a limit per detector call.
    limit_blas_threads_for_process()
    _set_local_ams_net_id(os.environ.get(LOCAL_AMS_NET_ID_ENV) or config.runtime.local_ams_net_id)
    metrics = GatewayMetrics()
    if config.metrics.enabled:
        try:
            metrics.serve(config.metrics.host, config.metrics.port)
        except OSError as error:
            raise GatewayStartError(
                f"metrics endpoint {config.metrics.host}:{config.metrics.port}: {error}"
            ) from error
        _log.info("event=metrics_serving url=http://%s:%d/metrics", config.metrics.host,
                  config.metrics.port)
    # One worker process for every fit of every robot: GMM fits are CPU-bound and,
    # in a thread, would hold the interpreter lock long enough to delay heartbeats.
    fit_pool = fit_worker_pool()
    fit_pool.submit(warm_up)
    robots: list[RobotRuntime] = []
    by_name: dict[str, RobotRuntime] = {}
    failed: list[str] = []

    def recalibrate(name: str, user: str) -> str:
        try:
            return by_name[name].request_recalibration(user)
        except RecalibrationRefused as error:
            _log.warning("event=recalibration_refused robot=%s user=%s reason=%r", name, user,
                         str(error))
            raise

    # In a child process: no OPC-UA client can hold this process's interpreter lock or
    # event loop, so none can delay the ADS writes (docs/RUNTIME.md, "OPC-UA process").
    # It says "not safe" itself a write period after our own watchdog would have.
    flags = FlagServerProcess(
        config.opcua, [r.name for r in config.robots], on_recalibrate=recalibrate,
        stale_after_s={r.name: (SLOW_WRITE_PERIODS + 1) * scaled_robot(r, speed).write_interval_s
                       for r in config.robots},
        on_restart=metrics.opcua_restarts.inc, metrics=metrics)
    try:
        try:
            await flags.start()
        except (FlagServerError, OSError) as error:
            raise GatewayStartError(f"OPC-UA server {config.opcua.endpoint}: {error}") from error
        _log.info("event=opcua_serving endpoint=%s insecure_read=%s pid=%s",
                  config.opcua.endpoint, config.opcua.allow_insecure_read, flags.pid)
        for index, robot in enumerate(config.robots):
            robot = scaled_robot(robot, speed)
            pipeline = RobotPipeline(robot.name, params, fit_pool, config.models.directory)
            loaded = pipeline.load_models()
            # Robot i polls i/N of a poll interval after robot 0: the robots' judging steps
            # take turns for the interpreter lock instead of all queueing at one instant.
            runtime = RobotRuntime(robot, pipeline, robot_link(robot), metrics, flags,
                                   sample_period_s=PLC_SAMPLE_PERIOD_S / speed,
                                   on_write=on_write,
                                   poll_phase_s=index / len(config.robots)
                                   * robot.poll_interval_s)
            robots.append(runtime)
            by_name[robot.name] = runtime
            _log.info("event=robot_start robot=%s source=%s plc=%s ams=%s:%d poll_s=%g "
                      "poll_phase_s=%g write_s=%g models_loaded=%s", robot.name, robot.source,
                      robot.ip, robot.ams_net_id, robot.ams_port, robot.poll_interval_s,
                      runtime.poll_phase_s, robot.write_interval_s, loaded or "none")
        # Everything built so far (detectors, the PLC links) lives as long as the process:
        # keep it out of the garbage collector's scans, which would otherwise pause the
        # loop now and then.
        gc.collect()
        gc.freeze()
        tasks = [asyncio.create_task(r.run(), name=f"robot-{r.name}") for r in robots]
        if on_started is not None:
            on_started(robots)
        stopper = asyncio.create_task(stop.wait())
        done, _ = await asyncio.wait([stopper, *tasks], return_when=asyncio.FIRST_COMPLETED)
        for task in done:
            if task is not stopper and task.exception() is not None:
                failed.append(f"{task.get_name()}: {task.exception()!r}")
                _log.error("event=robot_task_failed task=%s error=%r", task.get_name(),
                           repr(task.exception()))
        for task in (*tasks, stopper):
            task.cancel()
        await asyncio.gather(*tasks, stopper, return_exceptions=True)
        _log.info("event=shutdown robots=%d action=final_not_safe_write", len(robots))
        await asyncio.gather(*(r.finish() for r in robots))
    finally:
        await flags.stop()
        metrics.close()
        close_fit_pool(fit_pool)
        for signum in (signal.SIGTERM, signal.SIGINT):
            with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
                loop.remove_signal_handler(signum)
    if failed:
        # After the final not-safe writes: a non-zero exit, so systemd restarts us.
        raise GatewayFailed("; ".join(failed))
    _log.info("event=stopped")


def _set_local_ams_net_id(net_id: str | None) -> None:
    """This process's AMS Net ID (AdsLib router; a real CX routes back to it)."""
    if not net_id:
        return
    parts = net_id.split(".")
    if len(parts) != 6 or not all(p.isdigit() and int(p) <= 255 for p in parts):
        raise GatewayStartError(f"{LOCAL_AMS_NET_ID_ENV}={net_id!r} is not an AMS Net ID "
                                "(six dotted numbers 0-255, e.g. 192.168.10.5.1.1)")
    import pyads

    pyads.set_local_address(net_id)
    _log.info("event=local_ams_net_id net_id=%s", net_id)


def _on_signal(stop: asyncio.Event, signum: int) -> None:
    _log.warning("event=signal signal=%s action=stop", signal.Signals(signum).name)
    stop.set()

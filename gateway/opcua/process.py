"""The OPC-UA flag server in a child process, so no OPC-UA client can delay the ADS write-back.

OPC-UA clients can make asyncua work hard (publishing intervals of microseconds,
Browse or Read requests of tens of thousands of nodes). Inside the gateway
process that work holds the interpreter lock and the event loop, and it
delayed the ADS writes of ST_GatewayStatus until FB_AnomalyGate latched
HEARTBEAT_LOST. :class:`FlagServerProcess` runs the
:class:`~gateway.opcua.server.FlagServer` in a child process of its own
(``python -m gateway.opcua.process``, at a lower CPU priority) with the same
``start``/``publish``/``stop`` API; the gateway process runs no OPC-UA code.

Pipes (frames: a 4-byte big-endian length, then a pickle; private to the two
processes of one program):

- gateway -> child, the child's stdin: the setup, then every status to
  publish, in the order the gateway wrote them, then ``stop``. The gateway
  never waits on it (asyncio's pipe transport buffers), so a slow child
  cannot slow the ADS path; a child that leaves more than
  ``_HUNG_BUFFER_BYTES`` unread is taken for hung and killed.
- child -> gateway, its stdout: ``started`` (or why it could not start) and
  each Recalibrate call with the caller's user name.
- gateway -> child, a third pipe: the Recalibrate answers (the child waits up
  to ``_ANSWER_TIMEOUT_S`` for one, else the call is refused).

Fail-safe on both sides:

- The child publishes "not safe" for a robot when no status came for it for
  ``stale_after_s`` (the gateway process is stopped or hung: its own write
  watchdog cannot run then), and exits when its stdin closes (the gateway is
  gone), after publishing "not safe" for every robot. It ignores SIGINT and
  SIGTERM (a Ctrl-C or ``systemctl stop`` reaches the whole process group), so
  it is still there to publish the gateway's final not-safe status before
  ``stop``.
- The gateway restarts a child that died or hung (``event=opcua_server_failed``,
  ``on_restart`` called for the metrics) with a back-off, and hands the new
  one the newest status of each robot.
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import logging
import os
import pickle
import select
import signal
import sys
import time
from collections.abc import Callable, Mapping, Sequence
from typing import TYPE_CHECKING, Any

from gateway.config import OpcUaConfig
from gateway.errors import FlagServerError, RecalibrationRefused
from gateway.status import RobotStatus

if TYPE_CHECKING:  # names only: the child never imports the runtime, the gateway never asyncua
    from gateway.opcua.server import FlagServer
    from gateway.runtime.metrics import GatewayMetrics

__all__ = ["FlagServerProcess"]

_log = logging.getLogger("gateway.opcua")

#: The child may take this long to import asyncua and bind its endpoint.
_START_TIMEOUT_S = 60.0
#: A Recalibrate call waits this long for the gateway's answer, then is refused.
_ANSWER_TIMEOUT_S = 2.0
#: Statuses left unread by the child beyond this (about 800 of them): it is hung.
_HUNG_BUFFER_BYTES = 256 * 1024
#: Restart back-off after a crash: doubling from the first to the last value; a child
#: that ran this long resets it.
_RESTART_DELAYS_S = (0.5, 10.0)
_RESET_BACKOFF_AFTER_S = 60.0
#: On stop, the child gets this long to publish what is queued and close its sessions.
_STOP_WAIT_S = 5.0
#: Under CPU contention the scheduler favours the gateway's ADS path over OPC-UA work.
_CHILD_NICENESS = 10


@dataclasses.dataclass(frozen=True)
class _Setup:
    config: OpcUaConfig
    robot_names: tuple[str, ...]
    stale_after_s: Mapping[str, float]
    log_level: str


def _frame(message: Any) -> bytes:
    body = pickle.dumps(message, protocol=pickle.HIGHEST_PROTOCOL)
    return len(body).to_bytes(4, "big") + body


def _write_frame(fd: int, message: Any) -> None:
    """Write one message to a blocking pipe, all of it."""
    data = memoryview(_frame(message))
    while data:
        data = data[os.write(fd, data):]


async def _read_frame(reader: asyncio.StreamReader) -> Any | None:
    """The next message, or None at the end of the stream."""
    try:
        header = await reader.readexactly(4)
        return pickle.loads(await reader.readexactly(int.from_bytes(header, "big")))
    except asyncio.IncompleteReadError:
        return None


# --------------------------------------------------------------------------- gateway side


@dataclasses.dataclass
class _Child:
    process: asyncio.subprocess.Process
    answers_fd: int  # write end of the Recalibrate answers pipe
    started_s: float
    namespace_index: int = 0
    reader: asyncio.Task | None = None
    hung_logged: bool = False

    def send(self, message: Any) -> None:
        stdin = self.process.stdin
        if stdin is None or stdin.is_closing():
            return
        stdin.write(_frame(message))
        if stdin.transport.get_write_buffer_size() > _HUNG_BUFFER_BYTES and not self.hung_logged:
            self.hung_logged = True
            _log.error("event=opcua_server_hung pid=%d unread_bytes=%d action=kill",
                       self.process.pid, stdin.transport.get_write_buffer_size())
            with contextlib.suppress(ProcessLookupError):
                self.process.kill()


class FlagServerProcess:
    """:class:`~gateway.opcua.server.FlagServer` run in a child process (module docstring).

    ``on_recalibrate(robot, user)`` is called in this process's event loop, as
    FlagServer calls it. ``stale_after_s[robot]``: the child publishes "not
    safe" for a robot that got no status for that long. ``on_restart()`` is
    called each time a dead or hung child is replaced. The server's own counts
    (login failures and lock-outs) go to ``metrics``, so this process's
    ``/metrics`` serves them.
    """

    def __init__(
        self,
        config: OpcUaConfig,
        robot_names: Sequence[str],
        on_recalibrate: Callable[[str, str], str | None] | None = None,
        *,
        stale_after_s: Mapping[str, float],
        on_restart: Callable[[], None] | None = None,
        metrics: GatewayMetrics | None = None,
    ) -> None:
        if len(set(robot_names)) != len(robot_names) or not robot_names:
            raise FlagServerError(
                f"robot names must be distinct and at least one: {list(robot_names)}")
        missing = set(robot_names) - set(stale_after_s)
        if missing:
            raise FlagServerError(f"stale_after_s has no limit for {sorted(missing)}")
        self.config = config
        self.robot_names = tuple(robot_names)
        self._on_recalibrate = on_recalibrate
        self._stale_after_s = {name: float(stale_after_s[name]) for name in robot_names}
        self._on_restart = on_restart
        self._metrics = metrics
        self._child: _Child | None = None
        self._latest: dict[str, RobotStatus] = {}
        self._supervisor: asyncio.Task | None = None
        self._running = False
        self.restarts = 0

    @property
    def endpoint(self) -> str:
        return self.config.endpoint

    @property
    def namespace_index(self) -> int:
        """Index of ``urn:cdpr-gateway`` in the server's namespace array (after start)."""
        return self._child.namespace_index if self._child is not None else 0

    @property
    def pid(self) -> int | None:
        """The child's process id (None while there is none)."""
        return self._child.process.pid if self._child is not None else None

    async def start(self) -> None:
        """Start the child and wait until it serves; FlagServerError says why it did not."""
        if self._running:
            raise FlagServerError("the flag server is already running")
        self._child = await self._spawn()
        self._running = True
        self._supervisor = asyncio.create_task(self._supervise(), name="opcua-supervisor")

    async def publish(self, robot_name: str, status: RobotStatus) -> None:
        """Hand ``status`` to the child (never waits on it); kept for a restarted child.

        Raises FlagServerError for an unknown robot or when not running.
        """
        if not self._running:
            raise FlagServerError("publish before start (or after stop)")
        if robot_name not in self._stale_after_s:
            raise FlagServerError(
                f"unknown robot {robot_name!r}; known: {', '.join(self.robot_names)}")
        self._latest[robot_name] = status
        if self._child is not None:
            self._child.send(("publish", robot_name, status))

    async def stop(self) -> None:
        """Let the child publish what it was sent, close its sessions and exit. Safe twice."""
        self._running = False
        if self._supervisor is not None:
            self._supervisor.cancel()
            await asyncio.gather(self._supervisor, return_exceptions=True)
            self._supervisor = None
        child, self._child = self._child, None
        self._latest.clear()
        if child is not None:
            await self._end(child, graceful=True)

    # ------------------------------------------------------------------ internals
    async def _spawn(self) -> _Child:
        answers_read, answers_write = os.pipe()
        os.set_blocking(answers_write, False)  # an answer nobody reads is dropped, not waited on
        try:
            process = await asyncio.create_subprocess_exec(
                sys.executable, "-m", "gateway.opcua.process", str(answers_read),
                stdin=asyncio.subprocess.PIPE, stdout=asyncio.subprocess.PIPE,
                pass_fds=(answers_read,))
        except OSError as error:
            os.close(answers_write)
            raise FlagServerError(f"cannot start the OPC-UA process: {error}") from error
        finally:
            os.close(answers_read)
        child = _Child(process, answers_write, time.monotonic())
        level = logging.getLevelName(logging.getLogger().getEffectiveLevel())
        child.send(_Setup(self.config, self.robot_names, self._stale_after_s, level))
        try:
            assert process.stdout is not None  # stdout=PIPE
            reply = await asyncio.wait_for(_read_frame(process.stdout), _START_TIMEOUT_S)
        except TimeoutError:
            reply = ("failed", f"the OPC-UA process did not start within {_START_TIMEOUT_S:g} s")
        except asyncio.CancelledError:  # stopped while starting: leave no child behind
            await self._end(child, graceful=False)
            raise
        if not reply or reply[0] != "started":
            await self._end(child, graceful=False)
            raise FlagServerError(reply[1] if reply else
                                  f"the OPC-UA process exited ({process.returncode})")
        child.namespace_index = reply[1]
        child.reader = asyncio.create_task(self._serve_calls(child), name="opcua-calls")
        _log.info("event=opcua_process_started pid=%d", process.pid)
        return child

    async def _serve_calls(self, child: _Child) -> None:
        """Answer the child's Recalibrate calls and take its counts until its stdout closes."""
        stdout = child.process.stdout
        assert stdout is not None  # stdout=PIPE
        while (message := await _read_frame(stdout)) is not None:
            if message[0] == "count":
                _, counter, labels = message
                if self._metrics is not None and counter in _RELAYED_COUNTERS:
                    metric = getattr(self._metrics, counter)
                    (metric.labels(*labels) if labels else metric).inc()
                continue
            _, call_id, robot, user = message
            try:
                text = (self._on_recalibrate(robot, user) if self._on_recalibrate else None) \
                    or "accepted"
                answer = (call_id, False, text)
            except RecalibrationRefused as error:
                answer = (call_id, True, str(error))
            except Exception as error:  # a bug must not leave the operator without an answer
                _log.exception("event=recalibrate_relay_failed robot=%s user=%s", robot, user)
                answer = (call_id, True, f"internal error: {error!r}")
            with contextlib.suppress(OSError):  # the child is gone or not reading
                os.write(child.answers_fd, _frame(answer))

    async def _supervise(self) -> None:
        """Replace the child when it dies (or was killed as hung), with a back-off."""
        delay_s = _RESTART_DELAYS_S[0]
        while True:
            child = self._child
            assert child is not None  # supervised while a child runs
            returncode = await child.process.wait()
            await self._end(child, graceful=False)
            self._child = None
            self.restarts += 1
            _log.error("event=opcua_server_failed pid=%d returncode=%s action=restart "
                       "delay_s=%g", child.process.pid, returncode, delay_s)
            if self._on_restart is not None:
                self._on_restart()
            if time.monotonic() - child.started_s > _RESET_BACKOFF_AFTER_S:
                delay_s = _RESTART_DELAYS_S[0]
            while self._child is None:
                await asyncio.sleep(delay_s)
                delay_s = min(2 * delay_s, _RESTART_DELAYS_S[1])
                try:
                    new = await self._spawn()
                except FlagServerError as error:
                    _log.error("event=opcua_server_restart_failed error=%r", str(error))
                    continue
                # No await between these: every status published from here on follows.
                self._child = new
                for robot, status in self._latest.items():
                    new.send(("publish", robot, status))
            _log.warning("event=opcua_server_restarted pid=%d restarts=%d",
                         self._child.process.pid, self.restarts)

    async def _end(self, child: _Child, *, graceful: bool) -> None:
        process = child.process
        if graceful and process.returncode is None:
            child.send(("stop",))
            if process.stdin is not None:
                process.stdin.close()  # flushes what is queued first
            with contextlib.suppress(TimeoutError):
                await asyncio.wait_for(process.wait(), _STOP_WAIT_S)
        if process.returncode is None:
            with contextlib.suppress(ProcessLookupError):
                process.kill()
            await process.wait()
        if process.stdin is not None:
            process.stdin.close()
        if child.reader is not None and child.reader is not asyncio.current_task():
            child.reader.cancel()
            await asyncio.gather(child.reader, return_exceptions=True)
        with contextlib.suppress(OSError):
            os.close(child.answers_fd)
        child.answers_fd = -1


# --------------------------------------------------------------------------- child side


#: The FlagServer counters the child sends to the gateway (GatewayMetrics attributes).
_RELAYED_COUNTERS = frozenset({"opcua_login_failures", "opcua_login_lockouts"})


class _CountRelay:
    """FlagServer's ``metrics`` in the child: each count goes to the gateway as a message,
    and the gateway's GatewayMetrics counts it (the child serves no /metrics)."""

    def __init__(self, out_fd: int, counter: str = "", labels: tuple[str, ...] = ()) -> None:
        self._out_fd, self._counter, self._labels = out_fd, counter, labels

    def __getattr__(self, counter: str) -> _CountRelay:
        if counter not in _RELAYED_COUNTERS:
            raise AttributeError(counter)
        return _CountRelay(self._out_fd, counter)

    def labels(self, *labels: str) -> _CountRelay:
        return _CountRelay(self._out_fd, self._counter, labels)

    def inc(self) -> None:
        _write_frame(self._out_fd, ("count", self._counter, self._labels))


class _RecalibrateRelay:
    """FlagServer's ``on_recalibrate`` in the child: ask the gateway, wait for its answer.

    Blocks the child's event loop for the round trip (milliseconds; at most
    ``_ANSWER_TIMEOUT_S``): only operators call it, and nothing of the ADS path
    runs here."""

    def __init__(self, out_fd: int, answers_fd: int) -> None:
        self._out_fd, self._answers_fd, self._call_id = out_fd, answers_fd, 0

    def __call__(self, robot: str, user: str) -> str:
        self._call_id += 1
        _write_frame(self._out_fd, ("recalibrate", self._call_id, robot, user))
        deadline_s = time.monotonic() + _ANSWER_TIMEOUT_S
        while (left_s := deadline_s - time.monotonic()) > 0:
            if not select.select([self._answers_fd], [], [], left_s)[0]:
                break
            answer = self._read_answer()
            if answer is None:
                break
            call_id, refused, text = answer
            if call_id != self._call_id:
                continue  # the late answer of a call that timed out
            if refused:
                raise RecalibrationRefused(text)
            return text
        raise RecalibrationRefused(f"the gateway did not answer within {_ANSWER_TIMEOUT_S:g} s")

    def _read_answer(self) -> tuple[int, bool, str] | None:
        header = self._read_exactly(4)
        if header is None:
            return None
        body = self._read_exactly(int.from_bytes(header, "big"))
        return pickle.loads(body) if body is not None else None

    def _read_exactly(self, size: int) -> bytes | None:
        data = b""
        while len(data) < size:
            chunk = os.read(self._answers_fd, size - len(data))
            if not chunk:
                return None
            data += chunk
        return data


class _Feed:
    """Publishes the gateway's statuses; "not safe" for a robot whose statuses stopped."""

    def __init__(self, server: FlagServer, stale_after_s: Mapping[str, float]) -> None:
        self._server = server
        self._stale_after_s = stale_after_s
        now = time.monotonic()
        self._last = {robot: RobotStatus() for robot in stale_after_s}
        self._received_s = dict.fromkeys(stale_after_s, now)
        self._stale: set[str] = set()

    async def publish(self, robot: str, status: RobotStatus) -> None:
        self._last[robot], self._received_s[robot] = status, time.monotonic()
        if robot in self._stale:
            self._stale.discard(robot)
            _log.warning("event=opcua_feed_restored robot=%s", robot)
        await self._safe_publish(robot, status)

    async def not_safe(self, robot: str) -> None:
        await self._safe_publish(robot, dataclasses.replace(self._last[robot],
                                                            safe_to_proceed=False))

    async def watch(self) -> None:
        while True:
            now = time.monotonic()
            for robot, limit_s in self._stale_after_s.items():
                if robot not in self._stale and now - self._received_s[robot] > limit_s:
                    self._stale.add(robot)
                    _log.error("event=opcua_feed_stale robot=%s limit_ms=%.0f (no status from "
                               "the gateway process) action=publish_not_safe", robot,
                               1000 * limit_s)
                    await self.not_safe(robot)
            due = [self._received_s[r] + s for r, s in self._stale_after_s.items()
                   if r not in self._stale]
            await asyncio.sleep(max(0.01, min(due, default=now + 0.1) - time.monotonic()))

    async def _safe_publish(self, robot: str, status: RobotStatus) -> None:
        try:
            await self._server.publish(robot, status)
        except FlagServerError as error:
            _log.error("event=opcua_publish_failed robot=%s error=%r", robot, str(error))


async def _serve_child(out_fd: int, answers_fd: int) -> int:
    loop = asyncio.get_running_loop()
    reader = asyncio.StreamReader()
    await loop.connect_read_pipe(lambda: asyncio.StreamReaderProtocol(reader),
                                 os.fdopen(0, "rb", buffering=0))
    setup: _Setup | None = await _read_frame(reader)
    if setup is None:
        return 1
    from gateway.logs import configure_logging
    from gateway.opcua.server import FlagServer  # asyncua: loaded in the child only

    configure_logging(setup.log_level)
    server = FlagServer(setup.config, setup.robot_names,
                        on_recalibrate=_RecalibrateRelay(out_fd, answers_fd),
                        metrics=_CountRelay(out_fd))  # type: ignore[arg-type]
    try:
        await server.start()
    except (FlagServerError, OSError) as error:
        _write_frame(out_fd, ("failed", str(error)))
        return 1
    # The address space lives as long as the process: keep it out of the GC's scans.
    gc.collect()
    gc.freeze()
    _write_frame(out_fd, ("started", server.namespace_index))
    feed = _Feed(server, setup.stale_after_s)
    watchdog = asyncio.create_task(feed.watch())
    message = None
    try:
        while (message := await _read_frame(reader)) is not None and message[0] == "publish":
            await feed.publish(message[1], message[2])
    finally:
        watchdog.cancel()
        if message is None:  # stdin closed without "stop": the gateway process is gone
            _log.error("event=opcua_gateway_gone action=publish_not_safe_and_exit")
            for robot in setup.robot_names:
                await feed.not_safe(robot)
        await server.stop()
    return 0


def main(argv: Sequence[str]) -> int:
    """The child: ``python -m gateway.opcua.process ANSWERS_FD`` (started by FlagServerProcess)."""
    answers_fd = int(argv[1])
    out_fd = os.dup(1)  # frames only: stray prints go to stderr
    os.dup2(2, 1)
    for signum in (signal.SIGINT, signal.SIGTERM):
        signal.signal(signum, signal.SIG_IGN)  # the gateway says when to stop
    with contextlib.suppress(OSError):
        os.nice(_CHILD_NICENESS)
    return asyncio.run(_serve_child(out_fd, answers_fd))


if __name__ == "__main__":
    sys.exit(main(sys.argv))

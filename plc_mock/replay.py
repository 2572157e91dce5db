"""What one mock-PLC cycle does with the next sample of a recording or scenario.

Owns the sample feed and the cycle body that ``plc_mock.task.PlcTask`` calls:

* ``TorqueFeed`` hands out the torque rows in order, from a recording (one
  array) or a scenario simulated on the fly (chunks computed ahead in a
  background thread, so the cycle only slices bytes). With ``loop`` it starts
  over at row 0 after the last one.
* ``Replay`` is the cycle body: cycle ``k`` writes row ``k`` (of the looped
  sequence) into the ST program's torque input as the EL7211s would deliver it
  (``TorqueScale``: INT counts of 1/1000 of the motor's rated current) and runs
  MAIN, which scales it back to N·m. Without the program it fills the ring
  buffer itself, with the same quantised torques, exactly as docs/INTERFACES.md
  section 3 says: ``aTorqueBuffer[k MOD 512] = (k, nDcTime, torques)``,
  ``nSampleCount = k + 1``, ``bAtStop = TRUE``, ``nStopId = 1``.
"""

from __future__ import annotations

import math
import queue
import struct
import threading
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass

import numpy as np

__all__ = ["ProgramInputs", "Replay", "TorqueFeed", "TorqueScale", "TorqueSourceError",
           "RING_LENGTH", "TORQUE_SAMPLE", "chunks_of_scenario"]

# ST_TorqueSample (docs/INTERFACES.md section 3, pack_mode 1): nSeq UDINT, nDcTime
# ULINT, afTorque ARRAY[1..4] OF REAL. Checked against the ST sources' layout
# when a no-program Replay is built, so a change cannot go unnoticed.
TORQUE_SAMPLE = struct.Struct("<IQ4f")
RING_LENGTH = 512
DC_TICKS_PER_CYCLE = 100_000  # 10 ms in 100 ns units
_ROW = struct.Struct("<4f")   # a feed row: four REAL torques, N·m
_RAW = struct.Struct("<4h")   # GVL_IO.aiTorqueRaw: four INT counts
_INT_MIN, _INT_MAX = -32768, 32767


class TorqueSourceError(RuntimeError):
    """The recording or simulation behind a ``TorqueFeed`` failed mid-run."""


class TorqueFeed:
    """Torque rows (16 bytes: four little-endian REAL, N·m) in order.

    ``make_chunks`` returns a fresh iterator of (n, 4) arrays from the start
    of the source; with ``loop`` it is called again after the last chunk.
    Chunks are packed ``prefetch`` ahead by a daemon thread.
    """

    _END = object()

    def __init__(self, make_chunks: Callable[[], Iterable[np.ndarray]], *, loop: bool = False,
                 prefetch: int = 2) -> None:
        self._make_chunks = make_chunks
        self._loop = loop
        self._queue: queue.Queue = queue.Queue(maxsize=prefetch)
        self._current = b""
        self._position = 0
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._produce, name="torque-feed", daemon=True)
        self._thread.start()

    @classmethod
    def from_array(cls, torque: np.ndarray, *, loop: bool = False) -> TorqueFeed:
        torque = _checked(torque)
        return cls(lambda: iter([torque]), loop=loop)

    def _produce(self) -> None:
        try:
            while True:
                produced = False
                for chunk in self._make_chunks():
                    chunk = _checked(chunk)
                    self._queue.put(chunk.astype("<f4").tobytes())
                    produced = True
                if not (self._loop and produced):
                    break
        except BaseException as error:  # handed to the cycle, never lost
            self._error = error
        self._queue.put(self._END)

    def next_row(self) -> bytes | None:
        """The next row, or None after the last one (never, with ``loop``)."""
        if self._position >= len(self._current):
            item = self._queue.get()
            if item is self._END:
                self._queue.put(self._END)  # stay at the end
                if self._error is not None:
                    raise TorqueSourceError(f"torque source failed: {self._error}") from self._error
                return None
            self._current, self._position = item, 0
        row = self._current[self._position:self._position + 16]
        self._position += 16
        return row


def _checked(torque: np.ndarray) -> np.ndarray:
    torque = np.asarray(torque, dtype=np.float64)
    if torque.ndim != 2 or torque.shape[1] != 4 or len(torque) == 0:
        raise ValueError(f"torque must be a non-empty n x 4 array, got shape {torque.shape}")
    return torque


def chunks_of_scenario(name: str, seed: int, hours: float | None,
                       chunk_samples: int = 30_000) -> Callable[[], Iterator[np.ndarray]]:
    """A ``make_chunks`` for ``TorqueFeed`` simulating scenario ``name`` on the fly.

    Raises ``plc_mock.scenarios.UnknownScenarioError`` (it lists the known
    names) or ValueError for bad hours, at once, not in the feed thread.
    """
    from plc_mock.scenarios import get_scenario
    from plc_mock.simulator import iter_chunks

    run = get_scenario(name).build(seed=seed, hours=hours)
    # The simulator imports scipy.signal when it first filters, here in the feed thread;
    # that import would hold the interpreter for seconds while the PLC cycle runs. Now,
    # before serving, it costs only start-up time.
    import scipy.signal  # noqa: F401

    def make_chunks() -> Iterator[np.ndarray]:
        for chunk in iter_chunks(run.schedule, run.duration_s, seed=seed,
                                 parameters=run.parameters, chunk_samples=chunk_samples):
            yield chunk.torque_nm

    return make_chunks


@dataclass(frozen=True)
class ProgramInputs:
    """The ST symbols the mock writes before each cycle, or reads the torque scale from."""

    torque_raw: str = "GVL_IO.aiTorqueRaw"  # ARRAY[1..4] OF INT, 1/1000 of rated current
    rated_current: str = "GVL_IO.fMotorRatedCurrent"  # REAL, A
    torque_constant: str = "GVL_IO.fMotorTorqueConstant"  # REAL, N·m/A
    hold_at_stop: str = "GVL_IO.bHoldAtStop"  # replay: the toolpath rests at stop 1


@dataclass(frozen=True)
class TorqueScale:
    """The EL7211 torque PDO: an INT in thousandths of the motor's rated current.

    ``counts`` is what the drive reports for a torque (nearest count, saturating
    at the INT's range; the drive cannot report a non-number, so NaN is refused);
    ``newton_metres`` is FB_TorqueSampler's scaling back, as a REAL.
    """

    rated_current_a: float
    torque_constant_nm_per_a: float

    @classmethod
    def of(cls, runtime, inputs: ProgramInputs | None = None) -> TorqueScale:
        """The scale the ST sources declare (GVL_IO's motor data)."""
        inputs = inputs or ProgramInputs()
        scale = cls(runtime.get(inputs.rated_current), runtime.get(inputs.torque_constant))
        if not scale.nm_per_count > 0:
            raise ValueError(f"{inputs.rated_current} x {inputs.torque_constant} must be > 0, "
                             f"got {scale.rated_current_a} x {scale.torque_constant_nm_per_a}")
        return scale

    @property
    def nm_per_count(self) -> float:
        return self.rated_current_a * self.torque_constant_nm_per_a / 1000

    def counts(self, torque_nm: float) -> int:
        if math.isnan(torque_nm):
            raise ValueError("a NaN torque cannot be sent as an EL7211 INT")
        if math.isinf(torque_nm):
            return _INT_MAX if torque_nm > 0 else _INT_MIN
        return max(_INT_MIN, min(_INT_MAX, round(torque_nm / self.nm_per_count)))

    def newton_metres(self, counts: int) -> float:
        # the order of FB_TorqueSampler: raw * 0.001 * rated current * torque constant
        return counts * 0.001 * self.rated_current_a * self.torque_constant_nm_per_a


@dataclass(frozen=True)
class _RingSymbols:
    """GVL_CDPR symbols the no-program cycle writes itself."""

    ring: str = "GVL_CDPR.aTorqueBuffer"
    sample_count: str = "GVL_CDPR.nSampleCount"
    at_stop: str = "GVL_CDPR.bAtStop"
    stop_id: str = "GVL_CDPR.nStopId"


class Replay:
    """Cycle body: feeds ``feed`` into ``runtime`` (the ST executor's runtime).

    ``dc_time(k)`` is cycle ``k``'s DC time (100 ns since 1601). Calling the
    body for cycle ``k`` returns False when the feed has ended (nothing was
    written), True otherwise.
    """

    def __init__(self, runtime, feed: TorqueFeed, dc_time: Callable[[int], int], *,
                 run_program: bool = True, hold_at_stop: bool = True,
                 inputs: ProgramInputs | None = None) -> None:
        self.runtime = runtime
        self.feed = feed
        self.dc_time = dc_time
        self.run_program = run_program
        self.inputs = inputs or ProgramInputs()
        self.scale = TorqueScale.of(runtime, self.inputs)
        self._ring = _RingSymbols()
        if run_program:
            # Replay rests at stop 1 (docs/INTERFACES.md section 3); --toolpath lets
            # the ST toolpath travel its stops instead.
            runtime.write_bytes(self.inputs.hold_at_stop, b"\x01" if hold_at_stop else b"\x00")
        else:
            size = runtime.resolve(self._ring.ring).size
            if size != RING_LENGTH * TORQUE_SAMPLE.size:
                raise ValueError(
                    f"{self._ring.ring} is {size} bytes in the ST sources; the mock writes"
                    f" {RING_LENGTH} x {TORQUE_SAMPLE.size}-byte ST_TorqueSample")
            runtime.write_bytes(self._ring.at_stop, b"\x01")
            runtime.write_bytes(self._ring.stop_id, struct.pack("<H", 1))

    def __call__(self, k: int) -> bool:
        torque = self.feed.next_row()
        if torque is None:
            return False
        runtime = self.runtime
        try:
            counts = [self.scale.counts(v) for v in _ROW.unpack(torque)]
        except ValueError as error:
            raise TorqueSourceError(f"torque row {k}: {error}") from None
        runtime.write_bytes(self.inputs.torque_raw, _RAW.pack(*counts))
        if self.run_program:
            runtime.cycle()
            return True
        ring = self._ring
        recorded = _ROW.pack(*(self.scale.newton_metres(c) for c in counts))
        sample = struct.pack("<IQ", k & 0xFFFFFFFF, self.dc_time(k)) + recorded
        runtime.write_bytes(f"{ring.ring}[{k % RING_LENGTH}]", sample)
        runtime.write_bytes(ring.sample_count, struct.pack("<I", (k + 1) & 0xFFFFFFFF))
        runtime.write_bytes(ring.at_stop, b"\x01")
        runtime.write_bytes(ring.stop_id, struct.pack("<H", 1))
        return True

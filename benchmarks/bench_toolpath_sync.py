"""Toolpath synchronisation: do the four winch axes start and finish each move together, and
do their lengths always belong to one platform pose?

Runs ``cdpr-plc-mock serve --scenario calm --toolpath`` (the project's ST, FB_CdprToolpath
feeding the axes' external set-point generators) and ``cdpr-gateway run`` against it, as
subprocesses at ``--speed SPEED``. The gateway calibrates at each stop and releases each move
through FB_AnomalyGate; an independent pyads client polls, in one ADS sum read (one PLC
cycle's values), ``GVL_CDPR.nSampleCount`` and ``GVL_IO.aAxis[i].NcToPlc.ActPos`` of the four
axes every ~10 ms until ``MOVES`` moves were seen.

Per move: the spread (max - min over the axes) of the PLC time at which each axis first and
last changed length. Per sample while moving: the RMS residual of a least-squares fit of one
platform position to the four lengths, with F_CableLength's kinematics (point mass, pulley
exits at (+-0.653, +-0.397, 1.6) m). For comparison the same residual is computed offline for
the former per-axis moves (MC_MoveAbsolute with the same 50 mm/s and 200 mm/s^2 on every axis,
the mock's trapezoid), sampled every 10 ms over the same stops.

Figures go to docs/PLC.md (``DOC``). Reproduce: ``.venv/bin/python -m benchmarks toolpath_sync``.
"""

from __future__ import annotations

import os
import re
import tempfile
import time
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from plc_mock.process import start_mock
from plc_mock.st.stdlib import _trapezoid
from tools.gateway_process import GatewayProcess

DOC = "PLC.md"
SPEED = 1.0
GATE_FAULTS = (10, 11, 12, 13)  # E_GateReason values that latch until a reset edge
MOVES = 4
IP = "127.0.0.33"
OPCUA_PORT = 4873
METRICS_PORT = 9873
TIMEOUT_S = 400.0
PULLEYS_M = np.array([[-0.653, -0.397, 1.6], [0.653, -0.397, 1.6],
                      [0.653, 0.397, 1.6], [-0.653, 0.397, 1.6]])
# FB_CdprToolpath's stops (m) and the former equal per-axis profile (mm/s, mm/s^2).
STOPS_M = [(0.0, 0.0, 0.70), (0.10, 0.0, 0.70), (0.10, 0.08, 0.65), (-0.05, 0.05, 0.75)]
FORMER_VELOCITY, FORMER_ACCELERATION = 50.0, 200.0
TARGET_SPREAD_S, TARGET_RESIDUAL_MM = 0.1, 0.5
CONFIG = """
[opcua]
endpoint = "opc.tcp://{ip}:{opcua}/cdpr-gateway"
allow_insecure_read = true
security_policies = []

[detector]
method = "adaptive"
calibration_s = 10.0

[[robots]]
name = "cdpr1"
source = "ads"
ip = "{ip}"
ams_net_id = "{ip}.1.1"
ams_port = 851

[metrics]
enabled = false
host = "{ip}"
port = {metrics}

[models]
directory = "{models}"
"""


def lengths_mm(pose_m: np.ndarray) -> np.ndarray:
    return 1000.0 * np.linalg.norm(PULLEYS_M - pose_m, axis=1)


def residual_mm(lengths: np.ndarray, guess: np.ndarray) -> float:
    """RMS residual of the least-squares platform position for four cable lengths."""
    fit = least_squares(lambda p: lengths_mm(p) - lengths, x0=guess, xtol=1e-12, ftol=1e-12)
    return float(np.sqrt(np.mean(fit.fun ** 2)))


def former_residuals_mm() -> list[float]:
    """Worst residual per move of the former equal per-axis trapezoids, sampled every 10 ms."""
    worst = []
    for start, end in zip(STOPS_M, STOPS_M[1:] + STOPS_M[:1], strict=True):
        l0, l1 = lengths_mm(np.array(start)), lengths_mm(np.array(end))
        profiles = [_trapezoid(a, 0.0, b, FORMER_VELOCITY, FORMER_ACCELERATION,
                               FORMER_ACCELERATION) for a, b in zip(l0, l1, strict=True)]
        duration = max(s[-1][0] + s[-1][1] for s in profiles)
        samples = []
        for t in np.arange(0.0, duration + 0.01, 0.01):
            samples.append([_at(segments, t, b) for segments, b in zip(profiles, l1, strict=True)])
        worst.append(max(residual_mm(np.array(s), np.array(start)) for s in samples))
    return worst


def _at(segments: list[tuple], t: float, target: float) -> float:
    for t0, duration, p0, v0, a in segments:
        if t < t0 + duration:
            tau = t - t0
            return p0 + v0 * tau + 0.5 * a * tau * tau
    return target


def _poll(mock, moves: int, deadline: float) -> tuple[list[tuple[int, np.ndarray]], int]:
    """(nSampleCount, four ActPos) snapshots until ``moves`` moves have ended, and the number
    of operator resets given: a latched gate fault (the gateway's heartbeat late on a busy
    machine) gets a reset edge, as an operator would give it."""
    import pyads

    axes = [f"GVL_IO.aAxis[{i}].NcToPlc.ActPos" for i in range(1, 5)]
    names = ["GVL_CDPR.nSampleCount", "GVL_CDPR.eGateReason", *axes]
    plc = pyads.Connection(mock.ams_net_id, mock.ams_port, mock.ip)
    plc.open()
    snapshots: list[tuple[int, np.ndarray]] = []
    ended, moving, resets, pressed = 0, False, 0, False
    try:
        while ended < moves and time.monotonic() < deadline:
            values = plc.read_list_by_name(names)
            fault = values["GVL_CDPR.eGateReason"] in GATE_FAULTS
            if fault or pressed:
                plc.write_by_name("GVL_IO.bReset", fault and not pressed, pyads.PLCTYPE_BOOL)
                resets += fault and not pressed
                pressed = fault and not pressed
            snapshot = (int(values[names[0]]), np.array([values[n] for n in axes]))
            if snapshots and snapshot[0] == snapshots[-1][0]:
                time.sleep(0.002)
                continue
            changed = bool(snapshots) and not np.array_equal(snapshot[1], snapshots[-1][1])
            if moving and not changed:
                ended += 1
            moving = changed
            snapshots.append(snapshot)
            time.sleep(0.005)
    finally:
        plc.close()
    return snapshots, resets


def _moves(snapshots: list[tuple[int, np.ndarray]]) -> list[dict]:
    """Per move: start/finish PLC time of each axis (s) and the residual of each sample."""
    counts = np.array([c for c, _ in snapshots])
    lengths = np.array([lengths for _, lengths in snapshots])
    changed = np.abs(np.diff(lengths, axis=0)) > 0.0          # (n-1, 4): axis i moved
    any_moving = changed.any(axis=1)
    moves, k = [], 0
    while k < len(any_moving):
        if not any_moving[k]:
            k += 1
            continue
        end = k
        while end < len(any_moving) and any_moving[end]:
            end += 1
        block = changed[k:end]
        # A change seen between snapshot j and j+1 happened in a cycle after count[j].
        starts = [counts[k + int(np.argmax(block[:, i]))] for i in range(4)]
        finishes = [counts[k + len(block) - int(np.argmax(block[::-1, i]))] for i in range(4)]
        guess = np.array(STOPS_M[0])
        residuals = [residual_mm(lengths[j], guess) for j in range(k + 1, end + 1)]
        moves.append({"start_spread_s": (max(starts) - min(starts)) * 0.01,
                      "finish_spread_s": (max(finishes) - min(finishes)) * 0.01,
                      "duration_s": (max(finishes) - min(starts)) * 0.01,
                      "largest_cable_change_mm": float(np.max(np.abs(lengths[end] - lengths[k]))),
                      "samples": len(residuals),
                      "residual_rms_max_mm": max(residuals),
                      "residual_rms_median_mm": float(np.median(residuals))})
        k = end
    return moves


def run() -> dict:
    with tempfile.TemporaryDirectory() as folder:
        config = Path(folder) / "gateway.toml"
        config.write_text(CONFIG.format(ip=IP, opcua=OPCUA_PORT, metrics=METRICS_PORT,
                                        models=Path(folder) / "models"))
        mock = start_mock(["--scenario", "calm", "--toolpath", "--speed", str(SPEED),
                           "--ip", IP], timeout_s=60)
        gateway = GatewayProcess("--config", str(config), "--speed", str(SPEED))
        started = time.monotonic()
        try:
            snapshots, resets = _poll(mock, MOVES, started + TIMEOUT_S)
        finally:
            gateway.terminate(30)
            mock.stop()
    moves = _moves(snapshots)
    return {"speed": SPEED, "moves": moves, "snapshots": len(snapshots), "operator_resets": resets,
            "wall_s": round(time.monotonic() - started, 1),
            "load_average_1min_before": os.getloadavg()[0],
            "former_residual_max_mm": [round(x, 2) for x in former_residuals_mm()]}


def markdown(result: dict) -> str:
    lines = [
        "### Measured synchronisation",
        "",
        f"`cdpr-plc-mock serve --scenario calm --toolpath --speed {result['speed']:g}` with"
        " `cdpr-gateway run` releasing the moves; a pyads client reads nSampleCount and the four"
        " `NcToPlc.ActPos` in one sum read (one PLC cycle) every ~10 ms"
        f" ({result['snapshots']} snapshots; {result['operator_resets']} operator resets of a"
        f" gate fault were needed); {result.get('machine', '')},"
        f" {result.get('measured_on', '')}. Spreads are in PLC time (10 ms cycles); the"
        " residual is the RMS of a least-squares fit of one platform position to the four"
        f" lengths. Targets: spread <= {TARGET_SPREAD_S} s, residual <= {TARGET_RESIDUAL_MM} mm.",
        "",
        "| move | duration (s) | largest cable change (mm) | start spread (s) | finish spread (s)"
        " | residual median / max (mm) |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for n, move in enumerate(result["moves"], start=1):
        lines.append(
            f"| {n} | {move['duration_s']:.2f} | {move['largest_cable_change_mm']:.1f}"
            f" | {move['start_spread_s']:.2f} | {move['finish_spread_s']:.2f}"
            f" | {move['residual_rms_median_mm']:.1e} / {move['residual_rms_max_mm']:.1e} |")
    former = ", ".join(f"{x:.2f}" for x in result["former_residual_max_mm"])
    lines += [
        "",
        "The former per-axis moves (MC_MoveAbsolute, 50 mm/s and 200 mm/s^2 on every axis),"
        " computed offline with the same fit every 10 ms over the moves 1-2, 2-3, 3-4 and 4-1,"
        f" reach worst residuals of {former} mm.",
        "",
        "Reproduce: `.venv/bin/python -m benchmarks toolpath_sync`.",
    ]
    return "\n".join(lines)


if __name__ == "__main__":
    print(re.sub(r"\n{3,}", "\n\n", markdown(run())))

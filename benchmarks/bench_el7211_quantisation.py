"""What the EL7211's torque PDO (an INT in 1/1000 of the motor's rated current) does to the data.

The mock sends every simulated torque to the ST program as that INT
(``plc_mock.replay.TorqueScale``, scale read from GVL_IO) and FB_TorqueSampler
scales it back. This compares, on simulated recordings:

* the quantisation error (quantised minus simulated torque) with the drive
  noise already in the simulation: the residual about a 1 s moving average of
  the calm calibration segment, per motor;
* the adaptive detector's scores on the simulated and the quantised torques,
  and on a control: the simulated torques plus independent white noise of the
  quantisation error's standard deviation (any perturbation that small moves a
  borderline verdict; the control says how much of a change is only that).

    .venv/bin/python -m benchmarks.bench_el7211_quantisation [SCENARIO ...]   # prints
    .venv/bin/python -m benchmarks el7211_quantisation     # also docs/PERFORMANCE.md
"""

from __future__ import annotations

import sys

import numpy as np

SCENARIOS = ("paper-04", "gust-cycles")
SEEDS = (0, 1, 2)
HOURS = 1.0


def _scale():
    from plc_mock.plc import DEFAULT_PROJECT_DIR
    from plc_mock.replay import TorqueScale
    from plc_mock.st import load_project

    return TorqueScale.of(load_project(DEFAULT_PROJECT_DIR).instantiate(programs=[]))


def _as_reported(scale, torque: np.ndarray) -> np.ndarray:
    """What the ring holds: the mock's own conversion, then a REAL."""
    convert = np.vectorize(lambda v: scale.newton_metres(scale.counts(float(v))), otypes=[float])
    return convert(torque).astype(np.float32).astype(np.float64)


def _noise_std(torque: np.ndarray, samples: int) -> np.ndarray:
    kernel = np.ones(100) / 100
    calm = torque[:samples]
    residual = np.stack([calm[:, i] - np.convolve(calm[:, i], kernel, mode="same")
                         for i in range(4)], axis=1)[100:-100]
    return residual.std(axis=0)


def run(scenarios: tuple[str, ...] = SCENARIOS) -> dict:
    from gateway.evaluate import evaluate_recording
    from plc_mock.simulator import simulate

    scale = _scale()
    rows = []
    for name, seed in ((n, s) for n in scenarios for s in SEEDS):
        rec = simulate(name, seed=seed, hours=HOURS)
        reported = _as_reported(scale, rec.torque_nm)
        calm = int(rec.calibration_s * 100)
        error = reported - rec.torque_nm
        control = rec.torque_nm + np.random.default_rng(seed).normal(0, error.std(),
                                                                     rec.torque_nm.shape)
        row = {"scenario": name, "seed": seed, "nm_per_count": scale.nm_per_count,
               "quantisation_std_mnm": float(error.std()) * 1e3,
               "noise_std_mnm": [round(float(v) * 1e3, 3) for v in _noise_std(rec.torque_nm,
                                                                              calm)]}
        for label, torque in (("simulated", rec.torque_nm), ("quantised", reported),
                              ("control", control)):
            result = evaluate_recording(rec.time_s, torque, rec.calibration_s, rec.labels,
                                        ["adaptive"])[0]
            score = result.score
            row[label] = {"tp_pct": score.tp_pct, "tn_pct": score.tn_pct,
                          "event_recall_pct": score.event_recall_pct,
                          "false_alarms_per_hour": score.false_alarms_per_hour,
                          "events_missed": sum(not e.detected for e in score.events),
                          "flagged_samples": int(result.anomaly.sum())}
        rows.append(row)
    return {"hours": HOURS, "runs": rows}


def markdown(result: dict) -> str:
    lines = [f"### EL7211 torque quantisation ({result['hours']:g} h simulated recordings)", "",
             "`python -m benchmarks el7211_quantisation`: each simulated torque sent as the "
             "EL7211 INT (1/1000 of the AM8112's rated current) and scaled back, against the "
             "drive noise already simulated; adaptive detector on the simulated torques, the "
             "quantised ones, and a control with white noise of the quantisation error's size.",
             "", "| scenario | seed | error std, mN·m | noise std, mN·m | false alarms/h "
             "simulated / quantised / control | TP % simulated / quantised |",
             "| --- | ---: | ---: | --- | --- | --- |"]
    for row in result["runs"]:
        fa = " / ".join(f"{row[k]['false_alarms_per_hour']:.2f}"
                        for k in ("simulated", "quantised", "control"))
        tp = " / ".join(f"{row[k]['tp_pct']:.2f}" for k in ("simulated", "quantised"))
        noise = ", ".join(f"{v:.2f}" for v in row["noise_std_mnm"])
        lines.append(f"| {row['scenario']} | {row['seed']} | {row['quantisation_std_mnm']:.3f} "
                     f"| {noise} | {fa} | {tp} |")
    return "\n".join(lines)


def main(argv: list[str]) -> int:
    for row in run(tuple(argv) or SCENARIOS)["runs"]:
        print(f"{row['scenario']} seed {row['seed']}: "
              f"one count {row['nm_per_count'] * 1e3:.4f} mN·m, "
              f"quantisation error std {row['quantisation_std_mnm']:.4f} mN·m, "
              f"drive noise std per motor {row['noise_std_mnm']} mN·m")
        for label in ("simulated", "quantised", "control"):
            s = row[label]
            print(f"  {label}: TP {s['tp_pct']:.2f} %  TN {s['tn_pct']:.2f} %  "
                  f"events {s['event_recall_pct']:.1f} %  false alarms/h "
                  f"{s['false_alarms_per_hour']:.2f}  flagged samples {s['flagged_samples']}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))

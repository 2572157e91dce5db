"""The spreads behind the runtime's model checks (docs/RUNTIME.md, "Which models are kept").

On calm simulated data (the mock's physics, drift on; and the same with AR(1)-coloured
noise added), for each seed: calibrate a detector on the first 10 s, then at offsets of
15..105 s measure

- a drift refit's threshold over the calibration's (fit_gmm on 10 s of calm windows, as
  RefitRequest.fit does): what REFIT_THRESHOLD_BOUND must allow;
- the median window distance on 2 s of fresh data over the calibration median
  (GmmModel.calm_median): what MEDIAN_RATIO_BAND must allow;
- per calibration, threshold / GmmModel.calm_high: what THRESHOLD_OVER_HIGH_MAX must allow;
- and, for models fitted on 10 s inside a gust (levels 1-3, 60-s gusts, 4 seeds, 3
  offsets), the same three figures on calm data after the gust: what the checks
  cannot catch.

Run: ``python -m studies.model_trust_spread [--seeds N]`` (10 seeds: ~2 min).
"""

from __future__ import annotations

import argparse

import numpy as np

from gateway.detector import Detector, params_for
from gateway.detector.model import fit_gmm, windows
from plc_mock.simulator import FanInterval, simulate_schedule
from tools.noise import coloured

PARAMS = params_for("adaptive", calibration_s=10.0)


def refit(torque: np.ndarray):
    p = PARAMS
    return fit_gmm(windows(torque, p.M), k_max=p.K_max, max_iter=p.refit_max_iter,
                   reg_covar=p.reg_covar, random_state=p.random_state,
                   threshold_mode=p.threshold_mode, threshold_scale=p.threshold_scale,
                   greedy=True)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10)
    seeds = parser.parse_args().seeds
    c, fresh = PARAMS.calibration_samples, PARAMS.samples(2.0)
    rows: dict[str, list[float]] = {}
    for seed in range(seeds):
        base = simulate_schedule([], 130.0, 10.0, seed=100 + seed).torque_nm
        for kind, torque in (("drive noise", base), ("AR(1) noise", coloured(base, seed))):
            detector = Detector(PARAMS)
            detector.process(torque[:c])
            model = detector.model_
            rows.setdefault(f"threshold / calm_high, {kind}", []).append(
                model.threshold / model.calm_high)
            for start in range(1500, 12000, 1500):
                rows.setdefault(f"refit threshold / calibration's, {kind}", []).append(
                    refit(torque[start:start + c]).threshold / model.threshold)
                distance, _ = model.distances(model.standardise(torque[start:start + fresh]),
                                              with_share=False)
                rows.setdefault(f"fresh 2 s median distance / calm_median, {kind}", []).append(
                    float(np.median(distance)) / model.calm_median)
    for level in (1, 2, 3):
        for seed in range(4):
            torque = simulate_schedule([FanInterval(20.0, 80.0, level)], 130.0, 10.0,
                                       seed=200 + seed).torque_nm
            detector = Detector(PARAMS)
            detector.process(torque[:c])
            calm_after = torque[10000:10000 + fresh]
            for start in (2500, 4000, 6000):
                gust_model = refit(torque[start:start + c])
                distance, _ = gust_model.distances(gust_model.standardise(calm_after),
                                                   with_share=False)
                for name, value in (
                        ("threshold / calibration's", gust_model.threshold
                         / detector.model_.threshold),
                        ("calm median distance / calm_median",
                         float(np.median(distance)) / gust_model.calm_median),
                        ("threshold / calm_high", gust_model.threshold / gust_model.calm_high)):
                    rows.setdefault(f"gust-fitted model: {name}", []).append(value)
    print(f"{seeds} seeds, calibration 10 s, adaptive defaults")
    for name, values in rows.items():
        v = np.array(values)
        print(f"{name:52s} n={v.size:3d} min {v.min():.3f} median {np.median(v):.3f} "
              f"max {v.max():.3f} sd {v.std():.3f}")


if __name__ == "__main__":
    main()

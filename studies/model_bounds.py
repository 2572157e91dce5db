"""What a fitted model of calm data looks like: the numbers behind the model-file checks.

Calibrates the ``adaptive`` (held-out threshold) and ``paper`` (in-sample)
detectors on many calm stretches - simulated scenarios at several seeds and
offsets, and coloured noise (AR(1), rho = 0.98, per drive, the hardest case
for a held-out threshold) - and prints, over all of them, the largest

* GMM threshold / sqrt(4M) (a whitened window's distance is chi-distributed
  with 4M degrees of freedom, so sqrt(4M) is its typical size), and over
  sqrt(4M) + sqrt(2 ln n), where the largest of n calm windows lies
  (``threshold/calm``; modelfile.calm_gmm_threshold),
* weight x trace of a component covariance / 4M (the EM identity bounds the
  weighted traces' sum by the data's, 4M in standardised coordinates),
* calm-test threshold / calm_factor (the whitened deviation power has mean 4),
* trace of the calm test's deviation covariance (standardised torques: <= 16).

docs/DETECTOR.md "Model file" quotes the result; the bounds in
gateway/detector/modelfile.py sit far above it. Run (about two minutes)::

    .venv/bin/python -m studies.model_bounds
"""

from __future__ import annotations

import numpy as np
from scipy import linalg

from gateway.detector import Detector, GmmModel, params_for
from gateway.detector.modelfile import PLAUSIBLE, calm_gmm_threshold
from plc_mock.simulator import simulate

SCENARIOS = ("calm", "drift-only", "gust-cycles", "paper-01", "paper-07")
SEEDS = (0, 1, 2)
CALIBRATIONS_S = (10.0, 30.0)
WINDOWS = (1, 5, 10)
BASE_NM = np.array([0.715, 0.504, 0.684, 0.566])


def coloured_noise(seconds: float, seed: int, rho: float = 0.98) -> np.ndarray:
    """Calm torques whose per-drive noise is AR(1) with coefficient ``rho``."""
    rng = np.random.default_rng(seed)
    n = int(seconds * 100)
    white = rng.normal(0.0, 0.002, (n, 4))
    noise = np.empty_like(white)
    noise[0] = white[0]
    for k in range(1, n):
        noise[k] = rho * noise[k - 1] + white[k]
    return np.round((BASE_NM + noise + rng.normal(0, 0.0005, (n, 1))) / 1e-4) * 1e-4


def covariance_traces(precision_cholesky: np.ndarray) -> np.ndarray:
    """trace(Sigma) of each factor P (P P' = Sigma^-1): the squared Frobenius norm of P^-1."""
    inverse = [linalg.solve_triangular(p, np.eye(p.shape[0]), lower=False)
               for p in precision_cholesky]
    return np.array([float((i * i).sum()) for i in inverse])


def measure(torque: np.ndarray, method: str, **overrides: float) -> dict[str, float]:
    detector = Detector(params_for(method, **overrides))
    detector.process(torque[: detector.params.calibration_samples])
    p, model = detector.params, detector.model_
    assert isinstance(model, GmmModel) and detector.fault_ is None
    dim = 4 * p.M
    traces = covariance_traces(model.precision_cholesky)
    row = {
        "threshold/sqrt(4M)": model.threshold / np.sqrt(dim) / p.threshold_scale,
        "threshold/calm": model.threshold / calm_gmm_threshold(p) / p.threshold_scale,
        "max w*tr/4M": float((model.weights * traces).max() / dim),
        "sum w*tr/4M": float((model.weights * traces).sum() / dim),
    }
    if detector.roughness_ is not None:
        row["rough/calm_factor"] = detector.roughness_.threshold / p.calm_factor
        row["rough tr"] = float(covariance_traces(detector.roughness_.precision_cholesky[None])[0])
    return row


def main() -> None:
    sources: list[tuple[str, np.ndarray]] = []  # calm stretches only
    for scenario in SCENARIOS:
        for seed in SEEDS:
            rec = simulate(scenario, seed=seed, hours=0.02)
            calm_s = min([start for start, _ in rec.labels] + [rec.duration_s])
            sources.append((f"{scenario}/{seed}", rec.torque_nm[: int(calm_s * 100)]))
    for seed in range(12):
        sources.append((f"ar1-0.98/{seed}", coloured_noise(max(CALIBRATIONS_S), seed)))
    for method in ("adaptive", "paper"):
        rows = [(f"{name} M={m} C={c:g}s", measure(torque, method, M=m, calibration_s=c))
                for name, torque in sources for m in WINDOWS for c in CALIBRATIONS_S
                if torque.shape[0] >= c * 100]
        print(f"{method}: {len(rows)} calibrations (M = {WINDOWS}, calibration {CALIBRATIONS_S} s)")
        for key in rows[0][1]:
            values = np.array([r[key] for _, r in rows])
            worst = rows[int(values.argmax())][0]
            print(f"  {key:20s} median {np.median(values):8.3f}  max {values.max():8.3f} ({worst})")
    # for contrast, not calm: a 30-s calibration of paper-01 takes in its first gust
    rec = simulate("paper-01", seed=0, hours=0.02)
    gust = measure(rec.torque_nm, "adaptive", calibration_s=30.0)
    print(f"adaptive calibrated over a gust (paper-01/0, C=30s, first gust at "
          f"{rec.labels[0][0]:g} s): threshold/calm {gust['threshold/calm']:.1f}")
    print(f"bounds of gateway/detector/modelfile.py: threshold/calm <= {PLAUSIBLE:g}, "
          f"w*tr/4M summed <= {PLAUSIBLE:g}, rough/calm_factor <= {4 * PLAUSIBLE:g}, "
          f"rough tr <= {4 * PLAUSIBLE:g}")


if __name__ == "__main__":
    main()

"""Benchmark: 12-run calibration, posterior, and one forward-model evaluation per run.

    .venv/bin/python benchmarks/bench_calibration.py [--posterior]

Figures, each with a baseline measured in the same run:

- forward model, 12 runs (predicted features of BENCH.md section 4) against the bare peak fits it contains
  (``features_from_psd`` on the 12 precomputed expected spectra): the linear-PSD part is the difference;
- the 12-run calibration (``calibrate`` on the bundled synthetic runs, default k_lambda, c_theta, q) against
  its own number of forward-model evaluations times one evaluation: the optimiser's overhead;
- with ``--posterior``: calibration + posterior (emcee on the surrogate) against the calibration alone.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np
import pyuff

from calibration.bench import BenchRuns, _welch_bins, bench_parameters, predict_channels, velocity_psd
from calibration.features import expected_welch, expected_welch_grid, features_from_psd, measure_features
from calibration.fit import MeasuredFeatures, calibrate
from calibration.gear import load_gear

BENCH = Path(__file__).resolve().parents[1] / "data" / "bench"
TRUTH = {"k_lambda": 1.0, "c_theta": 0.30, "C_phi": 3.0, "q": 1.0e-6}


def best(fn, repeat: int) -> float:
    out = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        out.append(time.perf_counter() - t0)
    return min(out)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--posterior", action="store_true")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args()
    gear = load_gear("bench-uav")
    manifest = json.loads((BENCH / "manifest.json").read_text())
    recs = [r for r in manifest["runs"] if r["format"] == "uff58b"]
    runs = BenchRuns.from_records(gear, [{"strut_outer_length": r["strut_outer_length"], "speed": r["speed"],
                                          "load": r["load"], "z_m": r["z_m"], "id": r["id"]} for r in recs])
    feats = [measure_features(np.asarray(pyuff.UFF(str(BENCH / r["file"])).read_sets()["data"]), r["fs"])
             for r in recs]
    measured = MeasuredFeatures.from_features(feats)

    predict_channels(gear, runs, TRUTH, bending=False)  # warm up (numba)
    bins = _welch_bins()
    P = expected_welch(bins, velocity_psd(bench_parameters(gear, runs, TRUTH), runs.z_m, TRUTH["q"],
                                          expected_welch_grid(bins), runs.noise_psd))
    t_fwd = best(lambda: predict_channels(gear, runs, TRUTH, bending=False), 5)
    t_fits = best(lambda: [features_from_psd(bins, P[k]) for k in range(runs.size)], 5)
    print(f"forward model, 12 runs:      {t_fwd * 1e3:7.1f} ms  ({t_fwd / 12 * 1e3:.1f} ms per run)")
    print(f"    baseline, the 12 bare peak fits: {t_fits * 1e3:7.1f} ms   ratio {t_fwd / t_fits:.2f}")

    start = {"k_lambda": 0.6, "c_theta": 0.42, "q": 6.5e-7}
    times, res = [], None
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        res = calibrate(gear, runs, measured, start=start)
        times.append(time.perf_counter() - t0)
    t_cal = min(times)
    print(f"calibration, 12 runs (k_lambda, c_theta, q; start -40/+40/-35 %): {t_cal:6.2f} s  "
          f"({res.nfev} forward evaluations; goal <= 10 s)")
    print(f"    baseline, {res.nfev} x one forward evaluation: {res.nfev * t_fwd:6.2f} s   "
          f"ratio {t_cal / (res.nfev * t_fwd):.2f}")
    if args.posterior:
        t0 = time.perf_counter()
        post = calibrate(gear, runs, measured, start=start, posterior=True, posterior_steps=1000)
        t_post = time.perf_counter() - t0
        p = post.posterior
        print(f"calibration + posterior ({p['walkers']} walkers x {p['steps']} steps on the surrogate): "
              f"{t_post:6.1f} s (goal <= 120 s); surrogate max error {p['surrogate_max_error']:.2f} u")
        print(f"    baseline, the calibration alone: {t_cal:6.2f} s   ratio {t_post / t_cal:.1f}")


if __name__ == "__main__":
    main()

"""Uncached prediction time (goal: <= 100 ms at the median), against a bare modal evaluation.

Calibrates the bundled bench runs once (in memory, no database), then times :func:`calibration.predict.predict`
at strut lengths 0.111-0.169 m (each a new condition: nothing is cached) with and without the bench
features, linearised and sample uncertainty: at 250 N, 12 m/s (unstable: one critical speed, limit-cycle
features) and at the gear's nominal 70 N over 6, 12 and 18 m/s (stable: linear spectra). Baseline in the same
run: one :func:`calibration.stability.modes` call at the same condition (the floor of any prediction). Prints
medians and ratios.

    .venv/bin/python benchmarks/bench_predict.py [--repeats 9]
"""

from __future__ import annotations

import argparse
import json
import statistics
import time

import numpy as np
import pyuff

from calibration.bench import BenchRuns, bench_parameters
from calibration.features import measure_features
from calibration.fit import MeasuredFeatures, calibrate
from calibration.gear import load_gear
from calibration.predict import Condition, predict
from calibration.stability import modes
from service.bootstrap import BENCH_DIR


def _calibration():
    gear = load_gear("bench-uav")
    manifest = json.loads((BENCH_DIR / "manifest.json").read_text())
    meta = [r for r in manifest["runs"] if r["format"] == "uff58b"]
    feats = [measure_features(np.asarray(pyuff.UFF(str(BENCH_DIR / r["file"])).read_sets()["data"], dtype=float),
                              r["fs"]) for r in meta]
    runs = BenchRuns.from_records(gear, [{k: r[k] for k in ("strut_outer_length", "speed", "load", "z_m", "id")}
                                         for r in meta])
    return gear, calibrate(gear, runs, MeasuredFeatures.from_features(feats), vary=("k_lambda", "c_theta", "q"))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=9, help="strut lengths timed per case and speed")
    ap.add_argument("--all", action="store_true", help="also samples uncertainty with features at 250 N (slow)")
    args = ap.parse_args()
    gear, cal = _calibration()
    lengths = np.linspace(0.111, 0.169, args.repeats)
    predict(gear, cal, Condition(0.13, 12.0, 250.0))  # compile the numba kernels
    base = []
    for L in lengths:
        runs = Condition(float(L), 12.0, 250.0).runs(gear)
        t = time.perf_counter()
        modes(bench_parameters(gear, runs, cal.values(), cal.variant))
        base.append(time.perf_counter() - t)
    b = statistics.median(base)
    print(f"baseline: one modal evaluation {b * 1e3:.2f} ms (median of {len(base)})")
    cases = [("250 N, 12 m/s (unstable)", 250.0, (12.0,)), ("70 N, 6-18 m/s (stable)", 70.0, (6.0, 12.0, 18.0))]
    for label, load, speeds in cases:
        for how in ("linearised", "samples"):
            for feats in (False, True):
                if how == "samples" and feats and load == 250.0 and not args.all:
                    continue  # 50 limit cycles per condition: minutes (--all to include)
                ts = []
                for V in speeds:
                    for k, L in enumerate(lengths):
                        cond = Condition(float(L) + 1e-6 * k * (how == "samples") + 1e-7 * feats, V, load)
                        t = time.perf_counter()
                        predict(gear, cal, cond, uncertainty=how, features=feats)
                        ts.append(time.perf_counter() - t)
                m = statistics.median(ts)
                print(f"{label:26s} uncertainty={how:10s} features={feats!s:5s}: median {m * 1e3:7.1f} ms "
                      f"(ratio {m / b:6.0f} to the baseline; {len(ts)} conditions)")


if __name__ == "__main__":
    main()

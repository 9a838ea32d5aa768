"""A prediction with bench features at an unstable condition: features from the branch's orbit against the time
simulations they replace, in the same run.

bench-uav, 250 N, 12 m/s (unstable: a stable limit cycle born at the torsional Hopf point near 27 m/s), strut
lengths 0.12-0.16 m, a calibration of k_lambda, c_theta, q with a given covariance (no fit: the cost is the
prediction's). Each condition new (nothing cached).

- before: the features by central differences of features re-extracted from 2p + 1 = 7 limit-cycle time
  simulations (``orbit_features=False``), and the ``limit_cycle`` block from the branch continued on the default
  mesh (:func:`calibration.cycles.limit_cycle_at`, over the prediction's range of Hopf points), as the prediction
  did before the orbit path;
- after: :func:`calibration.predict.predict` as it is (one branch computation, the features from the orbit and
  its Newton-corrected neighbours).

Prints each time, the medians, their ratio, and the largest difference of the eight predicted features and their
standard deviations, in units of the feature uncertainty floors (BENCH.md 5.3) and relative.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_predict_unstable.py [--repeats 3]
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from calibration.cycles import limit_cycle_at
from calibration.features.main_peak import FLOOR_AMPLITUDE_REL, FLOOR_FREQUENCY
from calibration.fit import CalibrationResult, ParameterEstimate
from calibration.gear import envelope, load_gear
from calibration.predict import LIMIT_CYCLE_LOW, Condition, _model_conditions, predict

SIGMA = np.diag([0.20, 0.02, 0.30]) ** 2  # ln k_lambda, ln c_theta, ln q


def _calibration() -> CalibrationResult:
    est = {n: ParameterEstimate(v, v * math.sqrt(SIGMA[i, i]), v, v / 10, v * 10, True)
           for i, (n, v) in enumerate((("k_lambda", 1.0), ("c_theta", 0.30), ("q", 1.0e-6)))}
    return CalibrationResult(parameters=est, correlation={}, chisqr=0.0, redchi=1.0, aic=0.0, bic=0.0, ndata=36,
                             nvarys=3, nfev=0, success=True, message="", residuals=[], warnings=[],
                             identifiability={}, method="least_squares", variant="paper", fixed={}, wall_time=0.0,
                             covariance=SIGMA.tolist())


def _flat(pred: dict) -> dict[str, float]:
    out = {}
    for key in ("frequency_hz", "amplitude", "frequency_std", "amplitude_std"):
        out["lateral " + key] = pred[key]
    for key in ("frequency_hz", "amplitude", "frequency_std", "amplitude_std"):
        out["torsion " + key] = pred["torsion"][key]
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--repeats", type=int, default=3, help="strut lengths timed")
    args = ap.parse_args()
    gear, cal = load_gear("bench-uav"), _calibration()
    predict(gear, cal, Condition(0.13, 12.0, 250.0), n_samples=400)                      # compile, warm caches
    predict(gear, cal, Condition(0.13, 12.0, 250.0), orbit_features=False, limit_cycle=False)
    before, after, cpu_b, cpu_a, d_u, d_rel = [], [], [], [], 0.0, 0.0
    worst = ""
    for L in np.linspace(0.12, 0.16, args.repeats):
        cond = Condition(float(L), 12.0, 250.0)
        t, c = time.perf_counter(), time.process_time()
        old = predict(gear, cal, cond, orbit_features=False, limit_cycle=False)
        runs = cond.runs(gear)
        lo, hi = old["speed_range"]
        lc_range = (min(lo, LIMIT_CYCLE_LOW * cond.speed), max(hi, envelope(gear)["speed"].hi))
        lc_old = limit_cycle_at(gear, cond.speed, lc_range, variant=cal.variant, z_m=float(runs.z_m[0]),
                                strut_outer_length=cond.strut_outer_length,
                                **_model_conditions(gear, runs, cal.values()))
        before.append(time.perf_counter() - t)
        cpu_b.append(time.process_time() - c)
        t, c = time.perf_counter(), time.process_time()
        new = predict(gear, cal, cond)
        after.append(time.perf_counter() - t)
        cpu_a.append(time.process_time() - c)
        assert new["stable"] == old["stable"] is False and new["predicted"]["source"] == "orbit"
        amp_rel = abs(new["limit_cycle"]["amplitudes"]["theta"] / lc_old["amplitudes"]["theta"] - 1.0)
        a, b = _flat(new["predicted"]), _flat(old["predicted"])
        for k in a:
            u = FLOOR_FREQUENCY if "frequency_hz" in k else FLOOR_AMPLITUDE_REL * abs(b[k.replace("_std", "")]) \
                if "amplitude" in k else math.nan
            if k.endswith("_std"):
                u = b[k]          # a standard deviation against itself
            du, dr = abs(a[k] - b[k]) / u, abs(a[k] - b[k]) / abs(b[k])
            if dr > d_rel:
                worst = f"{k} at L1 = {L:.3f} m"
            d_u, d_rel = max(d_u, du), max(d_rel, dr)
        print(f"L1 = {L:.3f} m: before {before[-1]:.3f} s (CPU {cpu_b[-1]:.3f} s), after {after[-1]:.3f} s "
              f"(CPU {cpu_a[-1]:.3f} s); limit-cycle theta amplitude "
              f"differs by {amp_rel:.1e} relative")
    mb, ma = statistics.median(before), statistics.median(after)
    print(f"median before {mb:.3f} s, after {ma:.3f} s: ratio before/after {mb / ma:.1f}x; CPU median before "
          f"{statistics.median(cpu_b):.3f} s, after {statistics.median(cpu_a):.3f} s")
    print(f"largest feature difference: {d_u:.3f} u, {d_rel:.1e} relative ({worst}; u the feature floors "
          f"{FLOOR_FREQUENCY} Hz, {FLOOR_AMPLITUDE_REL:.0%} of A_d; for a std, u = that std)")


if __name__ == "__main__":
    main()

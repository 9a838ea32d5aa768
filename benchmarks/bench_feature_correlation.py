"""Correlation of the features of one run, from the jackknife replicates (issue 10: why c_theta's +-2 SE
interval covers the truth 16-17 times in 20, not 19).

For each bundled synthetic scan run (data/bench/scan: lateral z_m = 0.08 m and torsion r = 0.05 m on one
simulated path), the delete-one-segment replicates of BENCH.md 5.3 are formed for both channels on the same
segments, and the correlation matrix of (f_d, A_d, zeta_d) of the two channels is printed. A calibration
that takes every feature as an independent measurement (residual / u) counts the same information more than
once where the correlations are strong, and its standard errors come out too small; the calibration's
covariance is therefore the sandwich with these correlations (calibration.fit, issue 10).

    PYTHONPATH=$PWD nice .venv/bin/python benchmarks/bench_feature_correlation.py
"""

import json

import numpy as np
import pyuff

import calibration.spectrum as sp
from service.bootstrap import BENCH_DIR


def main() -> None:
    man = json.loads((BENCH_DIR / "scan" / "manifest.json").read_text())
    for r in man["runs"][:12]:
        sets = pyuff.UFF(str(BENCH_DIR / "scan" / r["file"])).read_sets()
        recs = [np.asarray(s["data"], float) for s in sets if s.get("type") == 58]
        reps_all = []
        for y in recs:
            f, segs = sp.welch_segments(y, r.get("fs", 2000))
            M = segs.shape[0]
            total = segs.sum(0)
            _, _, _, res, _, state = sp.features_from_psd(f, total / M)
            reps = np.array([sp._replicate(f, (total - segs[i]) / (M - 1), state.df, state, res)
                             for i in range(M)])
            reps_all.append(reps)
        R = np.hstack(reps_all)
        C = np.corrcoef(R.T)
        print(f"{r.get('id', r['file'])}: lateral f-zeta {C[0, 2]:+.2f}, A-zeta {C[1, 2]:+.2f}, f-A {C[0, 1]:+.2f} | "
              f"lateral-torsion f {C[0, 3]:+.2f}, zeta {C[2, 5]:+.2f}, A {C[1, 4]:+.2f}")


if __name__ == "__main__":
    main()

"""Correlation of the features of one run, from the jackknife replicates (BENCH.md 5.3): why c_theta's +-2 SE
interval covers the truth 16-17 times in 20, not 19.

For each bundled synthetic scan run (data/bench/scan: lateral z_m = 0.08 m and torsion r = 0.05 m on one
simulated path), the correlation that ingestion stores and the calibration uses
(:func:`calibration.features.feature_correlation`: the joint delete-one-segment replicates of BENCH.md 5.3 on
the same segments of both channels, floors applied) is printed for the main features of the two channels. A calibration
that takes every feature as an independent measurement (residual / u) counts the same information more than
once where the correlations are strong, and its standard errors come out too small; the calibration's
covariance is therefore the sandwich with these correlations (calibration.fit).

    PYTHONPATH=$PWD nice .venv/bin/python benchmarks/bench_feature_correlation.py
"""

import json

import numpy as np
import pyuff

from calibration.features import FEATURE_SLOTS, ChannelRecord, feature_correlation, measure_channels
from calibration.gear import load_gear
from service.bootstrap import BENCH_DIR


def main() -> None:
    man = json.loads((BENCH_DIR / "scan" / "manifest.json").read_text())
    L2 = load_gear(man["gear"]).params["L2"]
    slot = {name: i for i, name in enumerate(FEATURE_SLOTS)}
    n = len(FEATURE_SLOTS)
    for r in man["runs"][:12]:
        sets = pyuff.UFF(str(BENCH_DIR / "scan" / r["file"])).read_sets()
        chans = [ChannelRecord(c["role"], c["position"], np.asarray(sets[c["record"] - 1]["data"], float), r["fs"])
                 for c in r["channels"]]
        # the calibration's own correlation (joint delete-one-segment replicates, floors applied)
        C = feature_correlation(measure_channels(chans, strut_below_clamp=r["strut_outer_length"] + L2))
        f, a, z = slot["frequency"], slot["amplitude"], slot["zeta"]
        print(f"{r.get('id', r['file'])}: lateral f-zeta {C[f, z]:+.2f}, A-zeta {C[a, z]:+.2f}, f-A {C[f, a]:+.2f} | "
              f"lateral-torsion f {C[f, n + f]:+.2f}, zeta {C[z, n + z]:+.2f}, A {C[a, n + a]:+.2f}")


if __name__ == "__main__":
    main()

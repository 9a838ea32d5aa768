"""Where does chi^2 come from? The residuals at the truth on the records bench_scan_coverage.py kept.

    cd benchmarks && PYTHONPATH=$PWD/..:$PWD nice -n 10 ../.venv/bin/python bench_chi2_causes.py --keep seeds/

Per seed: chi^2 / n at the truth (no fit) with the Jacobian and the statistical linearisation; per feature
over conditions x seeds: mean z^2 (what chi^2 adds up), mean z (bias in u) and the fraction |z| < 2; the mean z
per condition; chi^2 / n of the 5 m/s runs (the linear prediction's model-form bias) against the others; and
the effective number of independent residuals n^2 / tr R^2 of the runs' feature correlation R.
"""
import argparse
import glob
import pickle

import numpy as np
from bench_scan_recovery import GRID, TRUTH

from calibration.bench import predict_channels
from calibration.fit import FEATURE_NAMES, _Problem
from calibration.gear import load_gear

ap = argparse.ArgumentParser()
ap.add_argument("--keep", required=True, help="the directory of bench_scan_coverage.py --keep")
args = ap.parse_args()
gear = load_gear("bench-uav")
files = sorted(glob.glob(f"{args.keep}/seed*.pkl"))
sets = []
for f in files:
    with open(f, "rb") as fh:
        runs, m, _ = pickle.load(fh)
    sets.append(m)
preds = {lin: predict_channels(gear, runs, TRUTH, linearisation=lin) for lin in ("jacobian", "statistical")}
table = runs.channel_table()
names = None
Z = {}
for lin, pred in preds.items():
    zs = []
    for m in sets:
        pb = _Problem(gear, runs, m, ("k_lambda",), {}, "paper", True, features=FEATURE_NAMES)
        names = pb.column_names()
        r = pb.residual_blocks(pred)
        r[~pb.mask()] = np.nan
        zs.append(r)
    Z[lin] = np.array(zs)  # (S, C, 6)
S = len(sets)
print(f"{S} seeds: {[f.split('/')[-1] for f in files]}")
feat_of = {}
for c in range(table.size):
    for j in range(6):
        if names[c, j] is not None:
            feat_of.setdefault(str(names[c, j]), []).append((c, j))
for lin in Z:
    z = Z[lin]
    chi = np.nansum(z**2, axis=(1, 2))
    n = np.sum(np.isfinite(z), axis=(1, 2))
    print(f"\n== {lin}: chi2 at the truth per seed / n: " + " ".join(f"{a/b:.2f}" for a, b in zip(chi, n, strict=True)),
          f" mean {np.mean(chi/n):.3f}")
    print(f"  {'feature':20s} mean z^2   mean z  frac|z|<2  (all conditions x seeds)")
    for f, cells in feat_of.items():
        v = np.array([z[:, c, j] for c, j in cells]).ravel()
        v = v[np.isfinite(v)]
        print(f"  {f:20s} {np.mean(v**2):6.2f}  {np.mean(v):+6.2f}  {np.mean(np.abs(v)<2):.2f}")
    print("  per condition: mean z over seeds (lateral f, A, zeta | bending f A zeta | torsion f A zeta)")
    for k, (L, V) in enumerate(GRID):
        cs = np.flatnonzero(table.run == k)
        parts = []
        for c in cs:
            for j in range(6):
                if names[c, j] is None:
                    continue
                v = z[:, c, j]
                parts.append(f"{np.nanmean(v):+5.2f}")
        print(f"   L {L:.2f} V {V:4.1f}: " + " ".join(parts))
    # contribution of V=5 runs
    five = [k for k, (L, V) in enumerate(GRID) if V == 5.0]
    cs5 = np.isin(table.run, five)
    print(f"  chi2/n over the 5 m/s runs: {np.nansum(z[:, cs5]**2)/np.sum(np.isfinite(z[:, cs5])):.3f}; "
          f"others {np.nansum(z[:, ~cs5]**2)/np.sum(np.isfinite(z[:, ~cs5])):.3f}")
# effective dof from the shrunk correlation
pb = _Problem(gear, runs, sets[0], ("k_lambda",), {}, "paper", True, features=FEATURE_NAMES)
R = pb.correlation_of()
if R is not None:
    n = R.shape[0]
    tr2 = np.trace(R @ R)
    print(f"\ncorrelation (seed {files[0]}): n {n}, tr R^2 {tr2:.1f}, n_eff = n^2/tr R^2 = {n * n / tr2:.1f}")

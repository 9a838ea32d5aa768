"""Is u calibrated? The jackknife uncertainties of every feature against the record-to-record scatter
(BENCH.md 8.3 protocol, on scan runs), from the records that bench_scan_coverage.py kept.

    cd benchmarks && PYTHONPATH=$PWD/.. ../.venv/bin/python bench_u_calibration.py --keep seeds/

``--keep`` is the directory of ``bench_scan_coverage.py --keep``: one pickle per seed of the 12 runs' measured
features (the same conditions, independent noise paths). Per condition and channel, and per feature: the ratio
SD^2 / mean(u^2) over the seeds (1 if u is right; with n seeds it scatters by about sqrt(2 / (n - 1))), and the
bias (mean - prediction at the truth) / SD of one record, the prediction from the Jacobian linearisation.
Prints the table per channel and a summary per feature (median and range over the 12 conditions). The
baseline of the figure is the ideal ratio 1 and its sampling scatter, printed with it.
"""

from __future__ import annotations

import argparse
import math
import pickle
from pathlib import Path

import numpy as np
from bench_scan_recovery import GRID, TRUTH

from calibration.bench import predict_channels
from calibration.gear import load_gear

#: (measured value, its u, predicted value) attribute names, per feature.
FEATURES = {
    "f_d": ("frequency_hz", "frequency_std", "frequency_hz"),
    "A_d": ("amplitude", "amplitude_std", "amplitude"),
    "zeta_d": ("zeta", "zeta_std", "zeta"),
    "f_b": ("bending_frequency_hz", "bending_frequency_std", "bending_frequency_hz"),
    "A_b": ("bending_amplitude", "bending_amplitude_std", "bending_amplitude"),
    "zeta_b": ("bending_zeta", "bending_zeta_std", "bending_zeta"),
}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--keep", required=True, help="the directory of bench_scan_coverage.py --keep")
    args = ap.parse_args()
    files = sorted(Path(args.keep).glob("seed*.pkl"))
    if len(files) < 3:
        raise SystemExit(f"{args.keep}: {len(files)} seeds; at least 3 are needed")
    sets = []
    for f in files:
        with f.open("rb") as fh:
            sets.append(pickle.load(fh)[1])
    with files[0].open("rb") as fh:
        runs = pickle.load(fh)[0]
    pred = predict_channels(load_gear("bench-uav"), runs, TRUTH)
    n = len(sets)
    print(f"{n} seeds; a variance ratio from {n} records scatters by about +-{100 * math.sqrt(2 / (n - 1)):.0f} %")
    summary: dict[str, tuple[list[float], list[float]]] = {}
    for c in range(pred.table.size):
        role = pred.table.role[c]
        L, V = GRID[pred.table.run[c]]
        cells = []
        for name, (value, std, predicted) in FEATURES.items():
            vals = np.array([getattr(m, value)[c] for m in sets])
            us = np.array([getattr(m, std)[c] for m in sets])
            if not (np.all(np.isfinite(vals)) and np.all(np.isfinite(us))):
                continue
            sd = float(vals.std(ddof=1))
            ratio = sd**2 / float(np.mean(us**2))
            bias = (float(vals.mean()) - float(getattr(pred, predicted)[c])) / sd
            cells.append(f"{name} {ratio:4.2f} {bias:+5.2f}")
            key = f"{'bending' if name.endswith('_b') else role} {name}"
            summary.setdefault(key, ([], []))
            summary[key][0].append(ratio)
            summary[key][1].append(bias)
        print(f"L1 {L:.2f} m, V {V:4.1f} m/s, {role:8s} (ratio, bias/SD): " + " | ".join(cells))
    print("\nper feature over the 12 conditions: SD^2/mean(u^2) median (range); bias/SD median (range)")
    for key, (ratios, biases) in summary.items():
        print(f"  {key:16s} {np.median(ratios):.2f} ({min(ratios):.2f}-{max(ratios):.2f});  "
              f"{np.median(biases):+.2f} ({min(biases):+.2f} to {max(biases):+.2f})")


if __name__ == "__main__":
    main()

"""A 12-run scan calibration on records with bench artefacts against the same on their clean twins.

    cd benchmarks && PYTHONPATH=$PWD/.. python bench_artefact_calibration.py [--seed S] [--duration T]
        [--mains 50|60] [--rim-radius R ...] [--dropout-rate D] [--no-tacho]

The 12 runs of the BENCH.md grid, lateral (z_m = 0.08 m) + torsion (r = 0.05 m), with a truth that is not
the bundled one, are simulated twice on the same noise paths: clean, and with the artefacts of
``bench_artefact_features.artefacts`` (rim orders of the rim radii given in turn, wheel orders, mains and
two harmonics, offset, drift, drop-outs, speed wander and a tacho). Both sets go through
:func:`calibration.features.measure_channels` with the bench's lines and are calibrated (all four
coefficients, the default start). Printed: each coefficient's estimate, SE and z against the truth for
both, and the ratio of the SEs (artefacts / clean).
"""

from __future__ import annotations

import argparse
import os
import pickle
import time

import numpy as np
from bench_artefact_features import add_artefact_arguments, artefacts

from calibration.bench import BenchRuns, Channel
from calibration.features import BenchLines, ChannelRecord, feature_correlation, measure_channels
from calibration.fit import MeasuredChannels, calibrate
from calibration.gear import load_gear
from calibration.synth import synth_run

TRUTH = {"k_lambda": 0.88, "c_theta": 0.31, "C_phi": 3.4, "q": 1.15e-6}
GRID = [(L, V) for L in (0.17, 0.14, 0.11) for V in (5.0, 10.0, 15.0, 20.0)]
Z_M, R_T = 0.08, 0.05


def scan_sets(gear, seed: int, duration: float, mains: float, radii: list[float], dropout_rate: float,
              tacho: bool):
    seeds = np.random.SeedSequence(seed).generate_state(len(GRID), dtype=np.uint32)
    out = {"clean": ([], [], [], [], []), "artefacts": ([], [], [], [], [])}
    recs, removed = [], []
    R = float(gear.params["R"])
    for i, ((L, V), s) in enumerate(zip(GRID, seeds, strict=True)):
        R_fw = radii[i % len(radii)]
        art = artefacts(int(s), R_fw, mains, dropout_rate, tacho)
        bench = BenchLines(V, R, R_fw, mains)
        for kind, a in (("clean", None), ("artefacts", art)):
            y, meta = synth_run(gear, L, V, channels=[("lateral", Z_M), ("torsion", R_T)], duration=duration,
                                seed=int(s), truth=TRUTH, artefacts=a)
            ref = meta.get("tacho")
            chans = [ChannelRecord("lateral", Z_M, y[:, 0], meta["fs"], reference=ref),
                     ChannelRecord("torsion", R_T, y[:, 1], meta["fs"], reference=ref)]
            feats = measure_channels(chans, strut_below_clamp=L + gear.params["L2"], bench=bench)
            roles, mains_f, bends, corrs, _ = out[kind]
            corrs.append(feature_correlation(feats))
            for cf in feats:
                roles.append(cf.role)
                mains_f.append(cf.main)
                bends.append(cf.bending)
            if kind == "artefacts":
                removed.append(sum(len(cf.conditioning.lines) for cf in feats))
        recs.append({"strut_outer_length": L, "speed": V, "load": meta["load"], "id": f"L{L:g}-V{V:g}",
                     "channels": [Channel("lateral", Z_M), Channel("torsion", R_T)]})
        print(f"  run {i + 1}/12 L1 {L} V {V} R_fw {R_fw}: {removed[-1]} lines out", flush=True)
    runs = BenchRuns.from_records(gear, recs)
    return runs, {k: MeasuredChannels.from_features(v[0], v[1], v[2], v[3]) for k, v in out.items()}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seed", type=int, default=424242)
    add_artefact_arguments(ap)
    ap.add_argument("--data", help="keep the measured runs in this pickle (written if absent, read if present)")
    args = ap.parse_args()
    gear = load_gear("bench-uav")
    t0 = time.perf_counter()
    if args.data and os.path.exists(args.data):
        with open(args.data, "rb") as fh:
            runs, measured = pickle.load(fh)
    else:
        runs, measured = scan_sets(gear, args.seed, args.duration, args.mains, args.rim_radius, args.dropout_rate,
                                   not args.no_tacho)
        if args.data:
            with open(args.data, "wb") as fh:
                pickle.dump((runs, measured), fh)
    print(f"simulated and measured 2 x 12 runs in {time.perf_counter() - t0:.0f} s")
    c, a = measured["clean"], measured["artefacts"]
    print("features with artefacts against the clean twin, z = (artefacts - clean) / u_clean:")
    for key, std in (("frequency_hz", "frequency_std"), ("amplitude", "amplitude_std"), ("zeta", "zeta_std"),
                     ("bending_frequency_hz", "bending_frequency_std"), ("bending_amplitude", "bending_amplitude_std"),
                     ("bending_zeta", "bending_zeta_std")):
        z_all = (getattr(a, key) - getattr(c, key)) / getattr(c, std)
        z = z_all[np.isfinite(z_all)]
        worst = int(np.nanargmax(np.abs(z_all))) if z.size else 0
        print(f"  {key:24s} n {z.size:3d}  mean {np.mean(z):+.2f}  rms {np.sqrt(np.mean(z**2)):.2f}  "
              f"|z| > 2: {int(np.sum(np.abs(z) > 2))}  worst: channel {worst} "
              f"(run {worst // 2 + 1}, {c.role[worst]}) z = {z_all[worst]:+.2f}")
    res = {k: calibrate(gear, runs, m) for k, m in measured.items()}
    print(f"\nseed {args.seed}, {args.duration:g} s, mains {args.mains:g} Hz, rim radii {args.rim_radius}, "
          f"drop-outs {args.dropout_rate:g}/s, tacho {not args.no_tacho}")
    print(f"{'':10s} {'truth':>10s} | {'clean':>10s} {'SE %':>6s} {'z':>6s} | {'artefacts':>10s} {'SE %':>6s} "
          f"{'z':>6s} | SE ratio")
    worst_z, worst_ratio = 0.0, 0.0
    for name, true in TRUTH.items():
        row = []
        for k in ("clean", "artefacts"):
            p = res[k].parameters[name]
            row.append((p.value, p.stderr, (p.value - true) / p.stderr))
        ratio = row[1][1] / row[0][1]
        worst_z, worst_ratio = max(worst_z, abs(row[1][2])), max(worst_ratio, ratio)
        print(f"{name:10s} {true:10.4g} | {row[0][0]:10.4g} {100 * row[0][1] / row[0][0]:6.2f} {row[0][2]:+6.2f} | "
              f"{row[1][0]:10.4g} {100 * row[1][1] / row[1][0]:6.2f} {row[1][2]:+6.2f} | {ratio:.2f}")
    for k in ("clean", "artefacts"):
        print(f"{k}: chi2_red {res[k].redchi:.3f}, {res[k].nfev} evaluations")
    print(f"worst |z| with artefacts {worst_z:.2f} (goal <= 2), worst SE ratio {worst_ratio:.2f} (goal <= 1.3)")


if __name__ == "__main__":
    main()

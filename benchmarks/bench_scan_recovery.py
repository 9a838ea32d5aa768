"""Recovery and speed on fresh SYNTHETIC scan runs: the four coefficients against the truth (BENCH.md section 9)
and the calibration time.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_scan_recovery.py [--seed S] [--duration T] [--fs FS]
        [--features F] [--linearisation jacobian|statistical] [--data CACHE.pkl]

12 runs (the BENCH.md grid) of ``--duration`` s at ``--fs`` Hz, lateral (z_m = 0.08 m) + torsion
(r = 0.05 m) on one noise path each, with a truth and a seed that are NOT the bundled ones; all four
coefficients free from the start of BENCH.md section 9 (k_lambda -40 %, c_theta +40 %, C_phi +50 %,
q -35 % of the truth). Prints estimates, SEs, z against the truth, chi^2, the identifiability sentences,
the calibration time and its ratio to the bare forward evaluations it contains (the forward evaluations the
calibration actually ran, counted, x one evaluation at the truth), in wall and in CPU (process) time; CPU
time is the figure to quote on a shared machine. The rest is the analytic Jacobians (their CPU time is
printed, and its ratio to one forward evaluation) and the optimiser.
``--data`` keeps the simulated and measured runs in a pickle (written if absent, read if present), so the
same records can be calibrated with both linearisations.
"""

from __future__ import annotations

import argparse
import os
import pickle
import time

import numpy as np

import calibration.fit as fit
from calibration.bench import BenchRuns, Channel, channel_features, predict_channels
from calibration.features import ChannelRecord, feature_correlation, measure_channels
from calibration.fit import MeasuredChannels, calibrate
from calibration.gear import load_gear
from calibration.synth import synth_run

TRUTH = {"k_lambda": 0.85, "c_theta": 0.33, "C_phi": 3.6, "q": 1.3e-6}
GRID = [(L, V) for L in (0.17, 0.14, 0.11) for V in (5.0, 10.0, 15.0, 20.0)]
Z_M, R_T = 0.08, 0.05


def scan_set(gear, truth, seed: int, duration: float, fs: int):
    """Simulate and measure the 12 scan runs; returns (BenchRuns, MeasuredChannels with each run's feature
    correlation, seconds)."""
    t0 = time.perf_counter()
    seeds = np.random.SeedSequence(seed).generate_state(len(GRID), dtype=np.uint32)
    recs, roles, mains, bends, corrs = [], [], [], [], []
    for (L, V), s in zip(GRID, seeds, strict=True):
        y, meta = synth_run(gear, L, V, channels=[("lateral", Z_M), ("torsion", R_T)], fs=fs, duration=duration,
                            seed=int(s), truth=truth)
        chans = [ChannelRecord("lateral", Z_M, y[:, 0], fs), ChannelRecord("torsion", R_T, y[:, 1], fs)]
        feats = measure_channels(chans, strut_below_clamp=L + gear.params["L2"])
        corrs.append(feature_correlation(feats))
        for cf in feats:
            roles.append(cf.role)
            mains.append(cf.main)
            bends.append(cf.bending)
        recs.append({"strut_outer_length": L, "speed": V, "load": meta["load"], "id": f"L{L:g}-V{V:g}",
                     "channels": [Channel("lateral", Z_M), Channel("torsion", R_T)]})
    runs = BenchRuns.from_records(gear, recs)
    return runs, MeasuredChannels.from_features(roles, mains, bends, corrs), time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=99173)
    ap.add_argument("--duration", type=float, default=180.0)
    ap.add_argument("--fs", type=int, default=2000)
    ap.add_argument("--features", default=None, help="e.g. main,bending (default: every feature present)")
    ap.add_argument("--linearisation", default=None, help="jacobian or statistical (default: calibrate's)")
    ap.add_argument("--data", default=None, help="pickle cache of the simulated runs")
    args = ap.parse_args()
    gear = load_gear("bench-uav")
    if args.data and os.path.exists(args.data):
        with open(args.data, "rb") as fh:
            runs, measured, t_data, key = pickle.load(fh)
        if key != (args.seed, args.duration, args.fs):
            raise SystemExit(f"{args.data} holds seed/duration/fs {key}, not {(args.seed, args.duration, args.fs)}")
    else:
        runs, measured, t_data = scan_set(gear, TRUTH, args.seed, args.duration, args.fs)
        if args.data:
            with open(args.data, "wb") as fh:
                pickle.dump((runs, measured, t_data, (args.seed, args.duration, args.fs)), fh)
    lin = {} if args.linearisation is None else {"linearisation": args.linearisation}
    print(f"data: 12 runs x {args.duration:g} s at {args.fs} Hz, lateral + torsion, seed {args.seed}: {t_data:.1f} s")
    start = {"k_lambda": 0.6 * TRUTH["k_lambda"], "c_theta": 1.4 * TRUTH["c_theta"], "C_phi": 1.5 * TRUTH["C_phi"],
             "q": 0.65 * TRUTH["q"]}
    predict_channels(gear, runs, TRUTH, **lin)  # warm-up (numba)
    n_forward = [0]

    def counting(*a, **k):
        n_forward[0] += 1
        return channel_features(*a, **k)

    jac_cpu = [0.0]
    jacobian = fit._Problem.jacobian

    def timed_jacobian(self, x):
        c = time.process_time()
        try:
            return jacobian(self, x)
        finally:
            jac_cpu[0] += time.process_time() - c

    fit.channel_features = counting
    fit._Problem.jacobian = timed_jacobian
    t0, c0 = time.perf_counter(), time.process_time()
    res = calibrate(gear, runs, measured, features=args.features, start=start, **lin)
    t_cal, c_cal = time.perf_counter() - t0, time.process_time() - c0
    fit.channel_features = channel_features
    fit._Problem.jacobian = jacobian
    evals, cpus = [], []
    for _ in range(3):
        t1, c1 = time.perf_counter(), time.process_time()
        predict_channels(gear, runs, TRUTH, bending=any(f.startswith("bending") for f in res.features),
                         linearisation=res.linearisation)
        evals.append(time.perf_counter() - t1)
        cpus.append(time.process_time() - c1)
    t_eval, c_eval = min(evals), min(cpus)
    print(f"features: {', '.join(res.features)}; vary: {', '.join(res.parameters)}")
    for name, est in res.parameters.items():
        z = (est.value - TRUTH[name]) / est.stderr if est.stderr else float("nan")
        print(f"  {name:9s} {est.value:.5g} +- {est.stderr:.3g} ({100 * est.stderr / est.value:.2f} %)  truth "
              f"{TRUTH[name]:.5g}  error {100 * (est.value / TRUTH[name] - 1):+.2f} %  z = {z:+.2f}")
    print(f"  chi2 {res.chisqr:.1f} / {res.ndata - res.nvarys} dof, success {res.success}, nfev {res.nfev} "
          f"(residual calls), forward evaluations {n_forward[0]}, analytic Jacobians {res.njev}, "
          f"linearisation {res.linearisation}")
    for line in res.identifiability["pinning"]:
        print("  " + line)
    n = n_forward[0]
    print(f"calibration wall {t_cal:.1f} s, CPU {c_cal:.1f} s; one forward evaluation wall {1e3 * t_eval:.0f} ms, "
          f"CPU {1e3 * c_eval:.0f} ms; {n} evaluations x one: wall {n * t_eval:.1f} s, CPU {n * c_eval:.1f} s; "
          f"ratio wall {t_cal / (n * t_eval):.2f}, CPU {c_cal / (n * c_eval):.2f}")
    print(f"  of which {res.njev} analytic Jacobians (fit sensitivities x batched spectra): CPU {jac_cpu[0]:.1f} s "
          f"({1e3 * jac_cpu[0] / max(res.njev, 1):.0f} ms each = {jac_cpu[0] / max(res.njev, 1) / c_eval:.2f} forward "
          f"evaluations; a 2-point difference costs {len(res.parameters)})")


if __name__ == "__main__":
    main()

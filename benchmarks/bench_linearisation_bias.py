"""Model-form bias of the bench forward model, linear Jacobian vs statistical linearisation (BENCH.md 8.3, 10.1).

Run: ``PYTHONPATH=$PWD nice -n 10 .venv/bin/python benchmarks/bench_linearisation_bias.py [--seeds N]
[--duration T] [--speeds 5,20] [--workers W]``

For each of the 12 conditions of BENCH.md section 8.3 (L1 = 0.17/0.14/0.11 m x V = 5/10/15/20 m/s, nominal
truth), ``--seeds`` nonlinear records (calibration.synth, seeded, ``--duration`` s at 2 kHz) are measured with
calibration.features.measure_features, and their mean features compared with

(a) the linear prediction, calibration.bench.predict_channels (Jacobian at straight rolling), and
(b) the prediction with A_eq of calibration.linearise (Gaussian statistical linearisation at q),
    ``predict_channels(..., linearisation="statistical")``.

Two estimators of the bias E[feature] - prediction are printed:

- direct: mean(NL) - prediction, SE = SD(NL)/sqrt(n): model-free, but the record scatter limits it;
- paired: mean(NL - LIN) + [LIN-prediction term assumed 0] - (prediction - linear prediction), where LIN
  is the linear twin of each record on the same noise path. The twin is synth_record with q scaled by
  eps^2 and the noise density by eps (eps = 1e-3), divided by eps: the same random numbers, with the
  nonlinear terms reduced by eps^2 (the model's exact linear response to 1e-6). Its SE is the scatter
  of the paired differences only. mean(LIN) - linear prediction is printed as the check of the
  assumption (the estimator's own bias, shared by both predictions).

Amplitudes are compared in log: 100 (mean ln A - ln A_pred) [%]. "u" is the mean jackknife uncertainty
of the nonlinear records (BENCH.md section 5.3). Also printed: which equivalent gains change (A_eq - J),
their effect on the features term by term, and the iteration near the Hopf point (no Monte Carlo).
"""

from __future__ import annotations

import argparse
import math
import time
from concurrent.futures import ProcessPoolExecutor

import numpy as np

EPS = 1e-3
L1S = (0.17, 0.14, 0.11)


def _one(args):
    """Features of one nonlinear record and of its linear twin (same seed)."""
    L1, V, duration, seed = args
    from calibration.features import measure_features
    from calibration.gear import load_gear
    from calibration.synth import nominal_truth, synth_record

    g = load_gear("bench-uav")
    truth = nominal_truth(g).as_dict()
    asd = float(g.bench["noise_asd"])
    x, meta = synth_record(g, L1, V, duration=duration, seed=seed)
    fs = meta["fs"]
    nl = measure_features(x, fs)
    twin_truth = dict(truth, q=truth["q"] * EPS * EPS)
    y, _ = synth_record(g, L1, V, duration=duration, seed=seed, truth=twin_truth, noise_asd=asd * EPS)
    lin = measure_features(y / EPS, fs, uncertainty=False)
    return (L1, V, seed, nl.frequency_hz, nl.amplitude, nl.zeta, nl.frequency_std, nl.amplitude_std, nl.zeta_std,
            lin.frequency_hz, lin.amplitude, lin.zeta)


def velocity_psd_matrix(A, speed, z_m, q, f, noise_psd=0.0):
    """S_v(f) = |C (j 2 pi f I - A)^-1 B|^2 q V + N0 [(m/s)^2/Hz] of given (N, 6, 6) system matrices ``A``
    (BENCH.md section 4 step 1): the lateral spot C = z_m e_phi' [m] at speed V [m/s], disturbance level
    q [m], frequencies f [Hz]; (N, K)."""
    from calibration.model import DISTURBANCE_INPUT, STATE_INDEX

    A = np.asarray(A, dtype=float).reshape(-1, 6, 6)
    lam, vec = np.linalg.eig(A)
    vinv = np.linalg.inv(vec)
    cv = np.asarray(z_m, dtype=float).reshape(-1, 1) * vec[:, STATE_INDEX["phi_dot"], :]
    r = cv * (vinv @ DISTURBANCE_INPUT.astype(complex))
    s = 2j * math.pi * np.asarray(f, dtype=float)
    h = np.einsum("nk,nkf->nf", r, 1.0 / (s[None, None, :] - lam[:, :, None]))
    s_w = (np.asarray(q, dtype=float).reshape(-1, 1) * np.asarray(speed, dtype=float).reshape(-1, 1))
    return np.abs(h) ** 2 * s_w + np.asarray(noise_psd, dtype=float).reshape(-1, 1)


def _stats(a):
    a = np.asarray(a, dtype=float)
    return float(np.mean(a)), float(np.std(a, ddof=1) / math.sqrt(a.size)) if a.size > 1 else math.nan


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=6, help="records per condition (default 6)")
    parser.add_argument("--duration", type=float, default=180.0, help="record length [s] (default 180)")
    parser.add_argument("--speeds", default="5,10,15,20", help="comma-separated V [m/s] (default all four)")
    parser.add_argument("--workers", type=int, default=1, help="processes (default 1; the machine is shared)")
    parser.add_argument("--seed-base", type=int, default=910_000)
    args = parser.parse_args()

    from calibration import bench
    from calibration.features import expected_welch, expected_welch_grid, features_from_psd
    from calibration.gear import load_gear
    from calibration.linearise import statistical_linearisation

    g = load_gear("bench-uav")
    theta = bench.nominal_coefficients(g, "paper")
    speeds = [float(v) for v in args.speeds.split(",")]
    conds = [(L1, V) for L1 in L1S for V in speeds]
    runs = bench.BenchRuns.from_records(g, [{"strut_outer_length": L1, "speed": V} for L1, V in conds])

    t0 = time.perf_counter()
    lin_pred = bench.predict_channels(g, runs, theta, bending=False)
    t1 = time.perf_counter()
    eq_pred = bench.predict_channels(g, runs, theta, bending=False, linearisation="statistical")
    t2 = time.perf_counter()
    lin = statistical_linearisation(bench.bench_parameters(g, runs, theta), theta["q"])
    print(f"predictions: linear {t1 - t0:.2f} s, statistical linearisation {t2 - t1:.2f} s for {len(conds)} "
          f"conditions; iterations {lin.iterations.tolist()}, all converged: {bool(lin.converged.all())}")

    # --- which equivalent gains change, and what each does to the features ---------------------------
    names = {(1, 4): "theta'' per Delta (aligning moment Eq. 5)", (3, 4): "phi'' per Delta (side force Eq. 7)",
             (1, 0): "theta'' per theta (load terms Eqs. 6, a_i)", (3, 0): "phi'' per theta (load transfer Eq. 6)",
             (1, 2): "theta'' per phi (lever arm H sin phi)", (4, 1): "Delta' per theta' ((e_eff - h_i) cos psi)",
             (4, 0): "Delta' per theta (V sin psi)", (3, 2): "phi'' per phi", (4, 4): "Delta' per Delta (V/sigma_i)"}
    bins = 0.1 * np.arange(1, 601)
    grid = expected_welch_grid(bins)
    groups = {"aligning moment (rows theta'', cols Delta)": [(1, 4), (1, 5)],
              "side force in bending (rows phi'', cols Delta)": [(3, 4), (3, 5)],
              "all other entries": None}
    print("\nEquivalent gains at the nominal q: relative change (A_eq - J)/J")
    for k in [i for i, c in enumerate(conds) if c[0] == 0.17]:
        J, A = lin.jacobian[k], lin.matrix[k]
        sd = np.sqrt(np.diag(lin.covariance[k]))
        line = ", ".join(f"{names[ij].split(' (')[0]} {100 * (A[ij] - J[ij]) / J[ij]:+.3f} %" for ij in names)
        print(f"  L1 {conds[k][0]}, V {conds[k][1]:4.0f}: theta_rms {1e3 * sd[0]:.2f} mrad, Delta_rms "
              f"{1e3 * sd[4]:.3f} mm; {line}")
    print("\nFeature shift from each group of A_eq - J alone (expected-Welch features, L1 = 0.17 m)")
    print("  V [m/s] | group | df_d [Hz] | dA_d [%] | dzeta_d")
    for k in [i for i, c in enumerate(conds) if c[0] == 0.17]:
        J, A = lin.jacobian[k], lin.matrix[k]
        base = features_from_psd(bins, expected_welch(bins, velocity_psd_matrix(J[None], [conds[k][1]], 0.08,
                                                                                   theta["q"], grid, 1e-12))[0])
        for label, entries in groups.items():
            mask = np.zeros((6, 6), bool)
            if entries is None:
                mask[:] = True
                for gl in groups.values():
                    for ij in gl or []:
                        mask[ij] = False
            else:
                for ij in entries:
                    mask[ij] = True
            Ag = J + np.where(mask, A - J, 0.0)
            f = features_from_psd(bins, expected_welch(bins, velocity_psd_matrix(Ag[None], [conds[k][1]], 0.08,
                                                                                    theta["q"], grid, 1e-12))[0])
            print(f"  {conds[k][1]:4.0f} | {label} | {f[0] - base[0]:+.4f} | {100 * math.log(f[1] / base[1]):+.2f} | "
                  f"{f[2] - base[2]:+.5f}")

    # --- near the Hopf point ----------------------------------------------------------------------------
    print("\nNear the Hopf point (L1 0.17 m, V 5 m/s; the linear Hopf point is at c_theta ~ 0.26):")
    print("  c_theta | max Re eig J | max Re eig A_eq | iterations | converged | theta_rms [mrad] | "
          "rel. change of A[1,4] | f_d lin -> eq [Hz]")
    for c in (0.30, 0.28, 0.27, 0.265, 0.262, 0.26, 0.25):
        th = dict(theta, c_theta=c)
        r1 = bench.BenchRuns.from_records(g, [{"strut_outer_length": 0.17, "speed": 5.0}])
        p1 = bench.bench_parameters(g, r1, th)
        li = statistical_linearisation(p1, theta["q"], max_iter=200)
        reJ = float(np.max(np.linalg.eigvals(li.jacobian[0]).real))
        reA = float(np.max(np.linalg.eigvals(li.matrix[0]).real))
        if li.converged[0]:
            fl = bench.predict_channels(g, r1, th, bending=False).frequency_hz[0]
            fe = bench.predict_channels(g, r1, th, bending=False, linearisation="statistical").frequency_hz[0]
            extra = (f"{1e3 * math.sqrt(li.covariance[0][0, 0]):.2f} | "
                     f"{100 * (li.matrix[0][1, 4] / li.jacobian[0][1, 4] - 1):+.3f} % | {fl:.4f} -> {fe:.4f}")
        else:
            extra = "- | - | (limit-cycle branch)"
        print(f"  {c:.3f} | {reJ:+.4f} | {reA:+.4f} | {int(li.iterations[0])} | {bool(li.converged[0])} | {extra}")

    # --- Monte Carlo --------------------------------------------------------------------------------------
    jobs = [(L1, V, args.duration, args.seed_base + 1000 * i + s)
            for i, (L1, V) in enumerate(conds) for s in range(args.seeds)]
    print(f"\nMonte Carlo: {len(jobs)} nonlinear records + their linear twins ({args.seeds} per condition, "
          f"{args.duration:.0f} s at 2 kHz, seeds {args.seed_base} + 1000 i + s) ...", flush=True)
    t0 = time.perf_counter()
    if args.workers > 1:
        with ProcessPoolExecutor(args.workers) as ex:
            rows = list(ex.map(_one, jobs))
    else:
        rows = [_one(j) for j in jobs]
    print(f"  done in {time.perf_counter() - t0:.0f} s")
    R = np.array([r[3:] for r in rows])
    cond_of = np.array([conds.index((r[0], r[1])) for r in rows])

    pooled = {}
    hdr = ("L1 | V | n | u | direct: NL - lin pred | direct: NL - A_eq pred | paired NL - LIN | "
           "A_eq - lin pred | paired: NL - A_eq pred | LIN - lin pred")
    for feat, unit in (("f_d", "Hz"), ("A_d", "%"), ("zeta_d", "")):
        print(f"\n{feat} [{unit or '-'}], bias = E[measured] - predicted (+- SE); in brackets: in units of u")
        print("  " + hdr)
        for k, (L1, V) in enumerate(conds):
            sel = R[cond_of == k]
            n = sel.shape[0]
            if feat == "A_d":
                nl, li_ = 100 * np.log(sel[:, 1]), 100 * np.log(sel[:, 7])
                pl, pe = 100 * math.log(lin_pred.amplitude[k]), 100 * math.log(eq_pred.amplitude[k])
                u = float(np.mean(100 * sel[:, 4] / sel[:, 1]))
            else:
                c = 0 if feat == "f_d" else 2
                nl, li_ = sel[:, c], sel[:, 6 + c]
                pl = lin_pred.frequency_hz[k] if feat == "f_d" else lin_pred.zeta[k]
                pe = eq_pred.frequency_hz[k] if feat == "f_d" else eq_pred.zeta[k]
                u = float(np.mean(sel[:, 3 + c]))
            d_lin, se = _stats(nl - pl)
            d_eq, _ = _stats(nl - pe)
            pair, se_p = _stats(nl - li_)
            chk, se_c = _stats(li_ - pl)
            shift = pe - pl
            fmt = "{:+.4f}" if feat == "f_d" else ("{:+.2f}" if feat == "A_d" else "{:+.5f}")
            fm = fmt.format
            print(f"  {L1} | {V:.0f} | {n} | {fm(u)[1:]} | {fm(d_lin)} +- {fm(se)[1:]} [{d_lin / u:+.2f} u] | "
                  f"{fm(d_eq)} +- {fm(se)[1:]} [{d_eq / u:+.2f} u] | {fm(pair)} +- {fm(se_p)[1:]} | {fm(shift)} | "
                  f"{fm(pair - shift)} +- {fm(se_p)[1:]} [{(pair - shift) / u:+.2f} u] | {fm(chk)} +- {fm(se_c)[1:]}")
            pooled.setdefault((feat, V), []).append((d_lin, d_eq, se, pair, pair - shift, se_p, u))
    print("\nPooled over the three L1 (mean of the per-condition values; SE combined as sqrt(sum SE^2)/3):")
    print("  feature | V | direct NL - lin pred | direct NL - A_eq pred | paired NL - lin pred | "
          "paired NL - A_eq pred")
    for (feat, V), vals in pooled.items():
        a = np.array(vals)
        m = a.shape[0]
        se = math.sqrt(np.sum(a[:, 2] ** 2)) / m
        sep = math.sqrt(np.sum(a[:, 5] ** 2)) / m
        u = float(np.mean(a[:, 6]))
        print(f"  {feat} | {V:.0f} | {a[:, 0].mean():+.4g} +- {se:.2g} [{a[:, 0].mean() / u:+.2f} u] | "
              f"{a[:, 1].mean():+.4g} +- {se:.2g} [{a[:, 1].mean() / u:+.2f} u] | "
              f"{a[:, 3].mean():+.4g} +- {sep:.2g} [{a[:, 3].mean() / u:+.2f} u] | "
              f"{a[:, 4].mean():+.4g} +- {sep:.2g} [{a[:, 4].mean() / u:+.2f} u]")


if __name__ == "__main__":
    main()

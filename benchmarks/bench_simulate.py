"""Timing of the ETD2 time histories and of the synthetic bench records (BENCH.md section 8.5).

Run: ``.venv/bin/python benchmarks/bench_simulate.py [--repeat N]``

1. 10 s of the paper gear at the paper's Figure 8 condition (V = 50 m/s, F_z = 50 kN, L1 = 1.688 m, from
   Delta_L = Delta_R = 0.01 m) with :func:`calibration.simulate.simulate` (compiled ETD2, default step)
   against ``scipy.integrate.solve_ivp`` (RK45, rtol 1e-6, atol 1e-10, same output grid) with a
   **plain-Python right-hand side**: :func:`rhs_python` below is a straightforward ``math``
   re-implementation of MODEL.md section 3 (checked here against the compiled ``rhs_point`` to 1e-12). Both
   are compared with a DOP853 reference (rtol 1e-10, compiled right-hand side) for their accuracy.
2. One 60 s record at 2 kHz and one 180 s record at 25 kHz from :func:`calibration.synth.synth_record`
   (BENCH.md section 8.5: 1.9 s and 5.2 s for the simulation in the pure-Python reference implementation).
"""

from __future__ import annotations

import argparse
import math
import time

import numpy as np
import scipy.integrate

from calibration.gear import load_gear
from calibration.model import IDX, model_parameters, rhs_point
from calibration.simulate import DEFAULT_X0, simulate
from calibration.synth import synth_record


def rhs_python(x, q):
    """dx/dt of MODEL.md section 3 in plain Python (``math`` only); q is a parameter row (dict-like by IDX)."""
    th, thd, ph, phd, dl, dr = x
    V, delta, R, D, H = q[IDX["V"]], q[IDX["delta"]], q[IDX["R"]], q[IDX["D"]], q[IDX["H"]]
    cd, sd = math.cos(delta), math.sin(delta)
    e = q[IDX["e"]]
    e_eff = e * cd + (R + e * sd) * math.tan(delta)                          # Eq. (9)
    psi, gam = th * cd, th * sd
    pL, pR, kv = q[IDX["p_L"]], q[IDX["p_R"]], q[IDX["k_v"]]
    kv0 = (0.813 * 0.5 * (pL + pR) - 0.024) * kv                             # Eq. (14), mean pressure
    s = math.sin(gam + ph)
    half = 0.5 * q[IDX["F_z"]]
    loads = (half - 0.5 * kv0 * D * s, half + 0.5 * kv0 * D * s)             # Eq. (6)
    klam, eta_m, w, sig_sqrt = q[IDX["k_lambda"]], q[IDX["eta_m"]], q[IDX["w"]], q[IDX["sig_sqrt"]]
    Mk = Fn = MDth = MDph = 0.0
    sig, hh = [], []
    for p, Fz, d in ((pL, loads[0], dl), (pR, loads[1], dr)):
        kvi = (0.813 * p - 0.024) * kv
        r = 1.0 - Fz / (kvi * R)
        h = R * math.sqrt(1.0 - r * r) if 1.0 - r * r > 0 else 0.0           # Eq. (11)
        ratio = Fz / (kvi * R)
        if sig_sqrt:
            ratio = math.sqrt(ratio) if ratio > 0 else 0.0
        sg = (2.8 - 0.8 * p) * (1.0 - 2.25 * ratio) * w                     # Eq. (12)
        cm = 2.0539 - 1.0823 * p                                             # Eq. (13)
        eta = math.atan(d / sg)                                              # Eq. (8)
        if abs(eta) <= eta_m:
            Mk += cm * Fz * (eta_m / math.pi) * math.sin(math.pi * eta / eta_m)   # Eq. (5)
        u = math.atan(7.0 * (d / sg))
        Fn += klam * u * math.cos(0.95 * u) * Fz                             # Eq. (7)
        MDth += (0.1432 * p + 0.1067) * cm * (0.5 * h) ** 2 * Fz * thd / V   # Eq. (16)
        MDph += (-0.1909 * p + 0.3609) * h * h * Fz * klam * phd / V         # Eq. (18)
        sig.append(sg)
        hh.append(h)
    spsi, cpsi = math.sin(psi), math.cos(psi)
    aL = e_eff * spsi + 0.5 * D * cpsi + H * math.sin(ph)
    aR = e_eff * spsi - 0.5 * D * cpsi + q[IDX["s_H"]] * H * math.sin(ph)
    vert = loads[0] * aL + loads[1] * aR
    gyro = q[IDX["g"]] * 2.0 * q[IDX["I_w"]] * V / R
    c_tor = q[IDX["C_theta"]] + q[IDX["c_sh"]] * q[IDX["C_sh"]]
    m_tor = (c_tor * thd + q[IDX["K_theta"]] * th + Mk + q[IDX["caster"]] * e_eff * cd * Fn - sd * vert + MDth
             + gyro * phd)                                                   # Eq. (1)
    m_ben = q[IDX["C_phi"]] * phd + q[IDX["K_phi"]] * ph + H * cpsi * cd * Fn + MDph - vert - gyro * thd
    common = V * spsi + H * math.cos(ph) * phd
    side = q[IDX["s_L"]] * 0.5 * D * spsi * cd * thd
    return [thd, -m_tor / q[IDX["I_theta"]], phd, -m_ben / q[IDX["I_phi"]],
            -(V / sig[0]) * dl + common + (e_eff - hh[0]) * cpsi * cd * thd + side,      # Eq. (3)
            -(V / sig[1]) * dr + common + (e_eff - hh[1]) * cpsi * cd * thd - side]      # Eq. (4)


def check_rhs(q) -> float:
    rng = np.random.default_rng(0)
    out = np.empty(6)
    worst = 0.0
    for _ in range(200):
        x = rng.normal(size=6) * np.array([0.05, 2.0, 0.01, 0.5, 0.02, 0.02])
        rhs_point(x, q, out)
        ref = np.array(rhs_python(list(x), q))
        worst = max(worst, float(np.max(np.abs(ref - out) / (np.abs(out) + 1e-300))))
    return worst


def best(fn, repeat):
    times, result = [], None
    for _ in range(repeat):
        t0 = time.perf_counter()
        result = fn()
        times.append(time.perf_counter() - t0)
    return min(times), sorted(times)[len(times) // 2], result


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    args = parser.parse_args()
    gear = load_gear("paper-nlg")
    cond = dict(speed=50.0, load=50e3, strut_outer_length=1.688)
    q = model_parameters(gear, **cond).values[0]
    print(f"plain-Python RHS vs compiled rhs_point: max relative difference {check_rhs(q):.1e}")

    simulate(gear, 1.0, **cond)                                   # compile / load the numba cache
    t_etd, t_etd_med, hist = best(lambda: simulate(gear, 10.0, **cond), max(args.repeat, 10))

    def baseline():
        return scipy.integrate.solve_ivp(lambda t, x: rhs_python(x, q), (0.0, 10.0), DEFAULT_X0, method="RK45",
                                         rtol=1e-6, atol=1e-10, t_eval=hist.t)

    t_ivp, t_ivp_med, sol = best(baseline, max(1, args.repeat // 2))
    out = np.empty(6)

    def f_compiled(_t, x):
        rhs_point(x, q, out)
        return out.copy()

    ref = scipy.integrate.solve_ivp(f_compiled, (0.0, 10.0), DEFAULT_X0, method="DOP853", rtol=1e-10, atol=1e-13,
                                    t_eval=hist.t).y.T
    scale = np.abs(ref).max(axis=0)
    err_etd = float(np.max(np.abs(hist.x - ref).max(axis=0) / scale))
    err_ivp = float(np.max(np.abs(sol.y.T - ref).max(axis=0) / scale))
    print(f"10 s paper gear (V 50 m/s, F_z 50 kN, L1 1.688 m), {hist.t.size - 1} ETD2 steps of {hist.step * 1e3:g} ms:")
    print(f"  ETD2 (numba)                      best {t_etd * 1e3:8.2f} ms, median {t_etd_med * 1e3:8.2f} ms, "
          f"max error / amplitude {err_etd:.1e}")
    print(f"  solve_ivp RK45, plain-Python RHS  best {t_ivp * 1e3:8.2f} ms, median {t_ivp_med * 1e3:8.2f} ms, "
          f"max error / amplitude {err_ivp:.1e} ({sol.nfev} RHS calls)")
    print(f"  ratio solve_ivp / ETD2 = {t_ivp / t_etd:.0f} (goal: ETD2 <= 20 ms)")

    bench = load_gear("bench-uav")
    synth_record(bench, 0.17, 5.0, duration=1.0)                  # warm-up
    for duration, fs, rep in ((60.0, 2000, args.repeat), (180.0, 25000, max(1, args.repeat // 2))):
        tb, tm, (y, _) = best(lambda d=duration, f=fs: synth_record(bench, 0.17, 5.0, fs=f, duration=d, seed=1), rep)
        print(f"synthetic record {duration:g} s at {fs / 1000:g} kHz ({y.size} samples, "
              f"{int(round((duration + 2.5) / 2e-4))} ETD2 steps): best {tb:.3f} s, median {tm:.3f} s "
              f"(BENCH.md 8.5 reference: {'1.9' if fs == 2000 else '5.2'} s; goal <= {'1' if fs == 2000 else '5'} s)")


if __name__ == "__main__":
    main()

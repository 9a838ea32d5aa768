"""Scaling of the calibration with the channels per run: 12 runs x 16 channels against 12 runs x 2.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_scan_scaling.py [--seed S] [--repeat N] [--profile OUT]

The 12 runs of the BENCH.md grid (L1 0.17/0.14/0.11 m x V 5/10/15/20 m/s), once with 2 channels per run
(lateral z = 0.08 m, torsion r = 0.05 m) and once with 16 (8 lateral spots z = 0.02-0.16 m on the strut,
8 torsion spots r = 0.02-0.09 m). The "measured" features are the forward model's own predicted features at a
known truth (:func:`calibration.bench.predict_channels`), perturbed by a reproducible Gaussian draw of their
standard uncertainties u (fixed relative u: 0.3 % for f_d and f_b, 5 % for A_d and A_b, 10 % for zeta_d and
zeta_b), so the benchmark does not depend on record synthesis. Both sets are calibrated from the default start
(the gear's nominal coefficients) by :func:`calibration.fit.calibrate`, one after the other in this process;
printed: CPU (process) time, forward evaluations, analytic Jacobians, CPU per forward evaluation and per
Jacobian, and the ratio 16-channel / 2-channel of the calibration CPU times (goal <= 4). CPU time is the
figure to quote on a shared machine. A sanity line says whether every coefficient came back within 2 SE of
the truth for both sets. ``--profile OUT`` writes a cProfile of the 16-channel calibration to OUT.
"""

from __future__ import annotations

import argparse
import cProfile
import time
from typing import Any

import numpy as np

import calibration.fit as fit
from calibration.bench import BenchRuns, Channel, predict_channels
from calibration.fit import MeasuredChannels, calibrate
from calibration.gear import Gear, load_gear

TRUTH = {"k_lambda": 0.85, "c_theta": 0.33, "C_phi": 3.6, "q": 1.3e-6}
GRID = [(L, V) for L in (0.17, 0.14, 0.11) for V in (5.0, 10.0, 15.0, 20.0)]
#: Relative standard uncertainties of f, A, zeta [-] (main and bending alike).
REL_U = (0.003, 0.05, 0.10)
TWO = (("lateral", 0.08), ("torsion", 0.05))
SIXTEEN = tuple(("lateral", float(z)) for z in np.linspace(0.02, 0.16, 8)) + \
    tuple(("torsion", float(r)) for r in np.linspace(0.02, 0.09, 8))


def scan_runs(gear: Gear, channels: tuple[tuple[str, float], ...]) -> BenchRuns:
    """The 12 grid runs, each with ``channels`` ((role, position [m]) pairs) at the gear's N0."""
    recs = [{"strut_outer_length": L, "speed": V, "id": f"L{L:g}-V{V:g}",
             "channels": [Channel(role, pos) for role, pos in channels]} for L, V in GRID]
    return BenchRuns.from_records(gear, recs)


def synthetic_measurement(gear: Gear, runs: BenchRuns, seed: int) -> MeasuredChannels:
    """Predicted features at :data:`TRUTH`, perturbed by N(0, u^2) with u = :data:`REL_U` x the feature
    (seeded: the same set for the same ``seed``)."""
    pred = predict_channels(gear, runs, TRUTH)
    if not np.all(pred.stable & pred.resolved):
        raise SystemExit("every run of the benchmark must be stable with a resolved main peak at the truth")
    lat = np.array([r == "lateral" for r in pred.table.role])
    if not np.all(pred.bending_available[lat]):
        raise SystemExit("every lateral channel must have bending features at the truth")
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {}
    for key, name in (("", ""), ("bending_", "bending_")):
        for feat, rel in zip(("frequency_hz", "amplitude", "zeta"), REL_U, strict=True):
            value = getattr(pred, f"{key}{feat}")
            u = rel * np.abs(value)
            std = "frequency_std" if feat == "frequency_hz" else f"{feat}_std"
            out[f"{name}{feat}"] = value + u * rng.standard_normal(value.size)
            out[f"{name}{std}"] = u
    return MeasuredChannels(role=tuple(pred.table.role), resolved=pred.resolved.copy(),
                            bending_available=pred.bending_available.copy(), **out)


class Counters:
    """Forward evaluations and analytic Jacobians of :func:`calibration.fit.calibrate`, with their CPU time."""

    def __init__(self) -> None:
        self.forward = 0
        self.forward_cpu = 0.0
        self.jacobian_cpu = 0.0
        self._evaluate = fit._Problem._evaluate
        self._jacobian = fit._Problem.jacobian

    def install(self) -> None:
        evaluate, jacobian, counters = self._evaluate, self._jacobian, self

        def timed_evaluate(problem, x):
            miss = tuple(float(v) for v in x) not in problem._memo
            c = time.process_time()
            try:
                return evaluate(problem, x)
            finally:
                if miss:
                    counters.forward += 1
                    counters.forward_cpu += time.process_time() - c

        def timed_jacobian(problem, x):
            c = time.process_time()
            f0 = counters.forward_cpu
            try:
                return jacobian(problem, x)
            finally:   # a Jacobian at a new point evaluates its centre first: that is a forward evaluation
                counters.jacobian_cpu += time.process_time() - c - (counters.forward_cpu - f0)

        fit._Problem._evaluate = timed_evaluate
        fit._Problem.jacobian = timed_jacobian

    def remove(self) -> None:
        fit._Problem._evaluate = self._evaluate
        fit._Problem.jacobian = self._jacobian


def run_one(gear: Gear, label: str, runs: BenchRuns, measured: MeasuredChannels,
            profile: str | None = None) -> dict[str, Any]:
    """Calibrate one set from the default start; its CPU time and counts, and whether every coefficient is
    within 2 SE of the truth."""
    counters = Counters()
    counters.install()
    prof = cProfile.Profile() if profile else None
    try:
        t0, c0 = time.perf_counter(), time.process_time()
        if prof:
            prof.enable()
        res = calibrate(gear, runs, measured)
        if prof:
            prof.disable()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
    finally:
        counters.remove()
    if prof:
        prof.dump_stats(profile)
    z = {name: (est.value - TRUTH[name]) / est.stderr if est.stderr else float("inf")
         for name, est in res.parameters.items()}
    njev = max(res.njev, 1)
    print(f"{label}: {runs.size} runs x {runs.channel_table().size // runs.size} channels, {res.ndata} residuals, "
          f"vary {', '.join(res.parameters)}")
    for name, est in res.parameters.items():
        print(f"  {name:9s} {est.value:.5g} +- {est.stderr:.3g} ({100 * est.stderr / est.value:.2f} %)  truth "
              f"{TRUTH[name]:.5g}  z = {z[name]:+.2f}")
    print(f"  chi2 {res.chisqr:.1f} / {res.ndata - res.nvarys} dof, success {res.success}")
    print(f"  CPU {cpu:.2f} s (wall {wall:.2f} s); {counters.forward} forward evaluations, CPU "
          f"{counters.forward_cpu:.2f} s ({1e3 * counters.forward_cpu / max(counters.forward, 1):.0f} ms each); "
          f"{res.njev} analytic Jacobians, CPU {counters.jacobian_cpu:.2f} s ({1e3 * counters.jacobian_cpu / njev:.0f} "
          f"ms each); the rest {cpu - counters.forward_cpu - counters.jacobian_cpu:.2f} s")
    return {"cpu": cpu, "wall": wall, "forward": counters.forward, "njev": res.njev,
            "within": all(abs(v) <= 2.0 for v in z.values()), "z": z}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--seed", type=int, default=18007)
    ap.add_argument("--repeat", type=int, default=1, help="calibrate each set this many times (min CPU is used)")
    ap.add_argument("--profile", default=None, help="write a cProfile of the 16-channel calibration here")
    args = ap.parse_args()
    gear = load_gear("bench-uav")
    sets = []
    for label, chans, seed in (("2 channels", TWO, args.seed), ("16 channels", SIXTEEN, args.seed + 1)):
        runs = scan_runs(gear, chans)
        sets.append((label, runs, synthetic_measurement(gear, runs, seed)))
    results = []
    for label, runs, measured in sets:
        best = None
        for i in range(args.repeat):
            prof = args.profile if (label.startswith("16") and i == 0) else None
            r = run_one(gear, label, runs, measured, prof)
            best = r if best is None or r["cpu"] < best["cpu"] else best
        results.append(best)
    two, sixteen = results
    print(f"ratio 16 / 2 channels (calibration CPU, same run): {sixteen['cpu']:.2f} s / {two['cpu']:.2f} s = "
          f"{sixteen['cpu'] / two['cpu']:.2f} (goal <= 4); per channel {sixteen['cpu'] / two['cpu'] / 8:.2f} of the "
          f"2-channel cost per channel; wall ratio {sixteen['wall'] / two['wall']:.2f}")
    print(f"sanity: every coefficient within 2 SE of the truth: 2 channels {two['within']}, 16 channels "
          f"{sixteen['within']}")


if __name__ == "__main__":
    main()

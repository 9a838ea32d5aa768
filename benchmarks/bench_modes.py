"""Benchmark: modes on a 200 x 200 (speed, strut length) grid against bare numpy eigvals; single-point latency.

    .venv/bin/python benchmarks/bench_modes.py

Prints (a) the time of ``modes`` (Jacobians, eigenvalues, frequencies, damping, torsional fractions and
labels) on 40,000 conditions, (b) ``numpy.linalg.eigvals`` on 40,000 random 6 x 6 matrices, measured in
the same run, and their ratio; then the in-process latency of one ``modes`` call (parameters included).
Best of several repeats (shared, noisy machines).
"""

from __future__ import annotations

import time

import numpy as np

from calibration.gear import load_gear
from calibration.model import model_parameters
from calibration.stability import modes


def best(fn, repeat: int) -> float:
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return min(times)


def main() -> None:
    gear = load_gear("paper-nlg")
    speed = np.linspace(2.0, 200.0, 200)
    length = np.linspace(1.2, 1.8, 200)
    V, L = np.meshgrid(speed, length, indexing="ij")
    params = model_parameters(gear, speed=V, load=160e3, strut_outer_length=L)
    modes(params)  # compile / warm up
    rng = np.random.default_rng(0)
    mats = rng.normal(size=(40_000, 6, 6))
    np.linalg.eigvals(mats)

    t_grid_params = best(lambda: modes(model_parameters(gear, speed=V, load=160e3, strut_outer_length=L)), 7)
    t_grid = best(lambda: modes(params), 7)
    t_eig = best(lambda: np.linalg.eigvals(mats), 7)
    print(f"(a) modes, 200 x 200 grid (40,000 conditions):  {t_grid * 1e3:8.1f} ms "
          f"({t_grid_params * 1e3:.1f} ms with parameter building)")
    print(f"(b) numpy.linalg.eigvals, 40,000 random 6x6:   {t_eig * 1e3:8.1f} ms")
    print(f"    ratio (a)/(b) = {t_grid / t_eig:.2f}   "
          f"(with parameter building: {t_grid_params / t_eig:.2f}; goal <= 1.5)")

    def one() -> None:
        modes(model_parameters(gear, speed=50.0, load=50e3, strut_outer_length=1.688)).point()

    one()
    n = 2000
    t1 = best(lambda: [one() for _ in range(n)], 3) / n
    one_eig = mats[0]
    t_e1 = best(lambda: [np.linalg.eigvals(one_eig) for _ in range(n)], 3) / n
    print(f"single-point modes (parameters + modes + JSON dict): {t1 * 1e6:6.1f} us   (goal <= 100 us)")
    print(f"    baseline: one bare numpy eigvals 6x6:          {t_e1 * 1e6:6.1f} us   ratio {t1 / t_e1:.1f}")


if __name__ == "__main__":
    main()

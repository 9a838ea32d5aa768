"""A 50-point limit-cycle branch from one Hopf point, against the bare time simulation of one orbit period.

Run: ``.venv/bin/python benchmarks/bench_cycles.py [--repeat N] [--points P] [--intervals N]``

Paper gear (``paper-nlg``, L1 = 1.688 m, F_z = 160 kN): the lateral Hopf point at 24.39 m/s, branch continued
over 20-250 m/s by :func:`calibration.cycles.continue_cycles` (collocation, N intervals x 4 Gauss points,
Floquet multipliers of every orbit, fold / period-doubling / torus detection), ``max_points`` points. The Hopf
search and l1 are done once before the timing (they are the critical-speed search, timed in bench_hopf.py).

Baseline, measured in the same run: an ETD2 time simulation (:class:`calibration.simulate.ETD2Integrator`,
compiled) of one period of the last orbit at the same step size, i.e. h = T / (N m), the spacing of the
collocation nodes; and, for scale, today's limit-cycle prediction of an unstable run
(:func:`calibration.bench.limit_cycle_psds`: 70 s simulated at 0.2 ms). The figures printed: the median wall
time of the branch (and its CPU time: the machine may be shared), per point, and the ratios.
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from calibration.bench import limit_cycle_psds
from calibration.cycles import ModelSystem, continue_cycles, hopf_start
from calibration.gear import load_gear
from calibration.hopf import critical_speeds
from calibration.simulate import ETD2Integrator


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--points", type=int, default=50)
    parser.add_argument("--intervals", type=int, default=60)
    args = parser.parse_args()
    gear = load_gear("paper-nlg")
    system = ModelSystem(gear, "speed")
    c = next(c for c in critical_speeds(gear, (20.0, 250.0)) if c.direction == "destabilising")
    hopf = hopf_start(system, c.value, l1=c.first_lyapunov, slope=c.slope, omega=2 * math.pi * c.frequency_hz,
                      A=system.linear(c.value), label=c.label)

    def branch():
        return continue_cycles(system, hopf, (20.0, 250.0), max_points=args.points, intervals=args.intervals)

    b = branch()                                    # compile
    times, cpu = [], []
    for _ in range(args.repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        b = branch()
        times.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    t_branch = statistics.median(times)
    last = b.points[-1]
    h = last.period / (args.intervals * 4)
    steps = int(round(last.period / h))
    integ = ETD2Integrator(system.row(last.parameter), np.zeros(6) + 1e-3, h)
    integ.advance(steps, np.eye(6))
    sims = []
    for _ in range(max(args.repeat, 20)):
        integ = ETD2Integrator(system.row(last.parameter), np.zeros(6) + 1e-3, h)
        t0 = time.perf_counter()
        integ.advance(steps, np.eye(6))
        sims.append(time.perf_counter() - t0)
    t_sim = statistics.median(sims)
    C = np.zeros((1, 6))
    C[0, 3] = 0.5
    limit_cycle_psds(system.row(last.parameter), C, 0.0)
    t0 = time.perf_counter()
    limit_cycle_psds(system.row(last.parameter), C, 0.0)
    t_psd = time.perf_counter() - t0
    print(f"Hopf point {hopf.parameter:.4f} m/s ({hopf.label}, {hopf.criticality}, l1 = {hopf.l1:.3g})")
    print(f"branch: {len(b.points)} points to V = {last.parameter:.3f} m/s (theta {last.amplitudes['theta']:.4f} rad), "
          f"stop {b.stop_reason}, {b.newton_iterations} Newton iterations, N = {args.intervals} x 4")
    print(f"branch time (median of {args.repeat}): {t_branch:.3f} s = {1e3 * t_branch / len(b.points):.1f} ms/point "
          f"(goal <= 2 s); CPU time {statistics.median(cpu):.3f} s")
    print(f"one period by ETD2 at h = T/(4N) = {1e3 * h:.3f} ms ({steps} steps): {1e6 * t_sim:.1f} us; "
          f"ratio branch / one-period simulation = {t_branch / t_sim:.0f}")
    print(f"limit_cycle_psds (70 s at 0.2 ms) for one unstable run: {t_psd:.3f} s; "
          f"ratio per orbit point = {t_branch / len(b.points) / t_psd:.3f}")


if __name__ == "__main__":
    main()

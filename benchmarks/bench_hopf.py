"""The (V, F_z) Hopf diagram of the paper gear: continuation against a dense grid with bisection.

Run: ``.venv/bin/python benchmarks/bench_hopf.py [--repeat N] [--max-step H]``

Box V 2-200 m/s x F_z 10-600 kN at L1 = 1.688 m (the paper's Figure 3), variant ``paper``.

Same resolution, same accuracy:

* resolution H (default 0.01): the largest distance between consecutive points of a curve, in box units
  (each axis scaled to [0, 1]). Continuation (:func:`calibration.hopf.hopf_curves`, ``max_step=H``)
  guarantees it by its step control. A grid of spacing D puts consecutive crossings of a curve on the
  edges of one cell, at most sqrt(2) D apart, so the baseline uses D = H/sqrt(2), i.e.
  ceil(sqrt(2)/H) + 1 nodes per axis (143 for H = 0.01).
* accuracy: continuation points satisfy |lambda - i omega| < 1e-11 max(omega, 1); the baseline bisects
  every sign-changing edge to 1e-11 box units. Both are checked afterwards with numpy's eigenvalues
  (max |Re lambda|/|lambda| printed).

The continuation time includes its 31 x 31 seeding scan, the ordering into curves, closedness and the
double-Hopf points; the baseline yields unordered points only (no curves, no double-Hopf points).
"""

from __future__ import annotations

import argparse
import math
import statistics
import time

import numpy as np

from calibration.gear import load_gear
from calibration.hopf import ParameterPlane, hopf_curves, hopf_points_grid

BOX = (("speed", 2.0, 200.0), ("load", 10e3, 600e3))
COND = {"strut_outer_length": 1.688}


def hopf_residual(plane: ParameterPlane, scaled: np.ndarray, omega: np.ndarray) -> float:
    """max |Re lambda|/|lambda| of the eigenvalue nearest i omega at the points."""
    lam = np.linalg.eigvals(plane.jacobians(scaled))
    z = lam[np.arange(len(lam)), np.argmin(np.abs(lam - 1j * omega[:, None]), axis=1)]
    return float(np.max(np.abs(z.real) / np.abs(z)))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=5)
    parser.add_argument("--max-step", type=float, default=0.01, help="resolution H [box units]")
    args = parser.parse_args()
    gear = load_gear("paper-nlg")
    H = args.max_step
    n = math.ceil(math.sqrt(2.0) / H) + 1
    # warm-up: numba kernels, LAPACK, caches
    hopf_curves(gear, *BOX, max_step=H, **COND)
    hopf_points_grid(gear, *BOX, n=21, **COND)

    t_cont, t_grid = [], []
    for _ in range(args.repeat):
        t0 = time.perf_counter()
        diagram = hopf_curves(gear, *BOX, max_step=H, **COND)
        t_cont.append(time.perf_counter() - t0)
        t0 = time.perf_counter()
        grid = hopf_points_grid(gear, *BOX, n=n, tol=1e-11, **COND)
        t_grid.append(time.perf_counter() - t0)
    plane = ParameterPlane(gear, list(BOX), None, COND)
    cont_pts = np.vstack([c._scaled for c in diagram.curves])
    cont_om = np.concatenate([c.omega for c in diagram.curves])
    chords = [np.linalg.norm(np.diff(np.vstack([c._scaled, c._scaled[:1]]) if c.closed else c._scaled, axis=0),
                             axis=1).max() for c in diagram.curves]
    tc, tg = statistics.median(t_cont), statistics.median(t_grid)
    print(f"(V, F_z) Hopf diagram, paper-nlg, L1 = 1.688 m, box V 2-200 m/s x F_z 10-600 kN, resolution H = {H:g}")
    print(f"  continuation : {tc * 1e3:8.1f} ms  {len(cont_pts):6d} points on {len(diagram.curves)} curves "
          f"({sum(c.closed for c in diagram.curves)} closed), {len(diagram.double_hopf)} double-Hopf points, "
          f"{diagram.stats['rows']} Jacobians, max chord {max(chords):.4f}, "
          f"max |Re l|/|l| = {hopf_residual(plane, cont_pts, cont_om):.1e}")
    print(f"  grid+bisect  : {tg * 1e3:8.1f} ms  {len(grid.points):6d} points, {n} x {n} grid, "
          f"{grid.stats['rows']} eigenvalue problems, "
          f"max |Re l|/|l| = {hopf_residual(plane, grid.scaled, grid.omega):.1e}")
    print(f"  ratio grid/continuation: {tg / tc:.2f}x   (median of {args.repeat} runs; "
          f"runs: continuation {', '.join(f'{t * 1e3:.0f}' for t in t_cont)} ms; "
          f"grid {', '.join(f'{t * 1e3:.0f}' for t in t_grid)} ms)")


if __name__ == "__main__":
    main()

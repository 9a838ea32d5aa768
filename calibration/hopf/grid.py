"""The dense-grid reference of the Hopf curves: sign changes of Re lambda of matched pairs on every edge of a
dense grid, refined by bisection (:func:`hopf_points_grid`; used by the tests and the benchmark).
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.gear import Gear
from calibration.hopf.plane import ParameterPlane, sign_change_edges


@dataclass(frozen=True, eq=False)
class GridHopfPoints:
    """Hopf points on the edges of a dense grid, by bisection (the reference of :func:`hopf_curves`).

    Attributes
    ----------
    points : numpy.ndarray
        (m, 2) parameter values [SI units] (unordered).
    omega : numpy.ndarray
        (m,) Hopf frequencies [rad/s].
    scaled : numpy.ndarray
        (m, 2) box coordinates.
    stats : dict
        ``seconds``, ``rows`` (eigenvalue problems solved), ``grid``.
    """

    points: np.ndarray
    omega: np.ndarray
    scaled: np.ndarray
    stats: dict


def hopf_points_grid(gear: Gear, x: tuple[str, float, float], y: tuple[str, float, float], *,
                     n: int | tuple[int, int] = 141, variant: str | None = None, tol: float = 1e-11,
                     **conditions: Any) -> GridHopfPoints:
    """Dense-grid scan of sign changes of Re lambda (matched pairs) plus bisection on every edge.

    Every grid edge whose matched pair changes the sign of its real part is bisected (all edges at
    once, one batched eigenvalue call per bisection step), following the eigenvalue nearest the one at
    the previous bracket end, until the bracket is below ``tol`` [-] (box units). With grid spacing
    Delta the points of one curve are at most sqrt(2) Delta apart.

    Parameters
    ----------
    gear : Gear
        The gear.
    x, y : (name, lo, hi)
        The two parameters (:func:`canonical_parameter`) and their ranges [SI units].
    n : int or (int, int)
        Grid nodes per axis.
    variant : str, optional
        Model variant; default the gear's.
    tol : float
        Bisection tolerance [-] (box units).
    **conditions
        Fixed conditions and overrides [SI units].
    """
    t0 = time.perf_counter()
    plane = ParameterPlane(gear, [x, y], variant, conditions)
    nx, ny = (n, n) if isinstance(n, int) else n
    sx, sy, P = plane.grid_pairs(nx, ny)
    a_list, b_list, la_list = [], [], []
    for axis, A, _, e_idx, j_idx, iy, ix in sign_change_edges(P):
        p0 = np.column_stack([sx[ix], sy[iy]])
        if axis == 1:
            p1 = np.column_stack([sx[ix + 1], sy[iy]])
        else:
            p1 = np.column_stack([sx[ix], sy[iy + 1]])
        a_list.append(p0)
        b_list.append(p1)
        la_list.append(A[e_idx, j_idx])
    pa = np.concatenate(a_list)
    pb = np.concatenate(b_list)
    la = np.concatenate(la_list)
    neg_a = la.real < 0
    ta = np.zeros(len(pa))
    tb = np.ones(len(pa))
    ref = la.copy()
    edge_len = np.linalg.norm(pb - pa, axis=1)
    while len(pa) and np.max((tb - ta) * edge_len) > tol:
        tm = 0.5 * (ta + tb)
        pm = pa + tm[:, None] * (pb - pa)
        pr = plane.pairs(pm)
        d = np.abs(pr - ref[:, None])
        d = np.where(np.isnan(d), np.inf, d)
        z = pr[np.arange(len(pr)), np.argmin(d, axis=1)]
        same = (z.real < 0) == neg_a
        ta = np.where(same, tm, ta)
        ref = np.where(same, z, ref)
        tb = np.where(same, tb, tm)
    tm = 0.5 * (ta + tb)
    pm = pa + tm[:, None] * (pb - pa)
    omega = np.abs(ref.imag)
    return GridHopfPoints(plane.to_physical(pm), omega, pm, {"seconds": time.perf_counter() - t0,
                                                                "rows": plane.n_rows, "grid": [nx, ny]})

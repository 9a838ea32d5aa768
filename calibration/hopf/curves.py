"""Two-parameter Hopf curves: the results, the seeds of a coarse scan, pseudo-arclength continuation of the
defining system (:func:`hopf_curves`) and the double-Hopf points where two curves cross.

The method (predictor, corrector, step-size control, seeding) is described in the package docstring of
:mod:`calibration.hopf`.
"""

from __future__ import annotations

import itertools
import math
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from scipy import optimize

from calibration.errors import ConditionError, GearFileError
from calibration.gear import Gear
from calibration.hopf.defining import G_TOL, _eig_distance, _hopf_eval, _newton, _tangent, _unit
from calibration.hopf.plane import HopfError, ParameterPlane, _torsional_fraction, sign_change_edges
from calibration.parameters import parameter_unit
from calibration.stability import LABELS, LATERAL, TORSIONAL


@dataclass(frozen=True, eq=False)
class HopfCurve:
    """One Hopf curve in the box: ordered points on which a shimmy pair is on the imaginary axis.

    Attributes
    ----------
    points : numpy.ndarray
        (n, 2) parameter values [SI units of the two axes], ordered along the curve. A closed curve
        does not repeat its first point.
    omega : numpy.ndarray
        (n,) Hopf angular frequency [rad/s].
    torsional_fraction : numpy.ndarray
        (n,) torsional kinetic-energy fraction of the critical mode [-].
    closed : bool
        The curve closes inside the box.
    ends : tuple[str, str]
        How each end terminated: ``boundary``, ``closed``, ``max_points`` or ``failed``.
    residual : numpy.ndarray
        (n,) |lambda - i omega| at each point, estimated from the bordered system [1/s].
    """

    points: np.ndarray
    omega: np.ndarray
    torsional_fraction: np.ndarray
    closed: bool
    ends: tuple[str, str]
    residual: np.ndarray
    _scaled: np.ndarray = field(repr=False, default=None)

    @property
    def frequency_hz(self) -> np.ndarray:
        """(n,) Hopf frequency omega/(2 pi) [Hz]."""
        return self.omega / (2 * math.pi)

    @property
    def labels(self) -> np.ndarray:
        """(n,) int8 label per point: 1 torsional (fraction > 0.5), 0 lateral."""
        return np.where(self.torsional_fraction > 0.5, TORSIONAL, LATERAL).astype(np.int8)

    def _segment_lengths(self) -> np.ndarray:
        s = self._scaled
        if self.closed:
            s = np.vstack([s, s[:1]])
        return np.linalg.norm(np.diff(s, axis=0), axis=1)

    @property
    def torsional_arc_fraction(self) -> float:
        """Share of the curve's length (in box units) on which the critical mode is torsional [-]."""
        seg = self._segment_lengths()
        lab = self.labels.astype(float)
        lab2 = np.concatenate([lab, lab[:1]]) if self.closed else lab
        mid = 0.5 * (lab2[:-1] + lab2[1:])
        total = seg.sum()
        return float((seg * mid).sum() / total) if total > 0 else float(lab.mean())

    @property
    def label(self) -> str:
        """Curve-level label: the label over the larger part of the curve's length."""
        return LABELS[TORSIONAL if self.torsional_arc_fraction > 0.5 else LATERAL]

    @property
    def length(self) -> float:
        """Length of the curve in box units [-]."""
        return float(self._segment_lengths().sum())

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python JSON shape."""
        return {
            "label": self.label, "closed": bool(self.closed),
            "points": self.points.tolist(),
            "labels": [LABELS[int(v)] for v in self.labels],
            "frequency_hz": self.frequency_hz.tolist(),
            "torsional_fraction": self.torsional_fraction.tolist(),
            "torsional_arc_fraction": self.torsional_arc_fraction,
            "ends": list(self.ends),
        }


@dataclass(frozen=True, eq=False)
class DoubleHopf:
    """A double-Hopf point: two pairs on the imaginary axis at once.

    Attributes
    ----------
    point : numpy.ndarray
        (2,) parameter values [SI units].
    omega : numpy.ndarray
        (2,) the two Hopf angular frequencies [rad/s], ascending.
    torsional_fraction : numpy.ndarray
        (2,) torsional fractions of the two critical modes [-].
    curves : tuple[int, int]
        Indices of the two curves (in :attr:`HopfDiagram.curves`) that meet there.
    residual : float
        max |lambda - i omega| of the two pairs [1/s].
    """

    point: np.ndarray
    omega: np.ndarray
    torsional_fraction: np.ndarray
    curves: tuple[int, int]
    residual: float

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python JSON shape."""
        return {"point": self.point.tolist(), "frequency_hz": (self.omega / (2 * math.pi)).tolist(),
                "labels": [LABELS[TORSIONAL if f > 0.5 else LATERAL] for f in self.torsional_fraction],
                "curves": list(self.curves)}


@dataclass(frozen=True, eq=False)
class HopfDiagram:
    """Hopf curves and double-Hopf points of a parameter box.

    Attributes
    ----------
    names : tuple[str, str]
        Canonical names of the x and y parameters.
    lo, hi : numpy.ndarray
        Box bounds [SI units].
    curves : list[HopfCurve]
    double_hopf : list[DoubleHopf]
    gear, variant : str
    fixed : dict
        Fixed conditions and overrides [SI units].
    stats : dict
        ``seconds``, ``points``, ``rows`` (Jacobians evaluated), ``seeds``, ``max_step``.
    """

    names: tuple[str, str]
    lo: np.ndarray
    hi: np.ndarray
    curves: list[HopfCurve]
    double_hopf: list[DoubleHopf]
    gear: str
    variant: str
    fixed: dict
    stats: dict

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python JSON shape: ``{"curves": [...], "double_hopf": [[x, y], ...], ...}``."""
        return {
            "gear": self.gear, "variant": self.variant,
            "x": {"name": self.names[0], "unit": parameter_unit(self.names[0]), "range": [self.lo[0], self.hi[0]]},
            "y": {"name": self.names[1], "unit": parameter_unit(self.names[1]), "range": [self.lo[1], self.hi[1]]},
            "fixed": {k: float(v) for k, v in self.fixed.items()},
            "curves": [c.to_dict() for c in self.curves],
            "double_hopf": [d.point.tolist() for d in self.double_hopf],
            "double_hopf_details": [d.to_dict() for d in self.double_hopf],
            "tolerance": self.stats.get("tolerance"),
        }


# ---------------------------------------------------------------------------------------------
# Seeds from a coarse scan


def _edge_seeds(plane: ParameterPlane, nx: int, ny: int) -> tuple[np.ndarray, ...]:
    """Hopf points on grid edges where a matched pair's real part changes sign.

    Returns initial guesses (m, 3) = (s1, s2, omega), the edge constraints (normal (m, 3) and value
    (m,)), the interpolated eigenvalues (m,), the pairs on the grid (ny, nx, 3) and the two scan cells
    (m, 2) each edge belongs to (-1 outside).
    """
    sx, sy, P = plane.grid_pairs(nx, ny)
    guesses = []
    cells = []
    normals = []
    cvals = []
    refs = []
    for axis, A, Bm, e_idx, j_idx, iy, ix in sign_change_edges(P):   # edges along x, then along y
        ra, rb = A.real, Bm.real
        p0 = np.column_stack([sx[ix], sy[iy]])
        if axis == 1:       # edge (iy, ix)-(iy, ix+1): cells (iy-1, ix) and (iy, ix)
            d = np.array([sx[1] - sx[0], 0.0])
            nrm = np.array([0.0, 1.0, 0.0])
            cell_a = np.where(iy >= 1, (iy - 1) * (nx - 1) + ix, -1)
            cell_b = np.where(iy <= ny - 2, iy * (nx - 1) + ix, -1)
        else:               # edge (iy, ix)-(iy+1, ix): cells (iy, ix-1) and (iy, ix)
            d = np.array([0.0, sy[1] - sy[0]])
            nrm = np.array([1.0, 0.0, 0.0])
            cell_a = np.where(ix >= 1, iy * (nx - 1) + ix - 1, -1)
            cell_b = np.where(ix <= nx - 2, iy * (nx - 1) + ix, -1)
        cells.append(np.column_stack([cell_a, cell_b]))
        r0 = ra[e_idx, j_idx]
        r1 = rb[e_idx, j_idx]
        frac = r0 / (r0 - r1)
        lam = A[e_idx, j_idx] + frac * (Bm[e_idx, j_idx] - A[e_idx, j_idx])
        s = p0 + frac[:, None] * d
        guesses.append(np.column_stack([s, np.abs(lam.imag)]))
        normals.append(np.repeat(nrm[None, :], len(s), axis=0))
        cvals.append(s[:, 1] if axis == 1 else s[:, 0])
        refs.append(lam)
    y0 = np.concatenate(guesses)
    n = np.concatenate(normals)
    cv = np.concatenate(cvals)
    lam = np.concatenate(refs)
    return y0, n, cv, lam, P, np.concatenate(cells).reshape(-1, 2)


def _island_seeds(plane: ParameterPlane, P: np.ndarray) -> list[tuple[np.ndarray, complex]]:
    """Seeds of closed curves smaller than a scan cell.

    A pair whose real part has a discrete local maximum < 0 (or minimum > 0) within one cell's
    variation of zero is maximised (minimised) locally; if the extremum changes sign, the segment from
    the node to the extremum holds a Hopf point, found by bisection of the tracked real part.
    """
    ny, nx, _ = P.shape
    out: list[tuple[np.ndarray, complex]] = []
    hx, hy = 1.0 / (nx - 1), 1.0 / (ny - 1)
    R = P.real
    pad = np.full((ny + 2, nx + 2, 3), np.nan + 0j)
    pad[1:-1, 1:-1] = P
    # the eight neighbours of every node at once (8, ny, nx, 3), each pair matched by nearest eigenvalue
    Nb = np.stack([pad[1 + dy_:ny + 1 + dy_, 1 + dx_:nx + 1 + dx_]
                   for dy_, dx_ in ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))])
    dist = np.abs(P[None, ..., :, None] - Nb[..., None, :])
    dist[np.isnan(dist)] = np.inf
    k = np.argmin(dist, axis=-1)
    val = np.take_along_axis(Nb.real, k, axis=-1)
    nearest = np.take_along_axis(dist, k[..., None], axis=-1)[..., 0]  # the minimum distance
    NB = np.where(np.isfinite(nearest), val, np.nan)    # (8, ny, nx, 3)
    valid = np.isfinite(NB)
    count = valid.sum(axis=0)
    ge = np.all(~valid | (R[None] >= NB), axis=0)
    le = np.all(~valid | (R[None] <= NB), axis=0)
    spread = np.nanmax(np.abs(NB - R[None]), axis=0, initial=0.0)
    near = np.abs(R) <= 2.0 * spread
    cand_max = np.isfinite(R) & (R < 0) & ge & (count >= 3) & near
    cand_min = np.isfinite(R) & (R > 0) & le & (count >= 3) & near
    for iy, ix, j in zip(*np.nonzero(cand_max | cand_min), strict=True):
        lam0 = P[iy, ix, j]
        is_max = bool(cand_max[iy, ix, j])
        sign = -1.0 if is_max else 1.0
        s0 = np.array([ix * hx, iy * hy])
        ref = [lam0]

        def fun(s: np.ndarray, sign: float = sign, ref: list = ref) -> float:
            ss = np.clip(s, 0.0, 1.0)
            pr = plane.pairs(ss[None, :])[0]
            pr = pr[np.isfinite(pr)]
            if pr.size == 0:  # no oscillatory pair here (all eigenvalues real): no crossing of this pair
                return math.inf
            z = pr[np.argmin(np.abs(pr - ref[0]))]
            ref[0] = z
            return sign * z.real

        res = optimize.minimize(fun, s0, method="Nelder-Mead",
                                options={"xatol": 1e-9, "fatol": 1e-14, "initial_simplex":
                                         np.array([s0, s0 + [hx, 0], s0 + [0, hy]]), "maxiter": 400})
        if res.fun >= 0:          # extremum of the same sign: no island
            continue
        s1 = np.clip(res.x, 0.0, 1.0)

        def along(tt: float, s0: np.ndarray = s0, s1: np.ndarray = s1, ref: list = [lam0]) -> float:  # noqa: B006
            s = s0 + tt * (s1 - s0)
            pr = plane.pairs(s[None, :])[0]
            pr = pr[np.isfinite(pr)]
            z = pr[np.argmin(np.abs(pr - ref[0]))]
            ref[0] = z
            return z.real

        tt = optimize.brentq(along, 0.0, 1.0, xtol=1e-12)
        s = s0 + tt * (s1 - s0)
        pr = plane.pairs(s[None, :])[0]
        pr = pr[np.isfinite(pr)]
        z = pr[np.argmin(np.abs(pr - lam0))]
        out.append((s, complex(z)))
    return out


def _null_vectors(A: np.ndarray, lam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Right (c) and left (b) unit eigenvectors of A (K, 6, 6) for the eigenvalues nearest i |Im lam|."""
    K = A.shape[0]
    c = np.empty((K, 6), dtype=complex)
    b = np.empty((K, 6), dtype=complex)
    lr, vr = np.linalg.eig(A)
    ll, vl = np.linalg.eig(A.transpose(0, 2, 1))
    target = 1j * np.abs(lam.imag)
    ir = np.argmin(np.abs(lr - target[:, None]), axis=1)
    il = np.argmin(np.abs(ll - target.conj()[:, None]), axis=1)
    for k in range(K):
        c[k] = vr[k, :, ir[k]]
        b[k] = vl[k, :, il[k]]            # A^T u = conj(lam) u  <=>  u^H A = lam u^H: the left vector
    return _unit(c), _unit(b)


# ---------------------------------------------------------------------------------------------
# Continuation


def _point_to_polyline(points: np.ndarray, poly: np.ndarray, closed: bool) -> tuple[np.ndarray, np.ndarray]:
    """Distance from each point (m, 2) to a polyline (n, 2), and the index of the nearest segment start."""
    if closed:
        poly = np.vstack([poly, poly[:1]])
    if len(poly) == 1:
        d = np.linalg.norm(points - poly[0], axis=1)
        return d, np.zeros(len(points), dtype=int)
    a = poly[:-1]
    ab = poly[1:] - a
    L2 = np.maximum(np.einsum("ij,ij->i", ab, ab), 1e-300)
    ap = points[:, None, :] - a[None, :, :]
    tt = np.clip(np.einsum("mij,ij->mi", ap, ab) / L2, 0.0, 1.0)
    proj = a[None] + tt[..., None] * ab[None]
    d = np.linalg.norm(points[:, None, :] - proj, axis=2)
    k = np.argmin(d, axis=1)
    return d[np.arange(len(points)), k], k


def hopf_curves(gear: Gear, x: tuple[str, float, float], y: tuple[str, float, float], *,
                variant: str | None = None, scan: int | tuple[int, int] = 31, max_step: float = 0.01,
                max_angle: float = 0.15, max_points: int = 20000, islands: bool = True,
                plane: ParameterPlane | None = None, **conditions: Any) -> HopfDiagram:
    """Hopf curves and double-Hopf points of a box of two parameters, by pseudo-arclength continuation.

    Parameters
    ----------
    gear : Gear
        The gear.
    x, y : (name, lo, hi)
        The two parameters (:func:`canonical_parameter`: speed, load, strut_outer_length/l1, pressure,
        C_sh, p_L, K_theta, ...) and their ranges [SI units].
    variant : str, optional
        Model variant; default the gear's.
    scan : int or (int, int)
        Nodes per axis of the seeding scan.
    max_step : float
        Largest chord between consecutive curve points [box units]: the resolution of the curves.
    max_angle : float
        Largest turn of the tangent per step [rad].
    max_points : int
        Cap on points per curve.
    islands : bool
        Look for closed curves smaller than a scan cell (local extrema of Re lambda near zero).
    plane : ParameterPlane, optional
        The box already built from the same ``gear``, axes, ``variant`` and ``conditions`` (e.g. by
        :func:`calibration.maps.stability_map`), used instead of building it again; its row count goes on.
    **conditions
        Fixed conditions and overrides [SI units].

    Returns
    -------
    HopfDiagram
        Curves with points satisfying the Hopf condition |lambda - i omega| < G_TOL max(omega, 1)
        (G_TOL = 1e-11), so |Re lambda|/|lambda| < 1e-11; double-Hopf points to the
        same accuracy (far below the 1e-6 relative required).
    """
    t_start = time.perf_counter()
    if plane is None:
        plane = ParameterPlane(gear, [x, y], variant, conditions)
    nx, ny = (scan, scan) if isinstance(scan, int) else scan
    if nx < 3 or ny < 3:
        raise HopfError("scan: expected at least 3 nodes per axis")
    if not 0 < max_step <= 0.25:
        raise HopfError("max_step: expected a box fraction in (0, 0.25]")
    # evaluation margin around the box: iterates may step slightly outside
    margin = 0.05
    try:
        plane._build_slow(np.array([[-margin, -margin], [1 + margin, 1 + margin],
                                    [-margin, 1 + margin], [1 + margin, -margin]]))
    except (ConditionError, GearFileError):
        margin = 0.0
    lo_b, hi_b = -margin, 1.0 + margin

    # seeds
    y0, n0, c0, lam0, P, cells = _edge_seeds(plane, nx, ny)
    seeds_y: list[np.ndarray] = []
    seed_cells: list[np.ndarray] = []
    if len(y0):
        A0 = plane.jacobians(y0[:, :2])
        c_vec, b_vec = _null_vectors(A0, lam0)
        ys, conv, ev, _ = _newton(plane, y0, n0, c0, b_vec, c_vec, max_iter=8, lo=lo_b, hi=hi_b)
        inside = np.all((ys[:, :2] >= -1e-9) & (ys[:, :2] <= 1 + 1e-9), axis=1) & (ys[:, 2] > 0)
        keep = conv & inside
        seeds_y.extend(ys[keep])
        seed_cells.extend(cells[keep])
    if islands:
        for s, z in _island_seeds(plane, P):
            seeds_y.append(np.array([s[0], s[1], abs(z.imag)]))
            seed_cells.append(np.array([-1, -1]))
    seeds = np.array(seeds_y).reshape(-1, 3)
    n_seeds = len(seeds)
    group = _group_seeds(seeds, np.array(seed_cells).reshape(-1, 2))
    covered = np.zeros(n_seeds, dtype=bool)
    curves: list[HopfCurve] = []
    cover_tol = max(2e-3, 0.3 * max_step)

    def mark_covered(curve: HopfCurve) -> None:
        if not n_seeds:
            return
        d, k = _point_to_polyline(seeds[:, :2], curve._scaled, curve.closed)
        om = curve.omega[np.minimum(k, len(curve.omega) - 1)]
        match = (d < cover_tol) & (np.abs(om - seeds[:, 2]) < 0.05 * seeds[:, 2])
        covered[match] = True

    while not np.all(covered):
        # one uncovered seed per group (seeds linked through scan cells: probably one curve), up to 6
        picks: list[int] = []
        taken: set[int] = set()
        for i in np.flatnonzero(~covered):
            if group[i] not in taken:
                picks.append(int(i))
                taken.add(int(group[i]))
            if len(picks) == 6:
                break
        new = _continue(plane, seeds[picks], max_step, max_angle, max_points, lo_b, hi_b)
        for i, curve in zip(picks, new, strict=True):
            if covered[i]:
                continue      # an earlier curve of this round already holds this seed
            curves.append(curve)
            mark_covered(curve)
            covered[i] = True
    double = _double_hopf(plane, curves)
    elapsed = time.perf_counter() - t_start
    stats = {"seconds": elapsed, "points": int(sum(len(c.points) for c in curves)), "rows": plane.n_rows,
             "seeds": n_seeds, "max_step": max_step, "scan": [nx, ny],
             "tolerance": f"|lambda - i omega| < {G_TOL:g} max(omega, 1)"}
    return HopfDiagram(plane.names, plane.lo.copy(), plane.hi.copy(), curves, double, gear.name, plane.variant,
                       dict(plane.fixed), stats)


def _group_seeds(seeds: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Group label per seed: seeds on edges of a common scan cell with frequencies within 3 % are linked
    (union-find), so that each group is most likely one curve and is continued from one seed only."""
    n = len(seeds)
    parent = np.arange(n)

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    by_cell: dict[int, list[int]] = {}
    for i in range(n):
        for cell in cells[i]:
            if cell >= 0:
                by_cell.setdefault(int(cell), []).append(i)
    for members in by_cell.values():
        for a, b in itertools.combinations(members, 2):
            if abs(seeds[a, 2] - seeds[b, 2]) < 0.03 * seeds[a, 2]:
                ra, rb = find(a), find(b)
                if ra != rb:
                    parent[rb] = ra
    return np.array([find(i) for i in range(n)])


def _continue(plane: ParameterPlane, seeds: np.ndarray, max_step: float, max_angle: float, max_points: int,
              lo_b: float, hi_b: float) -> list[HopfCurve]:
    """Continue every seed in both directions, all branches in lockstep (one batched corrector per step).

    Predictor: second order, y + h t + h^2/2 k with k the change of the tangent per unit length over
    the last step (Euler for the first step). Corrector: :func:`_newton` with the plane arclength
    constraint, or with ``s_j = 0/1`` when the predictor leaves the box (the end point is then solved
    on the boundary).
    """
    m = len(seeds)
    nb = 2 * m
    A = plane.jacobians(seeds[:, :2])
    c_vec, b_vec = _null_vectors(A, 1j * seeds[:, 2])
    ev = _hopf_eval(plane, seeds, b_vec, c_vec)
    tan0 = _tangent(ev)
    frac0 = _torsional_fraction(ev.v, ev.rows)
    sign = np.tile([1.0, -1.0], m)
    src = np.repeat(np.arange(m), 2)
    Y = seeds[src].copy()
    T = tan0[src] * sign[:, None]
    Kc = np.zeros((nb, 3))                     # tangent change per unit length
    Bv = _unit(ev.w)[src]
    Cv = _unit(ev.v)[src]
    H = np.full(nb, 0.25 * max_step)
    h_cap = max_step * math.cos(max_angle)     # so that chords stay below max_step
    status = np.array(["active"] * nb, dtype=object)
    pts: list[list[np.ndarray]] = [[Y[i].copy()] for i in range(nb)]
    d0 = _eig_distance(ev)
    res: list[list[float]] = [[float(d0[src[i]])] for i in range(nb)]
    frac: list[list[float]] = [[float(frac0[src[i]])] for i in range(nb)]
    h_min = 1e-7
    eps_box = 1e-12
    eye3 = np.eye(3)
    while True:
        act = np.flatnonzero(status == "active")
        if len(act) == 0:
            break
        y, t, h = Y[act], T[act], H[act]
        pred = y + h[:, None] * t + 0.5 * (h * h)[:, None] * Kc[act]
        tp = t.copy()
        tp[:, 2] = 0.0
        N = tp / np.sqrt(tp[:, 0] ** 2 + tp[:, 1] ** 2)[:, None]
        C = (N * pred).sum(axis=1)
        bnd_axis = np.full(len(act), -1)
        bnd_val = np.zeros(len(act))
        outside = np.any((pred[:, :2] < 0.0) | (pred[:, :2] > 1.0), axis=1)
        for k in np.flatnonzero(outside):
            taus = []
            for j in range(2):
                if t[k, j] < 0 and pred[k, j] < 0.0:
                    taus.append(((0.0 - y[k, j]) / (h[k] * t[k, j]), j, 0.0))
                elif t[k, j] > 0 and pred[k, j] > 1.0:
                    taus.append(((1.0 - y[k, j]) / (h[k] * t[k, j]), j, 1.0))
            if not taus:
                continue
            tau, j, val = min(taus)
            tau = min(max(tau, 0.0), 1.0)
            pred[k] = y[k] + tau * h[k] * t[k]
            N[k] = eye3[j]
            C[k] = val
            bnd_axis[k], bnd_val[k] = j, val
        Ys, conv, evs, iters = _newton(plane, pred, N, C, Bv[act], Cv[act], lo=lo_b, hi=hi_b)
        tn = _tangent(evs)
        dot = tn[:, 0] * t[:, 0] + tn[:, 1] * t[:, 1]
        tn[dot < 0] *= -1.0
        dxy = Ys[:, :2] - y[:, :2]
        dist = np.sqrt(dxy[:, 0] ** 2 + dxy[:, 1] ** 2)
        ang = np.arccos(np.clip(np.abs(dot), -1.0, 1.0))
        ok = (conv & (dist <= 2.5 * h + 1e-12) & (ang <= max_angle)
              & (np.abs(Ys[:, 2] - y[:, 2]) <= 0.1 * np.abs(y[:, 2])) & (Ys[:, 2] > 0))
        left_box = (bnd_axis < 0) & np.any((Ys[:, :2] < -eps_box) | (Ys[:, :2] > 1 + eps_box), axis=1)
        ok &= ~left_box
        fracs = _torsional_fraction(evs.v, evs.rows)
        dists = _eig_distance(evs)
        wn, vn = _unit(evs.w), _unit(evs.v)
        for k, i in enumerate(act):
            if not ok[k]:
                H[i] *= 0.5
                if H[i] < h_min:
                    status[i] = "failed"
                continue
            ynew = Ys[k].copy()
            if bnd_axis[k] >= 0:
                ynew[bnd_axis[k]] = bnd_val[k]
            step = max(dist[k], 1e-300)
            Kc[i] = (tn[k] - T[i]) / step
            Y[i] = ynew
            T[i] = tn[k]
            Bv[i] = wn[k]
            Cv[i] = vn[k]
            pts[i].append(ynew)
            res[i].append(float(dists[k]))
            frac[i].append(float(fracs[k]))
            if bnd_axis[k] >= 0:
                status[i] = "boundary"
                continue
            if iters[k] <= 3 and ang[k] < 0.5 * max_angle:
                H[i] = min(1.5 * H[i], h_cap)
            else:
                H[i] = min(H[i], h_cap)
            if len(pts[i]) >= max_points:
                status[i] = "max_points"
        # closure: the two branches grown from a seed meet on the far side of a closed curve
        for i in range(m):
            ip, im = 2 * i, 2 * i + 1
            if "active" not in (status[ip], status[im]) or "boundary" in (status[ip], status[im]):
                continue
            if len(pts[ip]) + len(pts[im]) < 6:
                continue
            gap = Y[im, :2] - Y[ip, :2]
            d = math.hypot(gap[0], gap[1])
            if abs(Y[ip, 2] - Y[im, 2]) > 0.05 * Y[ip, 2]:
                continue
            if not (T[ip, :2] @ gap > 0 and T[im, :2] @ (-gap) > 0):
                continue
            if d <= max_step:
                status[ip] = status[im] = "closed"
            elif d < H[ip] + H[im] + max_step:
                H[ip] = min(H[ip], 0.45 * d)      # slow down so that the tips cannot pass each other
                H[im] = min(H[im], 0.45 * d)
    curves = []
    for i in range(m):
        ip, im = 2 * i, 2 * i + 1
        P = np.array(pts[im][::-1] + pts[ip][1:])
        closed = status[ip] == "closed"
        curves.append(HopfCurve(plane.to_physical(P[:, :2]), P[:, 2].copy(),
                                np.array(frac[im][::-1] + frac[ip][1:]), closed, (str(status[im]), str(status[ip])),
                                np.array(res[im][::-1] + res[ip][1:]), P[:, :2].copy()))
    return curves


# ---------------------------------------------------------------------------------------------
# Double-Hopf points


def _segment_intersections(P: np.ndarray, Q: np.ndarray, same: bool) -> list[tuple[int, int, float, float]]:
    """Intersections of polyline segments P[i]P[i+1] and Q[j]Q[j+1]: (i, j, t along P, u along Q)."""
    a, ab = P[:-1], np.diff(P, axis=0)
    c, cd = Q[:-1], np.diff(Q, axis=0)
    den = ab[:, None, 0] * cd[None, :, 1] - ab[:, None, 1] * cd[None, :, 0]
    ac = c[None, :, :] - a[:, None, :]
    with np.errstate(divide="ignore", invalid="ignore"):
        t = (ac[..., 0] * cd[None, :, 1] - ac[..., 1] * cd[None, :, 0]) / den
        u = (ac[..., 0] * ab[:, None, 1] - ac[..., 1] * ab[:, None, 0]) / den
    hit = (np.abs(den) > 0) & (t >= 0) & (t <= 1) & (u >= 0) & (u <= 1)
    if same:
        ii, jj = np.meshgrid(np.arange(len(a)), np.arange(len(c)), indexing="ij")
        hit &= np.abs(ii - jj) > 1
        n = len(a)
        hit &= ~((ii == 0) & (jj == n - 1)) & ~((jj == 0) & (ii == n - 1))
        hit &= ii < jj
    return [(int(i), int(j), float(t[i, j]), float(u[i, j])) for i, j in zip(*np.nonzero(hit), strict=True)]


def _double_hopf(plane: ParameterPlane, curves: list[HopfCurve]) -> list[DoubleHopf]:
    """Locate crossings of Hopf curves with different frequencies and refine them by Newton.

    Unknowns (s1, s2, omega1, omega2); equations g(s, omega1) = g(s, omega2) = 0 (4 real), each with
    its own bordering vectors; converged to Newton steps < 1e-13 box units.
    """
    cands = []
    for ia, ca in enumerate(curves):
        for ib in range(ia, len(curves)):
            cb = curves[ib]
            Pa = np.vstack([ca._scaled, ca._scaled[:1]]) if ca.closed else ca._scaled
            Pb = np.vstack([cb._scaled, cb._scaled[:1]]) if cb.closed else cb._scaled
            oa = np.append(ca.omega, ca.omega[0]) if ca.closed else ca.omega
            ob = np.append(cb.omega, cb.omega[0]) if cb.closed else cb.omega
            for i, j, t, u in _segment_intersections(Pa, Pb, ia == ib):
                wa = oa[i] + t * (oa[i + 1] - oa[i])
                wb = ob[j] + u * (ob[j + 1] - ob[j])
                if abs(wa - wb) < 1e-3 * max(wa, wb):
                    continue          # same frequency: not a double Hopf (or a 1:1 resonance)
                s = Pa[i] + t * (Pa[i + 1] - Pa[i])
                cands.append((s, wa, wb, ia, ib))
    out: list[DoubleHopf] = []
    if not cands:
        return out
    S = np.array([c[0] for c in cands])
    W = np.array([[c[1], c[2]] for c in cands])
    K = len(cands)
    A = plane.jacobians(S)
    cv1, bv1 = _null_vectors(A, 1j * W[:, 0])
    cv2, bv2 = _null_vectors(A, 1j * W[:, 1])
    Bv = np.concatenate([bv1, bv2])
    Cv = np.concatenate([cv1, cv2])
    conv = np.zeros(K, dtype=bool)
    for _ in range(20):
        Y = np.concatenate([np.column_stack([S, W[:, 0]]), np.column_stack([S, W[:, 1]])])
        ev = _hopf_eval(plane, Y, Bv, Cv)
        g1, g2 = ev.g[:K], ev.g[K:]
        d1, d2 = ev.dg[:K], ev.dg[K:]
        J = np.zeros((K, 4, 4))
        J[:, 0, :2], J[:, 0, 2] = d1[:, :2].real, d1[:, 2].real
        J[:, 1, :2], J[:, 1, 2] = d1[:, :2].imag, d1[:, 2].imag
        J[:, 2, :2], J[:, 2, 3] = d2[:, :2].real, d2[:, 2].real
        J[:, 3, :2], J[:, 3, 3] = d2[:, :2].imag, d2[:, 2].imag
        F = np.column_stack([g1.real, g1.imag, g2.real, g2.imag])
        dx = np.linalg.solve(J, -F[:, :, None])[:, :, 0]
        S = S + dx[:, :2]
        W = W + dx[:, 2:]
        Bv = _unit(ev.w)
        Cv = _unit(ev.v)
        step = np.max(np.abs(dx[:, :2]), axis=1) + np.max(np.abs(dx[:, 2:]), axis=1) / np.max(W, axis=1)
        conv = step < 1e-13
        if np.all(conv):
            break
    Y = np.concatenate([np.column_stack([S, W[:, 0]]), np.column_stack([S, W[:, 1]])])
    ev = _hopf_eval(plane, Y, Bv, Cv)
    frac = _torsional_fraction(ev.v, ev.rows)
    dist = _eig_distance(ev)
    for k in range(K):
        if not conv[k] or np.any(S[k] < -1e-9) or np.any(S[k] > 1 + 1e-9):
            continue
        if any(np.linalg.norm(S[k] - plane.to_scaled(d.point)) < 1e-7 for d in out):
            continue
        order = np.argsort(W[k])
        out.append(DoubleHopf(plane.to_physical(S[k]), W[k][order], np.array([frac[k], frac[K + k]])[order],
                              (cands[k][3], cands[k][4]), float(max(dist[k], dist[K + k]))))
    return out

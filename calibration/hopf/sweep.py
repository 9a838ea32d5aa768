"""One-parameter sweeps: eigenvalue pairs tracked along a parameter and their crossings of the imaginary axis.

:func:`critical_values` (any parameter) and :func:`critical_speeds` (the speed) find every crossing in a range
as a root of Re lambda of a tracked pair (Brent's method), with the analytic eigenvalue derivative
d lambda/dp = w^H (dA/dp) v / (w^H v) for its direction [Kuznetsov 2004, Sec. 10.2].
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy import optimize

from calibration.gear import Gear
from calibration.hopf.plane import HopfError, ParameterPlane, _torsional_fraction
from calibration.stability import LABELS, LATERAL, TORSIONAL


@dataclass(frozen=True)
class Crossing:
    """A Hopf point along one parameter: a tracked shimmy pair crosses the imaginary axis.

    Attributes
    ----------
    value : float
        Parameter value at the crossing [SI unit of the parameter]; the speed [m/s] for
        :func:`critical_speeds`.
    parameter : str
        Canonical parameter name.
    frequency_hz : float
        omega/(2 pi) at the crossing [Hz].
    torsional_fraction : float
        Torsional kinetic-energy fraction of the critical mode [-] (MODEL.md section 7).
    label : str
        ``torsional`` (fraction > 0.5) or ``lateral``.
    direction : str
        ``destabilising`` when Re lambda increases through 0 with the parameter, else ``stabilising``.
    slope : float
        d Re(lambda)/dp at the crossing [1/s per unit of p], from the analytic eigenvalue derivative.
    residual : float
        |Re lambda| at the reported value [1/s].
    bracket : tuple[float, float]
        Final bracket of the root [unit of p]; its width is below the requested tolerance.
    first_lyapunov : float or None
        First Lyapunov coefficient l1 (:mod:`calibration.lyapunov`); < 0 supercritical onset.
    """

    value: float
    parameter: str
    frequency_hz: float
    torsional_fraction: float
    label: str
    direction: str
    slope: float
    residual: float
    bracket: tuple[float, float]
    first_lyapunov: float | None = None

    @property
    def speed(self) -> float:
        """The crossing value when the parameter is the speed [m/s]."""
        return self.value

    @property
    def criticality(self) -> str | None:
        """``supercritical`` (l1 < 0), ``subcritical`` (l1 > 0) or None when not computed."""
        if self.first_lyapunov is None:
            return None
        return "supercritical" if self.first_lyapunov < 0 else "subcritical"

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python JSON shape (the key ``speed`` holds :attr:`value` for a speed sweep)."""
        key = "speed" if self.parameter == "speed" else "value"
        return {key: self.value, "label": self.label, "frequency_hz": self.frequency_hz,
                "direction": self.direction, "torsional_fraction": self.torsional_fraction,
                "slope": self.slope, "residual": self.residual, "first_lyapunov": self.first_lyapunov,
                "criticality": self.criticality}


def _assignments(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Best and second-best matchings of the pair lists a, b (m, 3) (NaN = absent), by total distance.

    Returns (perm index of the best, best cost, second-best cost) per row; :data:`_PERMS` holds the
    permutations.
    """
    d = np.abs(a[:, :, None] - b[:, None, :])
    both_nan = np.isnan(a)[:, :, None] & np.isnan(b)[:, None, :]
    scale = np.nanmax(np.abs(np.concatenate([a, b], axis=1)), axis=1, initial=1.0)
    d = np.where(both_nan, 0.0, np.where(np.isnan(d), 1e3 * scale[:, None, None], d))
    cost = np.stack([d[:, [0, 1, 2], list(p)].sum(axis=1) for p in _PERMS], axis=1)
    order = np.argsort(cost, axis=1)
    best = order[:, 0]
    c1 = np.take_along_axis(cost, order[:, :1], axis=1)[:, 0]
    c2 = np.take_along_axis(cost, order[:, 1:2], axis=1)[:, 0]
    return best, c1, c2


_PERMS = list(itertools.permutations(range(3)))


def track_pairs(pairs_at: Callable[[np.ndarray], np.ndarray], t: np.ndarray, max_rounds: int = 40,
                ambiguity: float = 0.25, max_samples: int = 20_000) -> tuple[np.ndarray, np.ndarray]:
    """Sample eigenvalue pairs along a parameter and order them into continuous tracks.

    Consecutive samples are matched by the permutation of minimal total eigenvalue distance; where the
    best matching is not clearly better than the second best (cost ratio above ``ambiguity``), the
    interval is bisected and re-sampled, up to ``max_rounds`` times, so that tracks survive
    near-crossings of the shimmy frequencies (sorting by frequency would swap the modes there).

    Parameters
    ----------
    pairs_at : callable
        ``pairs_at(t) -> (len(t), 3)`` complex: the Im > 0 eigenvalues at the samples, NaN-padded.
    t : numpy.ndarray
        Initial samples, increasing [the unit of the swept parameter].
    max_rounds : int
        Refinement rounds.
    ambiguity : float
        Largest accepted ratio of best to second-best matching cost [-].
    max_samples : int
        Refinement stops before the samples exceed this number (a sweep where pairs keep appearing and
        vanishing would otherwise double them every round); the tracks are then the best matching found.

    Returns
    -------
    (numpy.ndarray, numpy.ndarray)
        The refined samples t (m,) and ``tracks`` (m, 3): ``tracks[k, j]`` is the eigenvalue of track j
        at t[k] (NaN where the pair does not exist).
    """
    t = np.asarray(t, dtype=float)
    P = pairs_at(t)
    min_width = 1e-11
    for _ in range(max_rounds):
        _, c1, c2 = _assignments(P[:-1], P[1:])
        amb = (c1 > ambiguity * c2) & (np.diff(t) > min_width)
        if not np.any(amb) or t.size + int(np.count_nonzero(amb)) > max_samples:
            break
        mids = 0.5 * (t[:-1][amb] + t[1:][amb])
        Pm = pairs_at(mids)
        t = np.concatenate([t, mids])
        P = np.concatenate([P, Pm])
        order = np.argsort(t)
        t, P = t[order], P[order]
    best, _, _ = _assignments(P[:-1], P[1:])
    # position in P[k] of track j: perm_{k+1} = p_k[perm_k], P[k][i] matching P[k+1][p_k[i]] (integer
    # composition in plain Python, then one gather: the same tracks as indexing row by row)
    perms = [(0, 1, 2)]
    for b in best.tolist():
        p = _PERMS[b]
        q = perms[-1]
        perms.append((p[q[0]], p[q[1]], p[q[2]]))
    tracks = np.take_along_axis(P, np.array(perms, dtype=np.intp), axis=1)
    return t, tracks


def _eig_derivative(A: np.ndarray, dA: np.ndarray, lam_guess: complex) -> tuple[complex, complex, np.ndarray]:
    """Eigenvalue nearest ``lam_guess``, its derivative w^H dA v/(w^H v), and right eigenvector v."""
    import scipy.linalg as sla

    lam, vl, vr = sla.eig(A, left=True, right=True)
    i = int(np.argmin(np.abs(lam - lam_guess)))
    v = vr[:, i]
    w = vl[:, i]
    dlam = (w.conj() @ dA @ v) / (w.conj() @ v)
    return complex(lam[i]), complex(dlam), v


def critical_values(gear: Gear, parameter: str, value_range: tuple[float, float], *, variant: str | None = None,
                    samples: int = 400, xtol: float = 1e-10, lyapunov: bool = True,
                    **conditions: Any) -> list[Crossing]:
    """Every value of one parameter in a range where a shimmy pair crosses the imaginary axis.

    The pairs are sampled on ``samples`` points and tracked (:func:`track_pairs`, with interval
    refinement at ambiguous matchings); each sign change of Re lambda of a track is solved with
    Brent's method on Re lambda of the tracked eigenvalue (the eigenvalue nearest the interpolation of
    the bracket's end values) to ``xtol`` [unit of the parameter], then the analytic derivative
    d lambda/dp = w^H (dA/dp) v / (w^H v) gives the direction. Tangencies (Re lambda touching zero
    between samples) are caught by refining discrete extrema of Re lambda near zero.

    Parameters
    ----------
    gear : Gear
        The gear.
    parameter : str
        Parameter name (:func:`canonical_parameter`), e.g. ``speed``.
    value_range : (float, float)
        Range [SI unit of the parameter].
    variant : str, optional
        Model variant; default the gear's.
    samples : int
        Initial number of samples.
    xtol : float
        Absolute tolerance of the roots [unit of the parameter].
    lyapunov : bool
        Compute the first Lyapunov coefficient at each crossing (:mod:`calibration.lyapunov`).
    **conditions
        Fixed conditions and overrides (speed, load, strut_outer_length, pressure, gear keys) [SI].

    Returns
    -------
    list[Crossing]
        Sorted by value.
    """
    lo, hi = (float(v) for v in value_range)
    plane = ParameterPlane(gear, [(parameter, lo, hi)], variant, conditions)
    name = plane.names[0]
    width = hi - lo
    t, tracks = track_pairs(lambda tt: plane.pairs(tt[:, None]), np.linspace(0.0, 1.0, max(int(samples), 8)))
    t, tracks = _refine_extrema(plane, t, tracks)
    out: list[Crossing] = []
    rows_cache: dict[float, np.ndarray] = {}

    def tracked(tt: float, ref: complex) -> complex:
        pr = plane.pairs(np.array([[tt]]))[0]
        pr = pr[np.isfinite(pr)]
        return complex(pr[np.argmin(np.abs(pr - ref))])

    for j in range(tracks.shape[1]):
        re = tracks[:, j].real
        ok = np.isfinite(re[:-1]) & np.isfinite(re[1:])
        idx = np.flatnonzero(ok & ((re[:-1] < 0) != (re[1:] < 0)))     # 0 counts as >= 0
        for k in idx:
            ta, tb = t[k], t[k + 1]
            la, lb = tracks[k, j], tracks[k + 1, j]

            def f(tt: float, ta: float = ta, tb: float = tb, la: complex = la, lb: complex = lb) -> float:
                ref = la + (lb - la) * (tt - ta) / (tb - ta)
                return tracked(tt, ref).real

            root, info = optimize.brentq(f, ta, tb, xtol=xtol / width, rtol=4 * np.finfo(float).eps,
                                         full_output=True, maxiter=200)
            ref = la + (lb - la) * (root - ta) / (tb - ta)
            lam = tracked(root, ref)
            # analytic derivative d lambda/ds, dA/ds by a central difference of the analytic Jacobian
            h = 1e-6
            As = plane.jacobians(np.array([[root], [root + h], [root - h]]))
            lam0, dlam, v = _eig_derivative(As[0], (As[1] - As[2]) / (2 * h), lam)
            rows = plane.rows(np.array([[root]]))
            rows_cache[root] = rows
            frac = float(_torsional_fraction(v, rows[0]))
            slope = dlam.real / width
            # bracket: one tolerance either side, checked by sign
            half = 0.5 * xtol / width
            b_lo, b_hi = max(ta, root - half), min(tb, root + half)
            l1 = None
            if lyapunov:
                from calibration.lyapunov import model_first_lyapunov

                l1 = model_first_lyapunov(rows[0], omega=abs(lam0.imag)).l1
            out.append(Crossing(
                value=float(plane.to_physical(np.array([root]))[0]), parameter=name,
                frequency_hz=abs(lam0.imag) / (2 * math.pi), torsional_fraction=frac,
                label=LABELS[TORSIONAL if frac > 0.5 else LATERAL],
                direction="destabilising" if slope > 0 else "stabilising", slope=float(slope),
                residual=abs(lam0.real),
                bracket=(float(plane.to_physical(np.array([b_lo]))[0]), float(plane.to_physical(np.array([b_hi]))[0])),
                first_lyapunov=l1))
    out.sort(key=lambda c: c.value)
    return out


def _refine_extrema(plane: ParameterPlane, t: np.ndarray, tracks: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Add samples at extrema of Re lambda near zero so that double crossings between samples show."""
    extra: list[float] = []
    re_all = tracks.real
    # the candidates, all at once: interior samples k of track j with a discrete maximum below zero or
    # minimum above it, within twice its larger step of zero
    r0, rm, rp = re_all[1:-1], re_all[:-2], re_all[2:]
    with np.errstate(invalid="ignore"):
        finite = np.isfinite(r0) & np.isfinite(rm) & np.isfinite(rp)
        is_max_all = finite & (r0 >= rm) & (r0 >= rp) & (r0 < 0)
        is_min_all = finite & (r0 <= rm) & (r0 <= rp) & (r0 > 0)
        near = np.abs(r0) <= 2.0 * np.maximum(np.abs(r0 - rm), np.abs(r0 - rp))
    ks, js = np.nonzero((is_max_all | is_min_all) & near)
    for k, j in sorted(zip((ks + 1).tolist(), js.tolist(), strict=True), key=lambda kj: (kj[1], kj[0])):
        is_max = bool(is_max_all[k - 1, j])
        sign = -1.0 if is_max else 1.0
        ref = tracks[k, j]

        def g(tt: float, sign: float = sign, ref: complex = ref) -> float:
            pr = plane.pairs(np.array([[tt]]))[0]
            pr = pr[np.isfinite(pr)]
            return sign * pr[np.argmin(np.abs(pr - ref))].real

        res = optimize.minimize_scalar(g, bounds=(t[k - 1], t[k + 1]), method="bounded",
                                       options={"xatol": 1e-12})
        if res.fun < 0:           # the extremum has the other sign: two crossings
            extra.append(float(res.x))
    if not extra:
        return t, tracks
    return track_pairs(lambda tt: plane.pairs(tt[:, None]), np.unique(np.concatenate([t, extra])))


def critical_speeds(gear: Gear, speed_range: tuple[float, float] = (1.0, 250.0), *, variant: str | None = None,
                    samples: int = 400, xtol: float = 1e-10, lyapunov: bool = True,
                    **conditions: Any) -> list[Crossing]:
    """Critical shimmy speeds: every speed in ``speed_range`` [m/s] where a shimmy pair crosses the axis.

    See :func:`critical_values` for ``gear``, ``variant``, ``samples`` and ``lyapunov``; ``conditions`` are
    the fixed load [N], strut_outer_length [m] and any overrides. Roots to ``xtol`` [m/s] (default
    1e-10 m/s).
    """
    if "speed" in conditions:
        raise HopfError("speed is the swept parameter; give speed_range instead")
    return critical_values(gear, "speed", speed_range, variant=variant, samples=samples, xtol=xtol,
                           lyapunov=lyapunov, **conditions)

"""Hopf bifurcations of straight rolling: critical speeds, two-parameter Hopf curves, double-Hopf points.

A shimmy mode goes unstable where a complex pair of the linearisation at straight rolling (MODEL.md
section 7) crosses the imaginary axis, lambda = +/- i omega: a Hopf bifurcation of the nonlinear model.
This module finds those points

* along one parameter (:func:`critical_values`, :func:`critical_speeds`): every crossing in a range,
  as a root of Re lambda of the *tracked* pair (consecutive samples matched by minimal eigenvalue
  distance, refined where the matching is ambiguous) to 1e-10 of the parameter, with Brent's method and
  the analytic eigenvalue derivative d lambda/dp = w^H (dA/dp) v / (w^H v) [Kuznetsov 2004, Sec. 10.2]
  for the direction (destabilising / stabilising);
* in a plane of two parameters (:func:`hopf_curves`): every Hopf curve in a box, by pseudo-arclength
  continuation of the Hopf defining system, seeded from a coarse scan, with double-Hopf points;
* :func:`hopf_points_grid`: the dense-grid-plus-bisection reference of the same curves (used by the
  tests and the benchmark).

Defining system (continuation)
------------------------------
Unknowns ``y = (s1, s2, omega)``: the two parameters scaled to the box, ``s = (p - lo)/(hi - lo)``,
so that V [m/s], F_z [N] and L1 [m] are comparable, and the Hopf frequency omega [rad/s]. With
``M = A(p) - i omega I`` (A the 6 x 6 analytic Jacobian of :func:`calibration.model.jacobian`) the
complex bordered system [Govaerts 2000, Sec. 4; MatCont's minimally augmented Hopf system]

    [ M    b ] [v]   [0]
    [ c^H  0 ] [g] = [1]

defines a scalar g(s, omega) that vanishes exactly when i omega is an eigenvalue of A; b and c are
the left and right null vectors at the previous point. ``Re g = Im g = 0`` are two real equations in
three unknowns: a curve. Derivatives are exact in g: dg/dz = -w^H (dM/dz) v with w from the adjoint
bordered system, so dg/domega = i w^H v and dg/ds_k = -w^H (dA/ds_k) v (dA/ds_k by a central
difference of the analytic Jacobian, step 1e-6 of the box).

Why this rather than Re lambda(s1, s2) = 0 of a tracked pair: (i) omega is an unknown, so two Hopf
curves of *different* pairs are disjoint in (s1, s2, omega) space -- a double-Hopf point, where the
curves cross in the plane, is a regular point of both and the corrector cannot jump to the other
curve; (ii) no eigen-decomposition and no pair matching per corrector iteration (a 7 x 7 complex
solve, batched over every branch being continued), so near-crossings of the two shimmy frequencies
do not matter; (iii) g is smooth, with a regular Jacobian wherever the pair is simple and crosses
transversally. The arclength constraint is taken in the parameter plane, ``t_p . (s - s_pred) = 0``
with the unit plane tangent t_p; this is regular because a Hopf curve's projection onto the plane is
regular wherever dg/domega != 0 (omega > 0), and it makes the step size a length in the box.

Predictor and corrector: a second-order predictor ``y + h t + h^2/2 k`` (t the tangent, the cross
product of the two rows of the real Jacobian of (Re g, Im g); k its change per unit length over the
last step), then Newton on (Re g, Im g, arclength). A point is accepted when |lambda - i omega|,
estimated as |g|/|dg/domega|, is below ``G_TOL max(omega, 1)`` (1e-11 relative) after a Newton step;
Newton is batched over all branches (compiled, one lane after the other, when both axes set model
columns directly -- speed, load, C_sh, pressures, ...; numpy-batched otherwise, e.g. for L1, which
changes K_phi and K_theta through Eqs. 19-20).

Step-size control: a step is accepted when Newton converges in at most 6 iterations, the new point
lies within 2.5 steps of the old, the tangent turned by less than ``max_angle`` and omega changed by
less than 10 %; else the step is halved. Steps grow by 1.5 after easy steps, up to
``max_step cos(max_angle)``, so that the chord between consecutive points -- the resolution of the
curves -- stays below ``max_step`` (box units). A branch ends when it reaches the box boundary (its end
point is solved *on* the boundary, with the arclength equation replaced by ``s_k = 0`` or ``1``) or when
the two branches grown from a seed meet (the curve is closed: their tips approach each other, are
slowed down so as not to pass, and join when less than ``max_step`` apart).

Seeding: a ``scan x scan`` grid of the box; every grid edge where the real part of a pair (matched
between the two nodes by minimal distance) changes sign gives a Hopf point (corrected on the edge);
pairs whose real part has a discrete local extremum near zero are refined by a local optimisation, so
that closed curves smaller than a grid cell are found too. Continuation proceeds from uncovered seeds
until every seed lies on a computed curve.

References
----------
Kuznetsov, Y. A. (2004). Elements of Applied Bifurcation Theory, 3rd ed., Springer (Sec. 10.2.2,
Hopf continuation; Sec. 8.6, double Hopf).
Govaerts, W. (2000). Numerical Methods for Bifurcations of Dynamical Equilibria, SIAM.
Dhooge, A., Govaerts, W., Kuznetsov, Y. A. (2003). MATCONT, ACM TOMS 29(2):141-164.
"""

from __future__ import annotations

import itertools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit
from scipy import optimize

from calibration.errors import ConditionError, GearFileError
from calibration.gear import Gear
from calibration.model import IDX, ModelParameters, check_finite, jacobian, jacobian_point, model_parameters
from calibration.parameters import (
    PLANE_CONDITIONS,
    ParameterError,
    canonical_parameter,
    condition_kwargs,
    parameter_unit,
)
from calibration.parameters import model_kwargs as _model_kwargs
from calibration.stability import LABELS, LATERAL, TORSIONAL

__all__ = [
    "Crossing", "DoubleHopf", "GridHopfPoints", "HopfCurve", "HopfDiagram", "HopfError",
    "ParameterPlane", "canonical_parameter", "condition_kwargs", "critical_speeds", "critical_values", "hopf_curves",
    "hopf_points_grid", "parameter_unit", "track_pairs",
]

_ITH, _IPH = IDX["I_theta"], IDX["I_phi"]
_FD_STEP = 1e-6          # central-difference step of dA/ds, box units
#: Hopf-condition tolerance of every computed point: |lambda - i omega| < G_TOL max(omega, 1) [1/s],
#: with |lambda - i omega| estimated as |g|/|dg/domega| from the bordered system (:func:`_eig_distance`).
G_TOL = 1e-11
#: Use the compiled corrector where the plane allows it (tests switch it off to compare both paths).
_COMPILED_CORRECTOR = True
_EYE6 = np.eye(6)


#: A bad request to the Hopf analysis (unknown parameter, empty box, ...).
HopfError = ParameterError


# ---------------------------------------------------------------------------------------------
# Parameter plane: scaled coordinates -> parameter rows


class ParameterPlane:
    """Two (or one) parameters of the model over a box, everything else fixed.

    Scaled coordinates ``s = (p - lo)/(hi - lo)`` in [0, 1] per axis. Rows of the parameter matrix
    are built by :func:`calibration.model.model_parameters`; when a parameter sets exactly one model
    column (speed -> V, load -> F_z, C_sh, p_L, ...), which is checked numerically, rows are built by
    copying a base row and setting that column (no re-validation per corrector step).

    Parameters
    ----------
    gear : Gear
        The gear.
    axes : sequence of (name, lo, hi)
        Parameter names (see :func:`canonical_parameter`) and box bounds [SI units].
    variant : str, optional
        Model variant; default the gear's.
    conditions : mapping, optional
        Fixed conditions and overrides: ``speed``, ``load``, ``strut_outer_length``, ``pressure`` or any
        gear-file key/switch [SI units].

    Attributes
    ----------
    names : tuple[str, ...]
        Canonical parameter names.
    lo, hi : numpy.ndarray
        Box bounds [SI units].
    n_rows : int
        Number of parameter rows evaluated so far (Jacobians and eigenvalue problems), for benchmarks.
    """

    def __init__(self, gear: Gear, axes: Sequence[tuple[str, float, float]], variant: str | None = None,
                 conditions: Mapping[str, Any] | None = None) -> None:
        self.gear = gear
        self.variant = variant or gear.variant
        self.names = tuple(canonical_parameter(a[0]) for a in axes)
        if len(set(self.names)) != len(self.names):
            raise HopfError(f"the parameters must differ, got {', '.join(self.names)}")
        self.lo = np.array([float(a[1]) for a in axes])
        self.hi = np.array([float(a[2]) for a in axes])
        for name, lo, hi in zip(self.names, self.lo, self.hi, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise HopfError(f"{name}: expected a range lo:hi with lo < hi, got {lo:g}:{hi:g}")
        fixed: dict[str, Any] = {}
        for key, value in (conditions or {}).items():
            if value is None:
                continue
            canon = canonical_parameter(key)
            if canon in self.names:
                raise HopfError(f"{key} is a plane parameter; it cannot also be fixed")
            fixed.update(_model_kwargs(canon, value) if canon not in PLANE_CONDITIONS else {canon: value})
        if "pressure" in self.names and ({"p_L", "p_R"} & set(fixed)):
            raise HopfError("pressure sets p_L and p_R; do not fix them as well")
        self.fixed = fixed
        self.n_rows = 0
        # validate the box: every corner and the centre (ranges are intervals, the model checks are bounds), and
        # the model's evaluation there (a ConditionError naming the condition where it is not finite)
        # and, in the same model evaluation, the probes of _detect_direct
        n = len(self.names)
        corners = np.array([*itertools.product(*[(0.0, 1.0)] * n), [0.5] * n])
        probes = self._probes()
        built = self._build_slow(np.concatenate([corners, *probes]))
        rows = built[:len(corners)]
        check_finite(rows, jacobian(ModelParameters(rows, (rows.shape[0],), self.variant, gear.name)))
        self._direct = self._detect_direct(rows[-1], np.split(built[len(corners):], n))

    # physical <-> scaled
    def to_physical(self, s: np.ndarray) -> np.ndarray:
        """Scaled coordinates ``s`` (..., n) [-] -> parameter values [SI units]."""
        return self.lo + np.asarray(s) * (self.hi - self.lo)

    def to_scaled(self, p: np.ndarray) -> np.ndarray:
        """Parameter values ``p`` (..., n) [SI units] -> scaled coordinates [-]."""
        return (np.asarray(p) - self.lo) / (self.hi - self.lo)

    def _kwargs(self, p: np.ndarray) -> dict[str, Any]:
        kw = dict(self.fixed)
        for j, name in enumerate(self.names):
            kw.update(_model_kwargs(name, p[:, j]))
        return kw

    def _build_slow(self, s: np.ndarray) -> np.ndarray:
        p = self.to_physical(np.atleast_2d(s))
        return model_parameters(self.gear, variant=self.variant, **self._kwargs(p)).values

    def _probes(self) -> list[np.ndarray]:
        """Per axis j, two scaled points (0.2 and 0.9 along j, the centre along the others) [-]."""
        mid = np.full((1, len(self.names)), 0.5)
        out = []
        for j in range(len(self.names)):
            probe = np.repeat(mid, 2, axis=0)
            probe[:, j] = (0.2, 0.9)
            out.append(probe)
        return out

    def _detect_direct(self, base: np.ndarray, probe_rows: list[np.ndarray]) -> list[list[int]] | None:
        """The model columns each axis sets directly (its value and nothing else), or None when an axis also
        moves derived columns; ``base`` is the row at the box centre and ``probe_rows`` the rows at
        :meth:`_probes`."""
        cols: list[list[int]] = []
        for j, probe in enumerate(self._probes()):
            rows = probe_rows[j]
            changed = np.flatnonzero(np.any(rows != base, axis=0))
            values = self.to_physical(probe)[:, j]
            if len(changed) == 0 or not all(np.array_equal(rows[:, c], values) for c in changed):
                return None
            cols.append([int(c) for c in changed])
        self._base = base
        return cols

    def rows(self, s: np.ndarray, count: bool = True) -> np.ndarray:
        """Parameter matrix ``(n, NP)`` at scaled points ``s`` of shape (n, len(names)) [-].

        ``count`` adds the rows to :attr:`n_rows`.
        """
        s = np.atleast_2d(np.asarray(s, dtype=float))
        if count:
            self.n_rows += s.shape[0]
        if self._direct is None:
            return self._build_slow(s)
        p = self.to_physical(s)
        values = np.repeat(self._base[None, :], s.shape[0], axis=0)
        for j, cols in enumerate(self._direct):
            for c in cols:
                values[:, c] = p[:, j]
        return values

    @property
    def direct_columns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(base row, column indices (n_axes, 2), number of columns per axis) when every axis sets model
        columns directly (the compiled corrector's fast path), else None."""
        if self._direct is None:
            return None
        cols = np.full((len(self._direct), 2), -1, dtype=np.int64)
        for j, c in enumerate(self._direct):
            cols[j, :len(c)] = c
        return self._base, cols, np.array([len(c) for c in self._direct], dtype=np.int64)

    def params(self, s: np.ndarray) -> ModelParameters:
        """:class:`ModelParameters` at scaled points ``s`` (n, len(names)) [-]."""
        values = self.rows(s)
        return ModelParameters(values, (values.shape[0],), self.variant, self.gear.name)

    def jacobians(self, s: np.ndarray) -> np.ndarray:
        """Analytic Jacobians (n, 6, 6) [1/s] at straight rolling at scaled points ``s`` [-]; a
        :class:`ConditionError` names a point where one is not finite."""
        params = self.params(s)
        J = jacobian(params)
        check_finite(params.values, J)
        return J

    def pairs(self, s: np.ndarray) -> np.ndarray:
        """Oscillatory eigenvalues [1/s] (Im > 0 members, by frequency, NaN-padded) (n, 3) at scaled points
        ``s`` [-]."""
        return _pairs_of(np.linalg.eigvals(self.jacobians(s)))


def _pairs_of(eig: np.ndarray) -> np.ndarray:
    """(n, 6) eigenvalues -> (n, 3) Im > 0 members sorted by frequency, NaN-padded."""
    eig = np.asarray(eig)
    im = eig.imag
    pos = im > 1e-9 * (np.abs(eig) + 1e-300)
    key = np.where(pos, im, np.inf)
    order = np.argsort(key, axis=-1)[..., :3]
    out = np.take_along_axis(eig, order, axis=-1).astype(complex)
    ok = np.take_along_axis(pos, order, axis=-1)
    out[~ok] = np.nan
    return out


def _torsional_fraction(v: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Torsional kinetic-energy fraction |v_theta|^2 I_theta / (... + |v_phi|^2 I_phi) (MODEL.md section 7)."""
    et = np.abs(v[..., 0]) ** 2 * rows[..., _ITH]
    ep = np.abs(v[..., 2]) ** 2 * rows[..., _IPH]
    return et / (et + ep)


# ---------------------------------------------------------------------------------------------
# One-parameter sweeps: tracked pairs and their crossings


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


# ---------------------------------------------------------------------------------------------
# Hopf defining system, batched over lanes


@dataclass
class _Eval:
    """The bordered Hopf system at K points (lanes)."""

    g: np.ndarray          # (K,) complex
    dg: np.ndarray         # (K, 3) complex: d/ds1, d/ds2, d/domega
    v: np.ndarray          # (K, 6) right null vector (approx.)
    w: np.ndarray          # (K, 6) left null vector (approx.)
    rows: np.ndarray       # (K, NP) parameter rows


@njit(cache=True)
def _solve_small(M: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Solve M x = r for a small dense complex matrix by Gaussian elimination with partial pivoting."""
    n = M.shape[0]
    a = M.copy()
    x = r.copy()
    for col in range(n):
        piv = col
        best = abs(a[col, col])
        for i in range(col + 1, n):
            if abs(a[i, col]) > best:
                best = abs(a[i, col])
                piv = i
        if piv != col:
            for j in range(n):
                tmp = a[col, j]
                a[col, j] = a[piv, j]
                a[piv, j] = tmp
            tmp = x[col]
            x[col] = x[piv]
            x[piv] = tmp
        d = a[col, col]
        for i in range(col + 1, n):
            f = a[i, col] / d
            if f != 0:
                for j in range(col, n):
                    a[i, j] -= f * a[col, j]
                x[i] -= f * x[col]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for j in range(i + 1, n):
            acc -= a[i, j] * x[j]
        x[i] = acc / a[i, i]
    return x


@njit(cache=True)
def _bordered_solve(A: np.ndarray, omega: float, b: np.ndarray, c: np.ndarray, Bd: np.ndarray, BdH: np.ndarray,
                    rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve the bordered Hopf system [[A - i omega I, b], [c^H, 0]] x = e_7 and its adjoint (workspaces Bd, BdH)."""
    for i in range(6):
        for j in range(6):
            Bd[i, j] = A[i, j]
        Bd[i, i] -= 1j * omega
        Bd[i, 6] = b[i]
        Bd[6, i] = np.conj(c[i])
    Bd[6, 6] = 0.0
    for i in range(7):
        for j in range(7):
            BdH[i, j] = np.conj(Bd[j, i])
    return _solve_small(Bd, rhs), _solve_small(BdH, rhs)


@njit(cache=True)
def _bordered_kernel(A_all: np.ndarray, omega: np.ndarray, b: np.ndarray, c: np.ndarray,
                     h: float):  # noqa: ANN202
    """Bordered Hopf system for K lanes; A_all (5K, 6, 6) = A at s, s +/- h e1, s +/- h e2 (blocks of K)."""
    K = omega.shape[0]
    g = np.empty(K, dtype=np.complex128)
    dg = np.empty((K, 3), dtype=np.complex128)
    V = np.empty((K, 6), dtype=np.complex128)
    W = np.empty((K, 6), dtype=np.complex128)
    Bd = np.zeros((7, 7), dtype=np.complex128)
    BdH = np.zeros((7, 7), dtype=np.complex128)
    rhs = np.zeros(7, dtype=np.complex128)
    rhs[6] = 1.0
    for k in range(K):
        x, xh = _bordered_solve(A_all[k], omega[k], b[k], c[k], Bd, BdH, rhs)
        g[k] = x[6]
        wv = 0.0 + 0.0j
        for i in range(6):
            V[k, i] = x[i]
            W[k, i] = xh[i]
            wv += np.conj(xh[i]) * x[i]
        for m in range(2):
            acc = 0.0 + 0.0j
            p = A_all[(1 + 2 * m) * K + k]
            q = A_all[(2 + 2 * m) * K + k]
            for i in range(6):
                row = 0.0 + 0.0j
                for j in range(6):
                    row += (p[i, j] - q[i, j]) * x[j]
                acc += np.conj(xh[i]) * row
            dg[k, m] = -acc / (2.0 * h)
        dg[k, 2] = 1j * wv
    return g, dg, V, W


@njit(cache=True)
def _newton_direct_kernel(base: np.ndarray, cols: np.ndarray, ncols: np.ndarray, plo: np.ndarray,
                          pspan: np.ndarray, Y0: np.ndarray, N: np.ndarray, C: np.ndarray, B: np.ndarray,
                          Cv: np.ndarray, max_iter: int, tol: float, gtol: float, clip_lo: float, clip_hi: float,
                          h: float):  # noqa: ANN202
    """Compiled :func:`_newton` for planes whose axes set model columns directly (speed, load, C_sh, ...).

    Same iteration, same convergence test and outputs as the batched Python path, one lane after the
    other, with :func:`calibration.model.jacobian_point` for the five Jacobians of each evaluation.
    """
    K = Y0.shape[0]
    Y = Y0.copy()
    conv = np.zeros(K, dtype=np.bool_)
    iters = np.zeros(K, dtype=np.int64)
    G = np.empty(K, dtype=np.complex128)
    DG = np.empty((K, 3), dtype=np.complex128)
    V = np.empty((K, 6), dtype=np.complex128)
    W = np.empty((K, 6), dtype=np.complex128)
    row = np.empty(base.shape[0])
    A5 = np.empty((5, 6, 6))
    Bd = np.zeros((7, 7), dtype=np.complex128)
    BdH = np.zeros((7, 7), dtype=np.complex128)
    rhs = np.zeros(7, dtype=np.complex128)
    rhs[6] = 1.0
    J = np.empty((3, 3))
    F = np.empty(3)
    n_eval = 0
    for k in range(K):
        y = Y[k].copy()
        last = np.inf
        for it in range(max_iter + 1):
            for m in range(5):
                s0 = y[0] + (h if m == 1 else (-h if m == 2 else 0.0))
                s1 = y[1] + (h if m == 3 else (-h if m == 4 else 0.0))
                row[:] = base
                for a in range(2):
                    val = plo[a] + (s0 if a == 0 else s1) * pspan[a]
                    for q in range(ncols[a]):
                        row[cols[a, q]] = val
                jacobian_point(row, A5[m])
            n_eval += 1
            x, xh = _bordered_solve(A5[0], y[2], B[k], Cv[k], Bd, BdH, rhs)
            g = x[6]
            wv = 0.0 + 0.0j
            for i in range(6):
                V[k, i] = x[i]
                W[k, i] = xh[i]
                wv += np.conj(xh[i]) * x[i]
            G[k] = g
            for mm in range(2):
                acc = 0.0 + 0.0j
                for i in range(6):
                    r_ = 0.0 + 0.0j
                    for j in range(6):
                        r_ += (A5[1 + 2 * mm, i, j] - A5[2 + 2 * mm, i, j]) * x[j]
                    acc += np.conj(xh[i]) * r_
                DG[k, mm] = -acc / (2.0 * h)
            DG[k, 2] = 1j * wv
            scale = max(abs(y[2]), 1.0)
            dist = abs(g) / max(abs(DG[k, 2]), 1e-300)
            if last < tol and dist < gtol * scale:
                conv[k] = True
                break
            if it == max_iter:
                break
            for j in range(3):
                J[0, j] = DG[k, j].real
                J[1, j] = DG[k, j].imag
                J[2, j] = N[k, j]
            F[0] = -g.real
            F[1] = -g.imag
            F[2] = -(N[k, 0] * y[0] + N[k, 1] * y[1] + N[k, 2] * y[2] - C[k])
            dy = _solve_small(J, F)
            if not (np.isfinite(dy[0]) and np.isfinite(dy[1]) and np.isfinite(dy[2])):
                break
            for j in range(3):
                y[j] += dy[j]
            for j in range(2):
                y[j] = min(max(y[j], clip_lo), clip_hi)
            last = max(abs(dy[0]), abs(dy[1])) + abs(dy[2]) / scale
            iters[k] += 1
        Y[k] = y
    return Y, conv, G, DG, V, W, iters, n_eval


def _hopf_eval(plane: ParameterPlane, y: np.ndarray, b: np.ndarray, c: np.ndarray) -> _Eval:
    """Evaluate g, its derivatives and the null vectors at y = (s1, s2, omega) (K, 3)."""
    K = y.shape[0]
    h = _FD_STEP
    S = np.empty((5 * K, 2))
    S.reshape(5, K, 2)[:] = y[None, :, :2]
    S[K:2 * K, 0] += h
    S[2 * K:3 * K, 0] -= h
    S[3 * K:4 * K, 1] += h
    S[4 * K:, 1] -= h
    values = plane.rows(S)
    A_all = jacobian(ModelParameters(values, (5 * K,), plane.variant, plane.gear.name))
    g, dg, v, w = _bordered_kernel(A_all, np.ascontiguousarray(y[:, 2]), np.ascontiguousarray(b),
                                   np.ascontiguousarray(c), h)
    return _Eval(g, dg, v, w, values[:K])


def _newton(plane: ParameterPlane, y0: np.ndarray, n: np.ndarray, cval: np.ndarray, b: np.ndarray,
            c: np.ndarray, max_iter: int = 6, tol: float = 1e-3, gtol: float = G_TOL,
            lo: float = -0.05, hi: float = 1.05) -> tuple[np.ndarray, np.ndarray, _Eval, np.ndarray]:
    """Newton on Re g = Im g = 0, n . y = cval, for K lanes at once.

    A lane has converged at an iterate when the step that produced it was below ``tol`` (so that,
    Newton being quadratic, the iterate is exact to ~tol^2) and |g| < gtol max(omega, 1) there; the
    evaluation at the converged point (derivatives, null vectors) is returned for the tangent.
    Returns (y, converged, evaluation at y, iterations). Iterates are clipped to [lo, hi] in the
    plane (the evaluation box around the requested box).
    """
    direct = plane.direct_columns if len(plane.names) == 2 and _COMPILED_CORRECTOR else None
    if direct is not None:
        base, cols, ncols = direct
        Y, conv, G, DG, V, W, iters, n_eval = _newton_direct_kernel(
            base, cols, ncols, plane.lo, plane.hi - plane.lo, np.ascontiguousarray(y0, dtype=float),
            np.ascontiguousarray(n, dtype=float), np.ascontiguousarray(cval, dtype=float),
            np.ascontiguousarray(b, dtype=complex), np.ascontiguousarray(c, dtype=complex), max_iter, tol, gtol,
            lo, hi, _FD_STEP)
        plane.n_rows += 5 * int(n_eval)
        return Y, conv, _Eval(G, DG, V, W, plane.rows(Y[:, :2], count=False)), iters
    y = y0.copy()
    K = y.shape[0]
    done = np.zeros(K, dtype=bool)
    conv = np.zeros(K, dtype=bool)
    iters = np.zeros(K, dtype=int)
    last_step = np.full(K, np.inf)
    ev_final = None
    for it in range(max_iter + 1):
        ev = _hopf_eval(plane, y, b, c)
        if ev_final is None:
            ev_final = ev
        else:
            for name in ("g", "dg", "v", "w", "rows"):
                getattr(ev_final, name)[~done] = getattr(ev, name)[~done]
        scale = np.maximum(np.abs(y[:, 2]), 1.0)
        small = (last_step < tol) & (_eig_distance(ev) < gtol * scale)
        newly = ~done & small
        conv |= newly
        done |= newly
        if it == max_iter or np.all(done):
            break
        J = np.empty((K, 3, 3))
        J[:, 0] = ev.dg.real
        J[:, 1] = ev.dg.imag
        J[:, 2] = n
        F = np.stack([ev.g.real, ev.g.imag, np.einsum("kj,kj->k", n, y) - cval], axis=1)
        try:
            dy = np.linalg.solve(J, -F[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            dy = np.zeros_like(y)
            for k in range(K):
                try:
                    dy[k] = np.linalg.solve(J[k], -F[k])
                except np.linalg.LinAlgError:
                    dy[k] = np.nan
        bad = ~np.all(np.isfinite(dy), axis=1)
        done |= bad & ~done
        act = ~done
        y[act] += dy[act]
        y[act, :2] = np.clip(y[act, :2], lo, hi)
        step = np.max(np.abs(dy[:, :2]), axis=1) + np.abs(dy[:, 2]) / scale
        last_step = np.where(act, step, last_step)
        iters[act] += 1
    return y, conv, ev_final, iters


def _eig_distance(ev: _Eval) -> np.ndarray:
    """|lambda - i omega| estimated from the bordered system: |g| / |dg/domega| = |g| / |w^H v| [1/s].

    (For unit bordering vectors g ~ (lambda - i omega) w^H v, and w^H v can be small for the mixed
    units of the state, so |g| alone would understate the distance.)
    """
    return np.abs(ev.g) / np.maximum(np.abs(ev.dg[:, 2]), 1e-300)


def _tangent(ev: _Eval) -> np.ndarray:
    """Unit-plane tangents (K, 3) of the solution curve: cross product of the two real Jacobian rows."""
    a, b = ev.dg.real, ev.dg.imag
    t = np.empty_like(a)
    t[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    t[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    t[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    nrm = np.sqrt(t[:, 0] ** 2 + t[:, 1] ** 2)[:, None]
    return t / np.where(nrm > 0, nrm, 1.0)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.sqrt(np.sum(x.real ** 2 + x.imag ** 2, axis=-1, keepdims=True))


# ---------------------------------------------------------------------------------------------
# Two-parameter results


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
    sx = np.linspace(0.0, 1.0, nx)
    sy = np.linspace(0.0, 1.0, ny)
    SX, SY = np.meshgrid(sx, sy)
    pts = np.column_stack([SX.ravel(), SY.ravel()])
    P = plane.pairs(pts).reshape(ny, nx, 3)
    guesses = []
    cells = []
    normals = []
    cvals = []
    refs = []
    for axis in (1, 0):      # edges along x (axis 1 of the grid), then along y
        a = P[:, :-1] if axis == 1 else P[:-1, :]
        b = P[:, 1:] if axis == 1 else P[1:, :]
        A = a.reshape(-1, 3)
        B = b.reshape(-1, 3)
        dist = np.abs(A[:, :, None] - B[:, None, :])
        dist = np.where(np.isnan(dist), np.inf, dist)
        k = np.argmin(dist, axis=2)
        Bm = np.take_along_axis(B, k, axis=1)
        ra, rb = A.real, Bm.real
        hit = np.isfinite(ra) & np.isfinite(rb) & ((ra < 0) != (rb < 0))
        e_idx, j_idx = np.nonzero(hit)
        if axis == 1:
            iy, ix = np.unravel_index(e_idx, (ny, nx - 1))
            p0 = np.column_stack([sx[ix], sy[iy]])
            d = np.array([sx[1] - sx[0], 0.0])
            nrm = np.array([0.0, 1.0, 0.0])
        else:
            iy, ix = np.unravel_index(e_idx, (ny - 1, nx))
            p0 = np.column_stack([sx[ix], sy[iy]])
            d = np.array([0.0, sy[1] - sy[0]])
            nrm = np.array([1.0, 0.0, 0.0])
        if axis == 1:       # edge (iy, ix)-(iy, ix+1): cells (iy-1, ix) and (iy, ix)
            cell_a = np.where(iy >= 1, (iy - 1) * (nx - 1) + ix, -1)
            cell_b = np.where(iy <= ny - 2, iy * (nx - 1) + ix, -1)
        else:               # edge (iy, ix)-(iy+1, ix): cells (iy, ix-1) and (iy, ix)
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
    nbs = []
    for dy_, dx_ in ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1)):
        Nb = pad[1 + dy_:ny + 1 + dy_, 1 + dx_:nx + 1 + dx_]
        dist = np.abs(P[..., :, None] - Nb[..., None, :])
        dist = np.where(np.isnan(dist), np.inf, dist)
        k = np.argmin(dist, axis=-1)
        val = np.take_along_axis(Nb.real, k, axis=-1)
        nbs.append(np.where(np.isfinite(np.min(dist, axis=-1)), val, np.nan))
    NB = np.stack(nbs)                                  # (8, ny, nx, 3)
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
                **conditions: Any) -> HopfDiagram:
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


# ---------------------------------------------------------------------------------------------
# Dense-grid reference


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
    sx = np.linspace(0.0, 1.0, nx)
    sy = np.linspace(0.0, 1.0, ny)
    SX, SY = np.meshgrid(sx, sy)
    P = plane.pairs(np.column_stack([SX.ravel(), SY.ravel()])).reshape(ny, nx, 3)
    a_list, b_list, la_list = [], [], []
    for axis in (1, 0):
        a = P[:, :-1] if axis == 1 else P[:-1, :]
        b = P[:, 1:] if axis == 1 else P[1:, :]
        A = a.reshape(-1, 3)
        B = b.reshape(-1, 3)
        dist = np.abs(A[:, :, None] - B[:, None, :])
        dist = np.where(np.isnan(dist), np.inf, dist)
        k = np.argmin(dist, axis=2)
        Bm = np.take_along_axis(B, k, axis=1)
        hit = np.isfinite(A.real) & np.isfinite(Bm.real) & ((A.real < 0) != (Bm.real < 0))
        e_idx, j_idx = np.nonzero(hit)
        if axis == 1:
            iy, ix = np.unravel_index(e_idx, (ny, nx - 1))
            p0 = np.column_stack([sx[ix], sy[iy]])
            p1 = np.column_stack([sx[ix + 1], sy[iy]])
        else:
            iy, ix = np.unravel_index(e_idx, (ny - 1, nx))
            p0 = np.column_stack([sx[ix], sy[iy]])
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

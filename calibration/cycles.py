"""Periodic orbits past the shimmy boundary: limit-cycle branches, their stability, folds and hysteresis.

Method (as AUTO-07p and MatCont)
--------------------------------
A periodic orbit of dx/dt = f(x, p) with period T is written in scaled time tau = t/T in [0, 1],
u'(tau) = T f(u, p), u(0) = u(1). **Orthogonal collocation**: the mesh 0 = tau_0 < ... < tau_N = 1 (N equal
intervals) carries on each interval a polynomial of degree m (m = 4) through m + 1 equally spaced nodes
(neighbouring intervals share their end node, the last node is the first: periodicity); the ODE is imposed
at the m Gauss-Legendre points of every interval. Unknowns: the N m n node values, T and p. Two scalar
equations close the system:

* the integral phase condition int_0^1 <u(tau), u_ref'(tau)> dtau = 0 (u_ref the previous orbit), which
  removes the time shift [Doedel, Keller and Kernevez 1991];
* the pseudo-arclength condition <y - y_k, t_k>_W = h (y the unknowns, t_k the unit tangent at the
  previous point, W a diagonal weight that makes the state, the period and the parameter comparable).

Newton's method solves the bordered system with scipy's sparse LU (the collocation Jacobian is block
sparse; its blocks come from the analytic or finite-difference Jacobian of f at all N m collocation points
at once). Gauss collocation is superconvergent at the mesh points, O(N^-2m) [de Boor and Swartz 1973], so
N = 60, m = 4 give orbits to ~1e-10 relative.

Stability. **Floquet multipliers** are the eigenvalues of the monodromy matrix, obtained by condensation
of the collocation system [Fairgrieve and Jepson 1991; AUTO's method]: with the periodicity removed
(u(1) a separate unknown), the linearised collocation equations map a perturbation of u(0) to one of u(1),
du(1) = M du(0), M = -(J_rest^-1 J_0)[last block]. One multiplier is 1 (the flow direction) and is dropped;
the orbit is stable when every other multiplier lies inside the unit circle.

Start at a Hopf point (critical value p_c, eigenvalue i omega, eigenvector q normalised <q, q> = 1,
first Lyapunov coefficient l1 of :mod:`calibration.lyapunov`, slope Re lambda'(p_c)). Near it the orbit
is [Kuznetsov 2004, Sec. 3.5]

    x(t) ~ x_eq + 2 Re(q w e^{i omega t}),    |w|^2 = -Re lambda' (p - p_c) / (omega l1),

so the cycle exists on the side where Re lambda' (p - p_c) / l1 < 0, and the amplitude of component j is
2 |q_j| |w|. (With time rescaled by omega, as in Kuznetsov's normal form, this is
sqrt(-beta/l1), beta = Re lambda' (p - p_c)/omega.) The first orbit is corrected from that predictor.

Continuation: tangent predictor, Newton corrector, step control (the step grows by 1.3 after a Newton
solve in <= 3 iterations, and is halved after a failure, or when the tangent turns by more than
``max_angle``). **Folds** (the parameter component of the tangent changes sign; a multiplier passes
through +1) are refined to 1e-9 of the tangent's parameter component by a secant on the step length.
**Period doubling** (a real multiplier through -1) and **torus** (Neimark-Sacker: a complex pair through
the unit circle) points are reported between the two points where the count changes, interpolated on
|mu| - 1, and not continued.

For a subcritical Hopf point (l1 > 0) the unstable cycle born there lies on the side where the equilibrium
is stable, grows away from p_c and folds at p_fold into a stable large cycle. Between p_c and p_fold (the
**hysteresis interval**) straight rolling and large shimmy coexist: shimmy once started survives across p_c
up to p_fold, the **hysteresis speed** (below p_c for a Hopf point destabilising with speed, above it for
one stabilising with speed).

How far the first-Lyapunov law holds (measured on both gears)
--------------------------------------------------------------
The law's amplitude error is O(eps), eps = |V - V_c|/V_c: e(eps) = c1 eps + O(eps^2), c1 the next order of the
normal form (the quintic term l2, the parameter dependence of Re lambda, omega, l1 and q, the centre-manifold
terms). It reaches 2 % at eps* ~ 0.02/|c1|, which is 1 % or more only where |c1| < 2. Where a fold of cycles lies
at eps_f the Bautin normal form rho' = rho (beta + l1 rho^2 + l2 rho^4), l2 = l1^2/(4 beta_f), gives c1 = 1/(8 eps_f)
and eps* = :data:`BAUTIN_LIMIT` eps_f = 0.149 eps_f. At every Hopf point of the paper gear (160 kN; 400 kN; L1 1.545
m, 200 kN) and of the bench gear (150 N, 250 N), from orbits at eps = 1e-5 and 2e-5 (theta, phi):

=================  ===========  =============  =============  ==========  =========================
Hopf point [m/s]   l1           c1             error at 1 %   eps*        why
=================  ===========  =============  =============  ==========  =========================
paper 6.586 tors   -1.66e-5     -3.9, -4.4     -3.6, -4.0 %   0.47 %      large orbit (0.10 rad)
paper 24.39 lat    -4.63e-4     -0.67, -0.65   -0.66 %        > 1 %       holds
paper 91.32 lat    +6.45e-6     -21, -24       -16, -19 %     0.087 %     next order, not the fold
400 kN 0.585 tors  -1.88e-4     -3.1, -3.3     -2.7, -2.9 %   0.67 %      next order
400 kN 5.265 tors  +5.67e-7     +5350          no orbit       3.5e-6      fold at eps_f = 2.3e-5
400 kN 43.53 lat   -8.25e-7     +37            no orbit       0.050 %     fold at eps_f = 0.30 %
200 kN 142.19 lat  +3.30e-5     +6.3, -28      no orbit       0.075 %     double Hopf, fold 0.34 %
200 kN 142.65 lat  -2.48e-4     +3.1, +7.2     +3.3, +7.7 %   0.27 %      double Hopf
bench 150 N 1.327  -4.22e-4     -0.67, -1.64   -0.67, -1.62 % > 1 %       holds
bench 150 N 14.55  -1.43e-3     +0.23, -0.50   +0.23, -0.49 % > 1 %       holds
bench 250 N 0.898  -1.61e-4     -0.11, -1.88   -0.12, -1.87 % > 1 %       holds
bench 250 N 27.52  -7.87e-4     +0.23, -0.61   +0.23, -0.61 % > 1 %       holds
=================  ===========  =============  =============  ==========  =========================

("no orbit": the small cycle folds before 1 %.) None of it is a defect of the computation: extrapolated to eps = 0
(2 e(eps) - e(2 eps)) the error vanishes, to <= 2e-7 where |c1| < 25 and <= 2e-6 at 43.53 and 142.19 m/s (the
O(eps^2) remainder), so Re lambda'/l1 is right to ~4e-7 (the amplitude goes as its square root); l1 of
:mod:`calibration.lyapunov` agrees with a fit of A^2 against V - V_c at 0.01-0.1 % past V_c within that fit's own
O(eps) bias (1e-6 to 7e-5 where |c1| < 5), the crossing's slope with a finite difference of the eigenvalue to 2e-7,
and 60 and 120 collocation intervals give the same amplitudes to 1e-9 at 1 % past V_c (or at eps*). The fold
explains c1 where l1 is small (5.265 and 43.53 m/s: 8 c1 eps_f = 1.00 and 0.88). At 91.32 m/s the fold at 2.7 %
would make the amplitude *larger* than the law (+1/(8 eps_f) = +4.6), yet it is 16-19 % smaller: the large
next-order term goes with the other shimmy pair, unstable and 6 % away in frequency (|i omega - lambda_2|/omega =
0.058), whose share of the orbit's first harmonic of theta grows from 0.6 % at 0.1 % to 6.8 % at 1 %; at 142.19 and
142.65 m/s the two lateral pairs cross the axis 0.32 % apart (a double Hopf point nearby). The tests assert the
limit (``tests/calibration/test_cycles_limits.py``): e/eps bounded as eps -> 0, the error at 0.9 eps* below 2 % and
above 1.2 % (eps* is the limit, not a loose bound), within 2 % at 1 % where |c1| < 2.

Hysteresis speed. The hysteresis speed of a subcritical Hopf point is the lowest speed (for one stabilising with
speed: the highest) at which a *stable* cycle of its branch exists: a fold where a stable part of the branch turns
back towards V_c, normally the first fold, where the unstable small cycle becomes the large stable one. When the
cycle past the fold is unstable (another mode of straight rolling unstable there, as for the paper gear at 400 kN)
and no later fold bounds a stable part, there is none (:attr:`CycleBranch.hysteresis_speed` None, with
:attr:`CycleBranch.hysteresis_reason`).

References
----------
Doedel, E., Keller, H. B., Kernevez, J. P. (1991). Numerical analysis and control of bifurcation problems
(II): bifurcation in infinite dimensions. Int. J. Bifurcation and Chaos 1(4):745-772.
Fairgrieve, T. F., Jepson, A. D. (1991). O.K. Floquet multipliers. SIAM J. Numer. Anal. 28(5):1446-1462.
Kuznetsov, Y. A. (2004). Elements of Applied Bifurcation Theory, 3rd ed., Springer, Sec. 3.5, 10.3.
de Boor, C., Swartz, B. (1973). Collocation at Gaussian points. SIAM J. Numer. Anal. 10(4):582-606.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np
import scipy.sparse as sp
import scipy.sparse.linalg as spla
from numba import njit

from calibration.errors import ConditionError, ShimmyError
from calibration.gear import Gear
from calibration.model import IDX, STATE, jacobian_point, model_parameters, rhs_point

__all__ = [
    "BAUTIN_LIMIT", "BranchPoint", "CycleBranch", "CycleError", "CycleEvent", "HopfStart", "LimitCycleDiagram",
    "ModelSystem", "NoHopfPointError", "OdeSystem", "SingularJacobianError", "amplitude_band", "continue_cycles",
    "branch_band", "diagram_band",
    "Orbit", "hopf_start", "limit_cycle_at", "limit_cycles", "model_outputs", "orbit_at", "orbit_summary",
    "solve_cycle",
]


class CycleError(ShimmyError):
    """A limit-cycle computation that cannot proceed (bad settings or a failed start)."""

    code = "invalid_input"


class NoHopfPointError(CycleError):
    """No Hopf point (shimmy onset) in the requested parameter range: no limit-cycle branch starts there."""

    code = "no_hopf_point"


class SingularJacobianError(CycleError):
    """The collocation Jacobian is singular at the start of a branch (degenerate Hopf point, l1 = 0, or a
    parameter the model does not depend on)."""

    code = "singular_jacobian"


# ---------------------------------------------------------------------------------------------
# Systems: a vectorised right-hand side f(X, p) over many states at one parameter value


class OdeSystem:
    """dx/dt = f(x, p), vectorised over states; subclass or give the callables.

    Parameters
    ----------
    f : callable
        ``f(X, p) -> F``, X (M, n) states, p a float, F (M, n) [state units per s].
    n : int
        State dimension.
    jac : callable, optional
        ``jac(X, p) -> (M, n, n)`` [1/s]; default central differences with steps ``1e-6 scales``.
    dfdp : callable, optional
        ``dfdp(X, p) -> (M, n)``; default a central difference with step ``1e-6 max(|p|, 1)``.
    scales : array_like, optional
        State scales [state units]: finite-difference steps and the arclength weights; default 1.
    x_eq : array_like, optional
        The equilibrium the Hopf points are on (same for every p); default 0.
    names : sequence of str, optional
        State names.
    """

    def __init__(self, f: Callable[[np.ndarray, float], np.ndarray], n: int, *,
                 jac: Callable[[np.ndarray, float], np.ndarray] | None = None,
                 dfdp: Callable[[np.ndarray, float], np.ndarray] | None = None,
                 scales: Any = None, x_eq: Any = None, names: Sequence[str] | None = None) -> None:
        self._f = f
        self.n = int(n)
        self._jac = jac
        self._dfdp = dfdp
        self.scales = (np.ones(self.n) if scales is None
                       else np.broadcast_to(np.asarray(scales, float), (self.n,)).copy())
        self.x_eq = np.zeros(self.n) if x_eq is None else np.asarray(x_eq, float).reshape(self.n)
        self.names = tuple(names) if names is not None else tuple(f"x{i}" for i in range(self.n))

    def f(self, X: np.ndarray, p: float) -> np.ndarray:
        """Right-hand side at states ``X`` (M, n) [state units] and parameter ``p`` [unit of p], (M, n)
        [state units per s]."""
        return self._f(X, p)

    def jac(self, X: np.ndarray, p: float) -> np.ndarray:
        """Jacobian df/dx at states ``X`` (M, n) [state units] and parameter ``p`` [unit of p], (M, n, n) [1/s]."""
        if self._jac is not None:
            return self._jac(X, p)
        M = X.shape[0]
        J = np.empty((M, self.n, self.n))
        for j in range(self.n):
            h = 1e-6 * self.scales[j]
            d = np.zeros(self.n)
            d[j] = h
            J[:, :, j] = (self.f(X + d, p) - self.f(X - d, p)) / (2 * h)
        return J

    def dfdp(self, X: np.ndarray, p: float) -> np.ndarray:
        """df/dp at states ``X`` (M, n) [state units] and parameter ``p`` [unit of p], (M, n)."""
        if self._dfdp is not None:
            return self._dfdp(X, p)
        h = 1e-6 * max(abs(p), 1.0)
        return (self.f(X, p + h) - self.f(X, p - h)) / (2 * h)


@njit(cache=True)
def _rhs_states(X: np.ndarray, q: np.ndarray) -> np.ndarray:
    out = np.empty_like(X)
    for k in range(X.shape[0]):
        rhs_point(X[k], q, out[k])
    return out


@njit(cache=True)
def _jac_states(X: np.ndarray, q: np.ndarray, steps: np.ndarray) -> np.ndarray:
    M, n = X.shape
    J = np.empty((M, n, n))
    fp = np.empty(n)
    fm = np.empty(n)
    x = np.empty(n)
    for k in range(M):
        for j in range(n):
            for i in range(n):
                x[i] = X[k, i]
            x[j] = X[k, j] + steps[j]
            rhs_point(x, q, fp)
            x[j] = X[k, j] - steps[j]
            rhs_point(x, q, fm)
            for i in range(n):
                J[k, i, j] = (fp[i] - fm[i]) / (2.0 * steps[j])
    return J


#: Parameters that set one column of the model's parameter row directly (no derived quantities).
_DIRECT = {"speed": "V", "load": "F_z", "C_theta": "C_theta"}
#: Parameter aliases accepted for continuation: name -> model_parameters keyword.
_PARAMETERS = {"speed": "speed", "V": "speed", "load": "load", "F_z": "load", "strut_outer_length":
               "strut_outer_length", "L1": "strut_outer_length", "c_theta": "C_theta", "C_theta": "C_theta"}
#: Units of the continuation parameters.
UNITS = {"speed": "m/s", "load": "N", "strut_outer_length": "m", "C_theta": "N m s/rad"}


class ModelSystem(OdeSystem):
    """The shimmy model of MODEL.md section 3 as an :class:`OdeSystem` in one parameter.

    Parameters
    ----------
    gear : Gear
        The gear.
    parameter : str
        ``speed`` (V [m/s]), ``load`` (F_z [N]), ``strut_outer_length`` (L1 [m]) or ``C_theta``
        (c_theta [N m s/rad]); aliases V, F_z, L1, c_theta.
    variant : str, optional
        Model variant.
    **conditions
        The fixed conditions and overrides (speed, load, strut_outer_length, gear keys) [SI].
    """

    def __init__(self, gear: Gear, parameter: str = "speed", variant: str | None = None, **conditions: Any) -> None:
        if parameter not in _PARAMETERS:
            raise CycleError(f"parameter {parameter!r}: expected one of speed, load, strut_outer_length, C_theta")
        self.gear = gear
        self.parameter = _PARAMETERS[parameter]
        if self.parameter in conditions:
            raise CycleError(f"{self.parameter} is the continuation parameter; give its range instead")
        self.variant = variant
        self.conditions = dict(conditions)
        base = model_parameters(gear, variant=variant, **conditions).values[0]
        self._base = base
        self._rows: dict[float, np.ndarray] = {}
        super().__init__(self._model_f, 6, scales=np.array([0.05, 1.0, 0.05, 1.0, 0.01, 0.01]), names=STATE)
        self._steps = 1e-6 * np.array([1.0, 1.0, 1.0, 1.0, 0.1, 0.1])

    def row(self, p: float) -> np.ndarray:
        """The model's parameter row (:data:`calibration.model.PARAMS`) at ``p`` [m/s, N, m or N m s/rad]."""
        p = float(p)
        r = self._rows.get(p)
        if r is None:
            col = _DIRECT.get(self.parameter)
            if col is not None:
                r = self._base.copy()
                r[IDX[col]] = p
            else:
                r = model_parameters(self.gear, variant=self.variant, **{self.parameter: p},
                                     **self.conditions).values[0].copy()
            if len(self._rows) > 64:
                self._rows.clear()
            self._rows[p] = r
        return r

    def _model_f(self, X: np.ndarray, p: float) -> np.ndarray:
        return _rhs_states(np.ascontiguousarray(X, dtype=float), self.row(p))

    def jac(self, X: np.ndarray, p: float) -> np.ndarray:
        """Central finite-difference Jacobian [1/s] of the nonlinear right-hand side at states ``X`` (M, 6)
        [rad, rad/s, rad, rad/s, m, m] and parameter ``p`` [unit of the parameter]."""
        return _jac_states(np.ascontiguousarray(X, dtype=float), self.row(p), self._steps)

    def dfdp(self, X: np.ndarray, p: float) -> np.ndarray:
        """df/dp at states ``X`` (M, 6) [rad, rad/s, m] and parameter ``p`` by a central difference (step 1e-6 of
        |p|) [state units per s per unit of p]."""
        h = 1e-6 * max(abs(p), 1e-3)
        return (self.f(X, p + h) - self.f(X, p - h)) / (2 * h)

    def linear(self, p: float) -> np.ndarray:
        """Analytic Jacobian [1/s] at straight rolling (MODEL.md section 7) at parameter ``p`` [unit of p]."""
        A = np.empty((6, 6))
        jacobian_point(self.row(p), A)
        return A


# ---------------------------------------------------------------------------------------------
# Collocation discretisation


def _lagrange(nodes: np.ndarray, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Values and derivatives of the Lagrange basis of ``nodes`` at points ``x``: (len(x), len(nodes)) each."""
    k = len(nodes)
    L = np.ones((len(x), k))
    D = np.zeros((len(x), k))
    for i in range(k):
        others = [j for j in range(k) if j != i]
        den = np.prod([nodes[i] - nodes[j] for j in others])
        for j in others:
            L[:, i] *= (x - nodes[j])
        for j in others:
            term = np.ones(len(x))
            for m in others:
                if m != j:
                    term *= (x - nodes[m])
            D[:, i] += term
        L[:, i] /= den
        D[:, i] /= den
    return L, D


class _Mesh:
    """Uniform mesh of N intervals, degree m: Lagrange matrices at the Gauss points and the index tables."""

    def __init__(self, n: int, intervals: int, degree: int) -> None:
        self.n, self.N, self.m = n, intervals, degree
        g, w = np.polynomial.legendre.leggauss(degree)
        self.c = 0.5 * (g + 1.0)                  # Gauss points on [0, 1]
        self.wq = 0.5 * w                         # their weights on [0, 1]
        nodes = np.linspace(0.0, 1.0, degree + 1)
        self.Lv, Ld = _lagrange(nodes, self.c)
        self.Ld = Ld * intervals                  # d/dtau = N d/ds on an interval of width 1/N
        self.nodes_open = np.arange(intervals)[:, None] * degree + np.arange(degree + 1)[None, :]   # (N, m+1)
        self.nodes = self.nodes_open % (intervals * degree)
        self.size = intervals * degree * n        # unknown node values
        fine = np.linspace(0.0, 1.0, 9)[:-1]
        self.Lfine, _ = _lagrange(nodes, fine)    # 8 samples per interval for amplitudes
        self.tau_nodes = np.arange(intervals * degree) / (intervals * degree)
        # sparsity of the collocation block: rows (j, k, a), columns (node(j, i), b)
        N, m = intervals, degree
        j, k, i, a, b = np.meshgrid(np.arange(N), np.arange(m), np.arange(m + 1), np.arange(n), np.arange(n),
                                    indexing="ij")
        self.rows = ((j * m + k) * n + a).ravel()
        self.cols = (self.nodes[j, i] * n + b).ravel()
        self.cols_open = (self.nodes_open[j, i] * n + b).ravel()
        self.const = np.broadcast_to((self.Ld[:, :, None, None] * np.eye(n)[None, None])[None],
                                     (N, m, m + 1, n, n)).ravel().copy()
        self.Lv5 = self.Lv[None, :, :, None, None]
        #: The CSC pattern of the bordered Newton matrix (:meth:`_Collocation._matrix`), made at its first use.
        self.bordered: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None

    def at_gauss(self, U: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """States and d/dtau at the Gauss points, (N, m, n) each, from node values U (N m, n)."""
        Uj = U[self.nodes]                                    # (N, m+1, n)
        return np.einsum("ki,jin->jkn", self.Lv, Uj), np.einsum("ki,jin->jkn", self.Ld, Uj)

    def fine(self, U: np.ndarray) -> np.ndarray:
        """The orbit at 8 equally spaced points per interval, (8 N, n)."""
        return np.einsum("ki,jin->jkn", self.Lfine, U[self.nodes]).reshape(-1, self.n)

    def phase_row(self, Uref: np.ndarray) -> np.ndarray:
        """Gradient of int <u, u_ref'> dtau with respect to the node values, (N m n,)."""
        _, Dref = self.at_gauss(Uref)                         # (N, m, n)
        wts = self.wq[None, :, None] * Dref / self.N          # (N, m, n)
        contrib = np.einsum("ki,jkn->jin", self.Lv, wts)      # (N, m+1, n)
        row = np.zeros((self.N * self.m, self.n))
        np.add.at(row, self.nodes, contrib)
        return row.ravel()


@dataclass
class _Point:
    """One solution: node values U (N m, n), period T, parameter p; its tangent."""

    U: np.ndarray
    T: float
    p: float
    tangent: np.ndarray | None = None
    iterations: int = 0

    def vector(self) -> np.ndarray:
        return np.concatenate([self.U.ravel(), [self.T, self.p]])


#: Column orderings of the sparse LU: the minimum degree ordering of A^T + A for the bordered Newton matrix (two
#: dense rows and columns, which the natural order fills in; on 60 intervals, 1,442 unknowns, its factors hold a
#: fifth of COLAMD's nonzeros, 52,000 against 266,000, and take 2.5x less time), the natural order for the
#: block-banded matrix of the monodromy condensation.
PERMC = "MMD_AT_PLUS_A"
PERMC_OPEN = "NATURAL"
#: Largest beta/beta_f at which the first-Lyapunov amplitude is within 2 % of that of the Bautin normal form
#: rho' = rho (beta + l1 rho^2 + l2 rho^4) (fold at beta_f = l1^2/(4 l2)): the root x of
#: sqrt(2 / (1 + sqrt(1 - x))) = 1.02, x = 0.1493 [-]. With a fold of cycles at eps_f = |V_f/V_c - 1| the law
#: holds to 2 % up to eps = BAUTIN_LIMIT eps_f (module docstring).
BAUTIN_LIMIT = 1.0 - (2.0 / 1.02 ** 2 - 1.0) ** 2
#: Smallest parameter scale of the arclength norm relative to |p_c| [-]: the parameter enters the norm as
#: (p - p_k) / max(range width, this |p_c|), so that Newton's tolerance (1e-10 in that norm) stays above the
#: rounding of p (2e-16 |p|) on ranges narrower than 0.1 % of p_c.
MIN_PARAMETER_SCALE = 1e-3
#: A chord solve in at most this many iterations lets the next step grow by 1.3.
CHORD_EASY = 6
#: A chord iteration that shrinks the update by less than this factor triggers a new factorisation.
CHORD_RATE = 0.3
#: Chord iterations of :meth:`Orbit.corrected` on the factorisation at the orbit it starts from, at most; past
#: them, or when an iteration shrinks the update by less than :data:`CHORD_RATE`, Newton's method from the start.
CORRECTION_CHORD_ITER = 12


class _Collocation:
    """The bordered collocation system of one branch and its Newton solver."""

    def __init__(self, system: OdeSystem, mesh: _Mesh, T0: float, pscale: float) -> None:
        self.sys, self.mesh = system, mesh
        n = system.n
        self.weights = np.concatenate([np.tile(1.0 / system.scales ** 2, mesh.N * mesh.m) / (mesh.N * mesh.m),
                                       [1.0 / T0 ** 2, 1.0 / pscale ** 2]])
        self.n = n
        self.evaluations = 0

    def residual_and_jacobian(self, y: np.ndarray, open_: bool = False) -> tuple[np.ndarray, sp.csc_matrix, Any]:
        mesh, n = self.mesh, self.n
        U = y[:mesh.size].reshape(-1, n)
        T, p = y[-2], y[-1]
        Xc, Dc = mesh.at_gauss(U)
        X = Xc.reshape(-1, n)
        F = self.sys.f(X, p)
        Jf = self.sys.jac(X, p).reshape(mesh.N, mesh.m, n, n)
        self.evaluations += 1
        R = (Dc.reshape(-1, n) - T * F).ravel()
        vals = mesh.const - T * (mesh.Lv5 * Jf[:, :, None, :, :]).ravel()
        return R, vals, (F, X, U, T, p)

    def newton(self, y0: np.ndarray, phase: np.ndarray, extra_row: np.ndarray, extra_rhs: Callable[[np.ndarray], float],
               tol: float = 1e-10, max_iter: int = 8) -> tuple[np.ndarray, Any, int]:
        """Newton on collocation + phase + one extra (arclength or fixed-parameter) equation.

        Returns the solution, the LU of the last matrix (for the tangent) and the iteration count;
        raises _NoConvergenceError or _SingularError."""
        mesh = self.mesh
        y = y0.copy()
        size = mesh.size
        w = self.weights
        for it in range(1, max_iter + 1):
            R, vals, (F, X, U, T, p) = self.residual_and_jacobian(y)
            dT = -F.ravel()
            dP = -T * self.sys.dfdp(X, p).ravel()
            g_phase = float(phase @ y[:size])
            g_extra = extra_rhs(y)
            K = self._matrix(vals, dT, dP, phase, extra_row)
            rhs = np.concatenate([R, [g_phase, g_extra]])
            if not np.all(np.isfinite(rhs)) or not np.all(np.isfinite(K.data)):
                raise _SingularError("the model is not finite along the orbit")
            try:
                lu = spla.splu(K, permc_spec=PERMC)
            except RuntimeError as exc:
                raise _SingularError(str(exc)) from exc
            dy = lu.solve(rhs)
            if not np.all(np.isfinite(dy)):
                raise _SingularError("the collocation Jacobian is singular")
            y = y - dy
            step = math.sqrt(float(np.sum(w * dy * dy)))
            if step < tol:
                return y, lu, it
            if step > 1e3:
                break
        raise _NoConvergenceError()

    def residual(self, y: np.ndarray) -> np.ndarray:
        """Collocation residual only (no Jacobian), (N m n,)."""
        mesh, n = self.mesh, self.n
        U = y[:mesh.size].reshape(-1, n)
        Xc, Dc = mesh.at_gauss(U)
        return (Dc.reshape(-1, n) - y[-2] * self.sys.f(Xc.reshape(-1, n), y[-1])).ravel()

    def settle(self, y: np.ndarray, row: np.ndarray) -> tuple[Any, np.ndarray, np.ndarray, np.ndarray]:
        """At a solution y: the LU of the bordered matrix (phase reference y itself, last row ``row``), the
        unnormalised tangent K^-1 e_last, the phase row and the collocation values (for the multipliers)."""
        mesh = self.mesh
        R, vals, (F, X, U, T, p) = self.residual_and_jacobian(y)
        phase = mesh.phase_row(U)
        K = self._matrix(vals, -F.ravel(), -T * self.sys.dfdp(X, p).ravel(), phase, row)
        if not np.all(np.isfinite(K.data)):
            raise _SingularError("the model is not finite along the orbit")
        try:
            lu = spla.splu(K, permc_spec=PERMC)
        except RuntimeError as exc:
            raise _SingularError(str(exc)) from exc
        e = np.zeros(mesh.size + 2)
        e[-1] = 1.0
        t_un = lu.solve(e)
        if not np.all(np.isfinite(t_un)):
            raise _SingularError("the collocation Jacobian is singular")
        return lu, t_un, phase, vals

    def chord(self, y: np.ndarray, t: np.ndarray, hh: float, lu: Any, t_un: np.ndarray, row: np.ndarray,
              phase: np.ndarray, tol: float = 1e-10, max_iter: int = 12) -> tuple[np.ndarray, int]:
        """Newton for the point at arclength ``hh`` along the unit tangent ``t`` from the solution ``y``.

        Chord iterations on the factorisation ``lu`` at y (its last row ``row``, replaced by w t through
        Sherman-Morrison); when an iteration contracts the update by less than :data:`CHORD_RATE` (near a
        Hopf point the bordered matrix is nearly singular and changes fast) the matrix is factorised again at
        the current iterate (at most 3 times). Returns the solution and the iteration count."""
        w = self.weights
        size = self.mesh.size
        d = w * t - row
        denom = 1.0 + float(d @ t_un)
        if abs(denom) < 1e-12:
            raise _SingularError("the arclength system is singular")
        yk = y + hh * t
        last = math.inf
        fresh = 0
        for it in range(1, max_iter + 1):
            r = np.concatenate([self.residual(yk), [float(phase @ yk[:size]), float(np.sum(w * t * (yk - y))) - hh]])
            if not np.all(np.isfinite(r)):
                raise _SingularError("the model is not finite along the orbit")
            z = lu.solve(r)
            if d is not None:
                z -= t_un * (float(d @ z) / denom)
            yk = yk - z
            step = math.sqrt(float(np.sum(w * z * z)))
            if step < tol:
                return yk, it
            if step > 1e3 or not math.isfinite(step):
                break
            if step > CHORD_RATE * last and fresh < 3:
                _, vals, (F, X, _, T, p) = self.residual_and_jacobian(yk)
                K = self._matrix(vals, -F.ravel(), -T * self.sys.dfdp(X, p).ravel(), phase, w * t)
                try:
                    lu = spla.splu(K, permc_spec=PERMC)
                except RuntimeError as exc:
                    raise _SingularError(str(exc)) from exc
                d = None
                fresh += 1
            last = step
        raise _NoConvergenceError()

    def multipliers_from(self, vals: np.ndarray) -> np.ndarray:
        """Nontrivial Floquet multipliers (n - 1,) from the collocation values at the orbit (condensation)."""
        mesh, n = self.mesh, self.n
        size = mesh.size
        Jo = sp.csc_matrix((vals, (mesh.rows, mesh.cols_open)), shape=(size, size + n))
        B0 = Jo[:, :n].toarray()
        Jr = Jo[:, n:].tocsc()
        try:
            sol = spla.splu(Jr, permc_spec=PERMC_OPEN).solve(B0)
        except RuntimeError as exc:
            raise _SingularError(str(exc)) from exc
        mu = np.linalg.eigvals(-sol[-n:, :])
        trivial = int(np.argmin(np.abs(mu - 1.0)))
        mu = np.delete(mu, trivial)
        return mu[np.argsort(-np.abs(mu))]

    def _matrix(self, vals: np.ndarray, dT: np.ndarray, dP: np.ndarray, phase: np.ndarray,
                extra_row: np.ndarray) -> sp.csc_matrix:
        """The bordered matrix [[J, dT, dP], [phase, 0, 0], [extra_row]] in CSC form. Its pattern is the same at
        every orbit of the mesh: the CSC index arrays and the order of the entries are made once per mesh, the
        same matrix to the bit as the conversion from coordinates (0.03 ms against 0.11 ms on 12 intervals,
        0.07 ms against 0.36 ms on 60)."""
        mesh = self.mesh
        size = mesh.size
        pattern = mesh.bordered
        data = np.concatenate([vals, dT, dP, phase, extra_row])
        if pattern is None:
            ar = np.arange(size)
            rows = np.concatenate([mesh.rows, ar, ar, np.full(size, size), np.full(size + 2, size + 1)])
            cols = np.concatenate([mesh.cols, np.full(size, size), np.full(size, size + 1), ar, np.arange(size + 2)])
            where = sp.csc_matrix((np.arange(1.0, data.size + 1.0), (rows, cols)), shape=(size + 2, size + 2))
            if where.nnz != data.size:      # repeated entries (summed): convert every time
                return sp.csc_matrix((data, (rows, cols)), shape=(size + 2, size + 2))
            pattern = mesh.bordered = (where.data.astype(np.int64) - 1, where.indices.copy(), where.indptr.copy())
        order, indices, indptr = pattern
        return sp.csc_matrix((data[order], indices, indptr), shape=(size + 2, size + 2))

    def multipliers(self, y: np.ndarray) -> np.ndarray:
        """Nontrivial Floquet multipliers (n - 1,) of the orbit y, by condensation of the open collocation system."""
        _, vals, _ = self.residual_and_jacobian(y)
        return self.multipliers_from(vals)


class _NoConvergenceError(Exception):
    pass


class _SingularError(Exception):
    pass


# ---------------------------------------------------------------------------------------------
# Results


@dataclass(frozen=True)
class BranchPoint:
    """One periodic orbit of a branch.

    Attributes
    ----------
    parameter : float
        Continuation parameter value [its unit; m/s for the speed].
    period : float
        T [s].
    amplitudes : dict[str, float]
        Half peak-to-peak of each output over the orbit [output unit: rad, m, m/s].
    multipliers : numpy.ndarray
        Nontrivial Floquet multipliers (n - 1,), largest modulus first [-].
    stable : bool
        Every nontrivial multiplier inside the unit circle.
    """

    parameter: float
    period: float
    amplitudes: dict[str, float]
    multipliers: np.ndarray
    stable: bool

    def to_dict(self) -> dict[str, Any]:
        """JSON shape; multipliers as [re, im] pairs."""
        return {"parameter": self.parameter, "period": self.period, "frequency_hz": 1.0 / self.period,
                "amplitudes": dict(self.amplitudes), "stable": self.stable,
                "multipliers": [[float(m.real), float(m.imag)] for m in self.multipliers]}


@dataclass(frozen=True)
class CycleEvent:
    """A bifurcation of cycles on a branch: ``fold`` (refined), ``period_doubling`` or ``torus`` (located
    between two points, interpolated on |mu| - 1).

    Attributes
    ----------
    kind : str
        ``fold``, ``period_doubling`` or ``torus``.
    parameter : float
        Where [unit of the parameter].
    point : BranchPoint
        The orbit there (the refined fold, or the branch point just after the crossing).
    index : int
        Index of the branch point after which it lies.
    orbit : Orbit or None
        For a fold, the refined fold orbit with its collocation polynomials (:meth:`Orbit.fold_shifts` gives the
        fold's sensitivity to the coefficients); None otherwise.
    """

    kind: str
    parameter: float
    point: BranchPoint
    index: int
    orbit: Orbit | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON shape."""
        return {"kind": self.kind, "parameter": self.parameter, "index": self.index,
                "amplitudes": dict(self.point.amplitudes), "period": self.point.period}


@dataclass(frozen=True)
class HopfStart:
    """A Hopf point a branch starts from.

    Attributes
    ----------
    parameter : float
        p_c [unit of the parameter].
    omega : float
        Hopf angular frequency [rad/s].
    q : numpy.ndarray
        Critical eigenvector, <q, q> = 1 (complex, (n,)).
    l1 : float
        First Lyapunov coefficient [1/s per (state unit)^2].
    slope : float
        d Re lambda / dp at p_c [1/s per unit of p].
    label : str
        Mode label (``torsional``/``lateral`` for the model).
    """

    parameter: float
    omega: float
    q: np.ndarray
    l1: float
    slope: float
    label: str = ""

    @property
    def criticality(self) -> str:
        """``supercritical`` (l1 < 0), ``subcritical`` (l1 > 0) or ``degenerate`` (l1 = 0 or not finite: a Bautin
        point, or l1 not computed)."""
        if not math.isfinite(self.l1) or self.l1 == 0.0:
            return "degenerate"
        return "supercritical" if self.l1 < 0 else "subcritical"

    @property
    def side(self) -> float:
        """+1 when the small cycle exists for p > p_c, -1 for p < p_c (sign of -slope l1)."""
        return 1.0 if -self.slope * self.l1 > 0 else -1.0

    def amplitude_squared(self, p: float) -> float:
        """|w|^2 = -Re lambda' (p - p_c) / (omega l1) of the normal form (module docstring) at ``p`` [unit of p]
        [(state unit)^2]."""
        return -self.slope * (p - self.parameter) / (self.omega * self.l1)

    def to_dict(self) -> dict[str, Any]:
        """JSON shape."""
        return {"parameter": self.parameter, "frequency_hz": self.omega / (2 * math.pi), "first_lyapunov": self.l1,
                "slope": self.slope, "criticality": self.criticality, "label": self.label}


@dataclass(frozen=True)
class CycleBranch:
    """A branch of periodic orbits continued from a Hopf point.

    Attributes
    ----------
    hopf : HopfStart
        Where it starts.
    points : list[BranchPoint]
        The orbits, in continuation order.
    events : list[CycleEvent]
        Folds, period-doubling and torus points.
    stop_reason : str
        ``range_end``, ``max_points``, ``time_budget``, ``step_too_small``, ``singular_jacobian``, ``fold``
        (with ``stop_at_fold``), ``amplitude_zero`` (the branch returned to an equilibrium: another Hopf
        point) or ``diverged`` (the amplitude passed ``max_amplitude``). A branch of :func:`limit_cycles` that
        could not start (a degenerate Hopf point, l1 = 0, or a first orbit that does not converge) has no points
        and the reason ``singular_jacobian``.
    stop_message : str
        The stop in words, with where it happened.
    parameter_name : str
        Continuation parameter.
    outputs : tuple[str, ...]
        Names of the amplitudes.
    straight_rolling_stable : bool or None
        Whether straight rolling is linearly stable in the middle of :attr:`hysteresis` (every eigenvalue, not
        only the critical pair's: another pair may be unstable there); None without a hysteresis interval or
        when not checked (set by :func:`limit_cycles`).
    degree : int
        Collocation degree m of the kept orbits (:meth:`orbit`: N m node values, N = rows / m intervals).
    """

    hopf: HopfStart
    points: list[BranchPoint]
    events: list[CycleEvent]
    stop_reason: str
    stop_message: str
    parameter_name: str = "speed"
    outputs: tuple[str, ...] = ()
    elapsed_s: float = 0.0
    newton_iterations: int = 0
    _orbits: list[np.ndarray] = field(default_factory=list, repr=False)
    straight_rolling_stable: bool | None = None
    degree: int = 4

    @property
    def parameter(self) -> np.ndarray:
        """Parameter values of the points."""
        return np.array([pt.parameter for pt in self.points])

    @property
    def period(self) -> np.ndarray:
        """Periods [s]."""
        return np.array([pt.period for pt in self.points])

    @property
    def stable(self) -> np.ndarray:
        """Stability flags."""
        return np.array([pt.stable for pt in self.points])

    def amplitude(self, name: str) -> np.ndarray:
        """Amplitude of output ``name`` along the branch."""
        return np.array([pt.amplitudes[name] for pt in self.points])

    @property
    def folds(self) -> list[CycleEvent]:
        """The refined folds of cycles."""
        return [e for e in self.events if e.kind == "fold"]

    @property
    def hysteresis(self) -> tuple[float, float] | None:
        """The interval between p_c and the fold of :attr:`hysteresis_speed` (sorted), or the first fold when the
        branch has no hysteresis speed, for a subcritical Hopf point whose branch folds; else None. It lies on the
        side of p_c where the critical pair is stable: there straight rolling (when no other pair is unstable,
        :attr:`straight_rolling_stable`) coexists with a large stable cycle when :attr:`hysteresis_speed` is
        given; without it (the cycle past the fold unstable) no stable shimmy coexists there."""
        if not self.hopf.l1 > 0 or not self.folds:
            return None
        fold, _ = self._hysteresis()
        pf = (fold or self.folds[0]).parameter
        return (min(pf, self.hopf.parameter), max(pf, self.hopf.parameter))

    def _hysteresis(self) -> tuple[CycleEvent | None, str | None]:
        """The fold of :attr:`hysteresis_speed` and the reason when there is none."""
        h = self.hopf
        unit = UNITS.get(self.parameter_name, "")
        if not self.points:
            return None, "the branch did not start"
        if not h.l1 > 0:
            return None, f"{h.criticality} Hopf point: the cycle is born small, no hysteresis"
        if not self.folds:
            return None, (f"the branch of the subcritical Hopf point does not fold before it stops "
                          f"({self.stop_reason}): no hysteresis speed in the range")
        side, pc = h.side, h.parameter

        def turns(f: CycleEvent, k: int) -> bool:
            """Orbit k next to fold f is stable and lies between f and p_c: the stable cycles end at f."""
            return (0 <= k < len(self.points) and self.points[k].stable
                    and side * (self.points[k].parameter - f.parameter) < 0)

        turning = [f for f in self.folds
                   if side * (f.parameter - pc) > 0 and (turns(f, f.index) or turns(f, f.index + 1))]
        if turning:
            return max(turning, key=lambda f: side * f.parameter), None
        f0 = self.folds[0]
        if f0.index + 1 >= len(self.points):
            return None, (f"the branch stops at the fold at {f0.parameter:.10g} {unit}: the stability of the cycle "
                          "past it is unknown")
        past = self.points[f0.index + 1]
        mu = abs(complex(past.multipliers[0])) if len(past.multipliers) else math.nan
        return None, (f"the cycle past the fold at {f0.parameter:.10g} {unit} is unstable (largest Floquet multiplier "
                      f"|mu| = {mu:.4g}) and no stable part of the branch turns back at a fold: no hysteresis "
                      "speed")

    @property
    def hysteresis_speed(self) -> float | None:
        """The hysteresis speed of a subcritical Hopf point [unit of the parameter]: the fold where a stable
        large-amplitude part of the branch turns, i.e. the end of the stable cycles farthest from p_c on the side
        of the small cycle (below p_c for a Hopf point destabilising with speed, above it for one stabilising with
        speed); beyond it no shimmy of this branch survives. Usually the first fold, where the unstable small cycle
        turns into the large stable one. None when no fold bounds a stable part of the branch (for example when
        another unstable mode makes the cycle past the fold unstable): :attr:`hysteresis_reason` says why."""
        fold, _ = self._hysteresis()
        return None if fold is None else fold.parameter

    @property
    def hysteresis_reason(self) -> str | None:
        """Why :attr:`hysteresis_speed` is None (None when it is given)."""
        return self._hysteresis()[1]

    @property
    def hysteresis_fold(self) -> CycleEvent | None:
        """The fold of :attr:`hysteresis_speed` (with its orbit), or None."""
        return self._hysteresis()[0]

    def orbit(self, k: int) -> np.ndarray:
        """Node values of orbit ``k`` (N m, n) at tau = i/(N m) [state units]; kept only with ``keep_orbits``."""
        return self._orbits[k]

    def to_dict(self) -> dict[str, Any]:
        """JSON shape."""
        hyst = self.hysteresis
        return {"hopf": self.hopf.to_dict(), "parameter": self.parameter_name,
                "points": [pt.to_dict() for pt in self.points], "events": [e.to_dict() for e in self.events],
                "folds": [e.parameter for e in self.folds],
                "hysteresis_interval": list(hyst) if hyst else None,
                "hysteresis_speed": self.hysteresis_speed, "hysteresis_reason": self.hysteresis_reason,
                "straight_rolling_stable_in_interval": self.straight_rolling_stable,
                "stop_reason": self.stop_reason, "stop_message": self.stop_message}


# ---------------------------------------------------------------------------------------------
# Continuation


def _amplitudes(mesh: _Mesh, U: np.ndarray, outputs: np.ndarray) -> np.ndarray:
    """Half peak-to-peak of every output row over the orbit, with parabolic refinement of the extremes."""
    Y = mesh.fine(U) @ outputs.T                   # (K, m)
    out = np.empty(Y.shape[1])
    for c in range(Y.shape[1]):
        y = Y[:, c]
        ext = []
        for k in (int(np.argmax(y)), int(np.argmin(y))):
            a, b, d = y[k - 1], y[k], y[(k + 1) % len(y)]
            den = a - 2 * b + d
            ext.append(b - 0.125 * (d - a) ** 2 / den if den != 0 else b)
        out[c] = 0.5 * (ext[0] - ext[1])
    return out


def hopf_start(system: OdeSystem, parameter: float, *, l1: float, slope: float, omega: float | None = None,
               label: str = "", A: np.ndarray | None = None) -> HopfStart:
    """A :class:`HopfStart` from the Jacobian at the equilibrium (default: that of ``system.jac`` at x_eq).

    Parameters
    ----------
    system : OdeSystem
        The ODE.
    parameter : float
        p_c [unit of the parameter].
    l1 : float
        First Lyapunov coefficient (:mod:`calibration.lyapunov`) [1/s per (state unit)^2].
    slope : float
        d Re lambda/dp at p_c [1/s per unit of p].
    omega : float, optional
        Hopf frequency [rad/s]; default the pair nearest the imaginary axis.
    label : str
        Mode label.
    A : numpy.ndarray, optional
        Jacobian at the Hopf point [1/s].
    """
    if not (math.isfinite(l1) and l1 != 0.0):
        raise SingularJacobianError(f"first Lyapunov coefficient l1 = {l1!r} at the Hopf point p = {parameter:g}: "
                                    "a degenerate (Bautin) point, no normal-form predictor")
    if not (math.isfinite(slope) and slope != 0.0):
        raise SingularJacobianError(f"the critical pair does not cross the axis transversally at p = {parameter:g} "
                                    f"(d Re lambda/dp = {slope!r})")
    if A is None:
        A = system.jac(system.x_eq[None, :], parameter)[0]
    lam, V = np.linalg.eig(A)
    if omega is None:
        cand = np.flatnonzero(lam.imag > 0)
        if len(cand) == 0:
            raise NoHopfPointError(f"no complex pair at p = {parameter:g}")
        i = int(cand[np.argmin(np.abs(lam[cand].real))])
    else:
        i = int(np.argmin(np.abs(lam - 1j * abs(omega))))
    q = V[:, i] / np.linalg.norm(V[:, i])
    return HopfStart(float(parameter), float(abs(lam[i].imag)), q, float(l1), float(slope), label)


def _predicted_orbit(mesh: _Mesh, system: OdeSystem, hopf: HopfStart, p: float) -> tuple[np.ndarray, np.ndarray]:
    """Normal-form orbit at p and its derivative with respect to |w| (node values, (N m, n) each)."""
    a2 = max(hopf.amplitude_squared(p), 0.0)
    wabs = math.sqrt(a2)
    e = np.exp(2j * math.pi * mesh.tau_nodes)[:, None] * hopf.q[None, :]
    shape = 2.0 * e.real
    return system.x_eq[None, :] + wabs * shape, shape


def _land_by_arclength(advance: Callable, state: Any, h: float, p_over: float, target: float,
                       max_iter: int = 12) -> Any | None:
    """The orbit at parameter ``target`` reached by pseudo-arclength steps from ``state`` (a secant on the step
    length between 0, at ``state``'s parameter, and ``h``, at ``p_over`` past the target), or None. The accepted
    orbit's parameter is within 1e-13 (relative) of ``target`` and is then set to it exactly."""
    tol = 1e-13 * max(1.0, abs(target))
    h0, p0, h1, p1 = 0.0, float(state.y[-1]), float(h), float(p_over)
    for _ in range(max_iter):
        if p1 == p0:
            return None
        hh = h0 + (target - p0) * (h1 - h0) / (p1 - p0)
        try:
            st, _ = advance(state, hh)
        except (_NoConvergenceError, _SingularError):
            return None
        p = float(st.y[-1])
        if abs(p - target) <= tol:
            st.y[-1] = target
            return st
        h0, p0, h1, p1 = h1, p1, hh, p
    return None


def continue_cycles(system: OdeSystem, hopf: HopfStart, value_range: tuple[float, float], *,
                    outputs: np.ndarray | None = None, output_names: Sequence[str] | None = None,
                    max_points: int = 50, intervals: int = 60, degree: int = 4, step: float = 0.02,
                    max_step: float = 0.5, min_step: float = 1e-6, first_step: float | None = None,
                    max_angle: float = 0.35, stop_at_fold: bool = False, max_seconds: float | None = None,
                    max_amplitude: float = 50.0, check: Callable[[], None] | None = None,
                    keep_orbits: bool = False, multipliers: bool = True) -> CycleBranch:
    """Continue the branch of periodic orbits born at ``hopf`` through ``value_range`` (module docstring).

    Parameters
    ----------
    system : OdeSystem
        The ODE.
    hopf : HopfStart
        The Hopf point (:func:`hopf_start`).
    value_range : (float, float)
        Parameter range [unit of the parameter]; the branch stops at its end (the last point solved on it).
    outputs : numpy.ndarray, optional
        (m, n) output rows whose amplitudes are reported [output unit per state unit]; default every state
        component.
    output_names : sequence of str, optional
        Names of the outputs.
    max_points : int
        Budget of branch points (the first orbit included).
    intervals, degree : int
        Collocation mesh: N intervals of degree m (m Gauss points each).
    step, max_step, min_step : float
        Initial, largest and smallest arclength step [-], in the weighted norm (state / ``system.scales``
        as RMS over the orbit, period / T_Hopf, parameter / range width, or / (:data:`MIN_PARAMETER_SCALE`
        |p_c|) on a narrower range).
    first_step : float, optional
        RMS amplitude of the first orbit in the weighted norm [-]; default ``step / 2``.
    max_angle : float
        Largest angle between consecutive tangents [rad].
    stop_at_fold : bool
        End the branch at its first fold.
    max_seconds : float, optional
        Wall-time budget [s].
    max_amplitude : float
        Stop when the RMS orbit exceeds this many state scales [-].
    check : callable, optional
        Called before each step; may raise to abandon the computation (a service's budget).
    keep_orbits : bool
        Keep the node values of every orbit (:meth:`CycleBranch.orbit`).
    multipliers : bool
        Compute each orbit's Floquet multipliers (its stability and the period-doubling and torus points between
        orbits); False: every point has none (empty), is reported unstable, and the branch has no such points
        (:func:`orbit_at` with ``fast``: only the end orbit's, on the default mesh, are asked for).

    Returns
    -------
    CycleBranch

    Raises
    ------
    CycleError
        Bad settings or range.
    SingularJacobianError
        The first orbit cannot be corrected (singular system or no convergence at the start).
    """
    t0 = time.perf_counter()
    lo, hi = (float(v) for v in value_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise CycleError(f"range ({lo:g}, {hi:g}): expected finite lo < hi")
    if not lo <= hopf.parameter <= hi:
        raise NoHopfPointError(f"the Hopf point p = {hopf.parameter:g} lies outside the range [{lo:g}, {hi:g}]")
    if int(max_points) < 2:
        raise CycleError("max_points must be >= 2")
    if int(intervals) < 4 or not 1 <= int(degree) <= 7:
        raise CycleError("intervals must be >= 4 and degree in 1..7")
    n = system.n
    C = np.eye(n) if outputs is None else np.atleast_2d(np.asarray(outputs, float))
    names = tuple(output_names) if output_names is not None else tuple(system.names[: C.shape[0]])
    mesh = _Mesh(n, int(intervals), int(degree))
    width = hi - lo
    T0 = 2 * math.pi / hopf.omega
    col = _Collocation(system, mesh, T0, max(width, MIN_PARAMETER_SCALE * abs(hopf.parameter)))
    w = col.weights
    size = mesh.size
    total_its = 0

    # first orbit: normal-form predictor at the RMS amplitude ``first_step`` (weighted norm), corrected along
    # the predictor's own tangent; halved up to 6 times when Newton fails
    side = hopf.side
    frac = (step / 2) if first_step is None else float(first_step)
    gain = math.sqrt(2.0 * float(np.sum(np.abs(hopf.q) ** 2 / system.scales ** 2)))   # RMS norm per unit |w|
    failure = ""
    for _ in range(7):
        wabs = frac / gain
        p1 = hopf.parameter + side * min(abs(wabs ** 2 * hopf.omega * hopf.l1 / hopf.slope), 0.5 * width)
        p1 = min(max(p1, lo), hi)
        U1, shape = _predicted_orbit(mesh, system, hopf, p1)
        wabs = math.sqrt(max(hopf.amplitude_squared(p1), 1e-300))
        y_pred = np.concatenate([U1.ravel(), [T0, p1]])
        dpdw = 2 * (p1 - hopf.parameter) / wabs
        t_pred = np.concatenate([shape.ravel(), [0.0, dpdw]])
        t_pred /= math.sqrt(float(np.sum(w * t_pred * t_pred)))
        phase = mesh.phase_row(U1)
        try:
            y, lu, its = col.newton(y_pred, phase, w * t_pred,
                                    lambda yy, t_pred=t_pred, y_pred=y_pred: float(np.sum(w * t_pred * (yy - y_pred))),
                                    max_iter=12)
            break
        except _SingularError as exc:
            failure = f"singular collocation Jacobian at the first orbit near p = {p1:g}: {exc}"
        except _NoConvergenceError:
            failure = f"the first orbit near p = {p1:g} did not converge from the normal-form predictor"
        frac *= 0.5
    else:
        raise SingularJacobianError(failure)
    total_its += its
    pts: list[BranchPoint] = []
    orbits: list[np.ndarray] = []
    events: list[CycleEvent] = []

    def make_point(y: np.ndarray, vals: np.ndarray) -> BranchPoint:
        if not multipliers:
            amp = _amplitudes(mesh, y[:size].reshape(-1, n), C)
            return BranchPoint(float(y[-1]), float(y[-2]),
                               {nm: float(a) for nm, a in zip(names, amp, strict=True)}, np.zeros(0, complex), False)
        mu = col.multipliers_from(vals)
        amp = _amplitudes(mesh, y[:size].reshape(-1, n), C)
        return BranchPoint(float(y[-1]), float(y[-2]), {nm: float(a) for nm, a in zip(names, amp, strict=True)},
                           mu, bool(np.all(np.abs(mu) < 1.0)))

    def settle(y: np.ndarray, t_prev: np.ndarray) -> _State:
        row = w * t_prev
        lu, t_un, ph, vals = col.settle(y, row)
        t = t_un / math.sqrt(float(np.sum(w * t_un * t_un)))
        if float(np.sum(w * t * t_prev)) < 0:
            t = -t
        return _State(y, t, lu, t_un, row, ph, vals)

    def advance(st: _State, hh: float) -> tuple[_State, int]:
        y_new, its = col.chord(st.y, st.t, hh, st.lu, st.t_un, st.row, st.phase)
        return settle(y_new, st.t), its

    try:
        state = settle(y, t_pred)
    except _SingularError as exc:
        raise SingularJacobianError(f"singular collocation Jacobian at the first orbit near p = {p1:g}: {exc}") from exc
    pts.append(make_point(state.y, state.vals))
    if keep_orbits:
        orbits.append(y[:size].reshape(-1, n).copy())
    h = float(step)
    reason, message = "max_points", f"reached the budget of {max_points} points"

    def land(st: _State, target: float) -> tuple[np.ndarray, int]:
        dp = st.t[-1]
        hh = (target - st.y[-1]) / dp if dp != 0 else 0.0
        yp = st.y + hh * st.t
        yp[-1] = target
        e = np.zeros(size + 2)
        e[-1] = 1.0
        y_end, _, its = col.newton(yp, st.phase, e, lambda yy: float(yy[-1] - target))
        return y_end, its

    while len(pts) < max_points:
        if check is not None:
            check()
        y = state.y
        if max_seconds is not None and time.perf_counter() - t0 > max_seconds:
            reason, message = "time_budget", f"stopped by the time budget of {max_seconds:g} s at p = {y[-1]:g}"
            break
        try:
            new_state, its = advance(state, h)
            y_new, t_new = new_state.y, new_state.t
            cosang = float(np.sum(w * t_new * state.t))
            if cosang < math.cos(max_angle) or not (lo - 0.5 * width <= y_new[-1] <= hi + 0.5 * width):
                raise _NoConvergenceError()
        except _NoConvergenceError:
            h *= 0.5
            if h < min_step:
                reason, message = "step_too_small", (f"the arclength step fell below {min_step:g} at p = {y[-1]:g} "
                                                     "(Newton did not converge)")
                break
            continue
        except _SingularError as exc:
            reason, message = "singular_jacobian", f"singular collocation Jacobian after p = {y[-1]:g}: {exc}"
            break
        total_its += its
        # range end: land on it
        if y_new[-1] > hi or y_new[-1] < lo:
            target = hi if y_new[-1] > hi else lo
            try:
                y_end, its = land(state, target)
                total_its += its
                _, vals, _ = col.residual_and_jacobian(y_end)
                pts.append(make_point(y_end, vals))
                if keep_orbits:
                    orbits.append(y_end[:size].reshape(-1, n).copy())
            except (_NoConvergenceError, _SingularError):
                # fixed-parameter Newton can fail where the orbit changes fast with the parameter (next to a Hopf
                # point whose l1 is small): land by arclength steps instead, a secant on the step length
                landed = _land_by_arclength(advance, state, h, y_new[-1], target)
                if landed is not None:
                    pts.append(make_point(landed.y, landed.vals))
                    if keep_orbits:
                        orbits.append(landed.y[:size].reshape(-1, n).copy())
                    reason, message = "range_end", f"the branch reached the end of the range at p = {target:g}"
                    break
                # the landing's predictor was too far: retry the step shorter, which lands from closer
                h *= 0.5
                if h >= min_step:
                    continue
                reason, message = "step_too_small", (f"the orbit at the end of the range p = {target:g} did not "
                                                     f"converge (last orbit at p = {y[-1]:g})")
                break
            reason, message = "range_end", f"the branch reached the end of the range at p = {target:g}"
            break
        new = make_point(y_new, new_state.vals)
        prev = pts[-1]
        # fold: the parameter component of the tangent changes sign
        if state.t[-1] * t_new[-1] < 0:
            ev = _refine_fold(advance, make_point, state, h, len(pts) - 1,
                              lambda yy, pt: Orbit(pt, yy[:size].reshape(-1, n).copy(), mesh.N, mesh.m, system, C,
                                                   hopf))
            events.append(ev)
            if stop_at_fold:
                pts.append(new)
                if keep_orbits:
                    orbits.append(y_new[:size].reshape(-1, n).copy())
                reason, message = "fold", f"stopped at the fold of cycles at p = {ev.parameter:.10g}"
                break
        events.extend(_crossings(prev, new, len(pts) - 1))
        pts.append(new)
        if keep_orbits:
            orbits.append(y_new[:size].reshape(-1, n).copy())
        state = new_state
        rms = math.sqrt(float(np.sum(w[:size] * y_new[:size] ** 2)))
        if rms > max_amplitude:
            reason, message = "diverged", f"the orbit exceeded {max_amplitude:g} state scales at p = {y_new[-1]:g}"
            break
        if max(new.amplitudes.values()) < 1e-3 * max(max(pt.amplitudes.values()) for pt in pts):
            reason, message = ("amplitude_zero",
                               f"the orbit shrank to the equilibrium at p = {y_new[-1]:g} (a Hopf point)")
            break
        if its <= CHORD_EASY:
            h = min(h * 1.3, max_step)
    return CycleBranch(hopf, pts, events, reason, message, getattr(system, "parameter", "p"), names,
                       time.perf_counter() - t0, total_its, orbits, degree=mesh.m)


@dataclass
class _State:
    """A solved orbit with what the next chord step needs: tangent, factorisation, its last row, phase row."""

    y: np.ndarray
    t: np.ndarray
    lu: Any
    t_un: np.ndarray
    row: np.ndarray
    phase: np.ndarray
    vals: np.ndarray


def _refine_fold(advance: Callable[[_State, float], tuple[_State, int]],
                 make_point: Callable[[np.ndarray, np.ndarray], BranchPoint], state: _State, h: float, index: int,
                 make_orbit: Callable[[np.ndarray, BranchPoint], Orbit] | None = None,
                 tol: float = 1e-10) -> CycleEvent:
    """Secant on the step length s from ``state`` for the zero of the tangent's parameter component; where the
    corrector fails at a secant's step, points inside the bracket of the sign change are tried instead (its
    middle, then its quarters). The event keeps the fold orbit (``make_orbit`` of the solution vector and its
    point)."""
    s0, g0 = 0.0, float(state.t[-1])
    s1 = h
    st1, _ = advance(state, s1)
    g1 = float(st1.t[-1])
    best = (abs(g1), st1)
    lo, hi = (s0, g0), (s1, g1)                  # bracket of the sign change, in s
    retries = (0.5, 0.25, 0.75, 0.125, 0.875)
    failed = 0
    s2: float | None = None
    for _ in range(40):
        if s2 is None:
            if g1 == g0:
                break
            s2 = s1 - g1 * (s1 - s0) / (g1 - g0)
            if not 0.0 < s2 < 2 * h:
                s2 = 0.5 * (s0 + s1) if g0 * g1 < 0 else 0.5 * h
        try:
            st2, _ = advance(state, s2)
        except (_NoConvergenceError, _SingularError):
            if failed == len(retries) or lo[1] * hi[1] >= 0:
                break
            s2 = lo[0] + (hi[0] - lo[0]) * retries[failed]
            failed += 1
            continue
        g2 = float(st2.t[-1])
        if abs(g2) < best[0]:
            best = (abs(g2), st2)
        if abs(g2) < tol:
            break
        if min(lo[0], hi[0]) < s2 < max(lo[0], hi[0]):
            if g2 * lo[1] < 0:
                hi = (s2, g2)
            else:
                lo = (s2, g2)
        s0, g0, s1, g1 = s1, g1, s2, g2
        s2 = None
    pt = make_point(best[1].y, best[1].vals)
    return CycleEvent("fold", pt.parameter, pt, index, None if make_orbit is None else make_orbit(best[1].y, pt))


def _crossings(a: BranchPoint, b: BranchPoint, index: int) -> list[CycleEvent]:
    """Period-doubling and torus points between two consecutive orbits (counts of multipliers outside)."""
    out = []

    def count(mu: np.ndarray) -> tuple[int, int]:
        outside = np.abs(mu) > 1.0
        real = np.abs(mu.imag) <= 1e-9 * np.maximum(np.abs(mu), 1e-300)
        return int(np.sum(outside & real & (mu.real < 0))), int(np.sum(outside & ~real))

    (na, ca), (nb, cb) = count(a.multipliers), count(b.multipliers)

    def where(select: Callable[[np.ndarray], np.ndarray]) -> float:
        ma, mb = select(a.multipliers), select(b.multipliers)
        if ma.size == 0 or mb.size == 0:
            return 0.5 * (a.parameter + b.parameter)
        ga = abs(ma[np.argmin(np.abs(np.abs(ma) - 1))]) - 1
        gb = abs(mb[np.argmin(np.abs(np.abs(mb) - 1))]) - 1
        f = ga / (ga - gb) if ga != gb else 0.5
        return a.parameter + f * (b.parameter - a.parameter)

    if na != nb:
        out.append(CycleEvent("period_doubling", where(lambda m: m[(np.abs(m.imag) < 1e-9) & (m.real < 0)]), b,
                              index))
    if ca != cb:
        out.append(CycleEvent("torus", where(lambda m: m[np.abs(m.imag) > 1e-9]), b, index))
    return out


def solve_cycle(system: OdeSystem, hopf: HopfStart, parameter: float, *, intervals: int = 60, degree: int = 4,
                outputs: np.ndarray | None = None, output_names: Sequence[str] | None = None,
                substeps: int = 4) -> tuple[BranchPoint, np.ndarray]:
    """The orbit of ``system`` at one ``parameter`` value [unit of the parameter] near the Hopf point ``hopf``.

    The normal form's |w| is used as the start at ``p_c + (p - p_c)/substeps``; each following orbit is
    corrected at fixed parameter from the previous one, scaled by the square-root law, up to ``parameter``.
    ``intervals``, ``degree``, ``outputs`` [output unit per state unit] and ``output_names`` as for
    :func:`continue_cycles`.

    Returns
    -------
    (BranchPoint, numpy.ndarray)
        The orbit and its node values (N m, n).
    """
    n = system.n
    C = np.eye(n) if outputs is None else np.atleast_2d(np.asarray(outputs, float))
    names = tuple(output_names) if output_names is not None else tuple(system.names[: C.shape[0]])
    mesh = _Mesh(n, int(intervals), int(degree))
    T0 = 2 * math.pi / hopf.omega
    width = max(abs(parameter - hopf.parameter), MIN_PARAMETER_SCALE * abs(hopf.parameter), 1e-12)
    col = _Collocation(system, mesh, T0, width)
    if hopf.amplitude_squared(parameter) <= 0:
        raise CycleError(f"p = {parameter:g} lies on the side of the Hopf point p_c = {hopf.parameter:g} where "
                         "no small cycle exists")
    y = None
    size = mesh.size
    e = np.zeros(size + 2)
    e[-1] = 1.0
    for k in range(1, int(substeps) + 1):
        pk = hopf.parameter + (parameter - hopf.parameter) * k / substeps
        if y is None:
            U, _ = _predicted_orbit(mesh, system, hopf, pk)
            y = np.concatenate([U.ravel(), [T0, pk]])
        else:
            scale = math.sqrt(k / (k - 1))
            U = system.x_eq + (y[:size].reshape(-1, n) - system.x_eq) * scale
            y = np.concatenate([U.ravel(), [y[-2], pk]])
        phase = mesh.phase_row(y[:size].reshape(-1, n))
        try:
            y, _, _ = col.newton(y, phase, e, lambda yy, pk=pk: float(yy[-1] - pk), max_iter=15)
        except _SingularError as exc:
            raise SingularJacobianError(f"singular collocation Jacobian at p = {pk:g}: {exc}") from exc
        except _NoConvergenceError as exc:
            raise SingularJacobianError(f"the orbit at p = {pk:g} did not converge") from exc
    U = y[:size].reshape(-1, n)
    mu = col.multipliers(y)
    amp = _amplitudes(mesh, U, C)
    return (BranchPoint(float(y[-1]), float(y[-2]), {nm: float(a) for nm, a in zip(names, amp, strict=True)}, mu,
                        bool(np.all(np.abs(mu) < 1.0))), U.copy())


# ---------------------------------------------------------------------------------------------
# The shimmy model: every branch born in a range


@dataclass(frozen=True)
class LimitCycleDiagram:
    """Every limit-cycle branch born at a Hopf point in a parameter range (bifurcation diagram).

    Attributes
    ----------
    gear : str
        Gear name.
    parameter : str
        Continuation parameter (``speed``, ...).
    unit : str
        Its unit.
    value_range : (float, float)
        The range.
    branches : list[CycleBranch]
        One per Hopf point of the range, sorted by the Hopf value.
    conditions : dict
        The fixed conditions.
    z_m : float or None
        Vibrometer spot distance of the ``velocity`` output [m].
    """

    gear: str
    parameter: str
    unit: str
    value_range: tuple[float, float]
    branches: list[CycleBranch]
    conditions: dict[str, Any]
    z_m: float | None

    @property
    def hysteresis_intervals(self) -> list[tuple[float, float]]:
        """[p_fold, p_c] of every subcritical Hopf point whose branch folds."""
        return [b.hysteresis for b in self.branches if b.hysteresis is not None]

    @property
    def hysteresis_speed(self) -> float | None:
        """The :attr:`CycleBranch.hysteresis_speed` of the first branch that has one: the fold where the stable
        large cycle of a subcritical Hopf point turns, beyond which that shimmy, once started, no longer survives;
        None without one (:attr:`hysteresis_reason`)."""
        for b in self.branches:
            if b.hysteresis_speed is not None:
                return b.hysteresis_speed
        return None

    @property
    def hysteresis_reason(self) -> str | None:
        """Why :attr:`hysteresis_speed` is None: the reason of every subcritical branch, or that there is none
        (None when there is a hysteresis speed)."""
        if self.hysteresis_speed is not None:
            return None
        sub = [b for b in self.branches if b.hopf.l1 > 0]
        if not sub:
            return "no subcritical Hopf point in the range: no hysteresis"
        return "; ".join(f"{b.hopf.label} Hopf point at {b.hopf.parameter:.10g} {self.unit}: {b.hysteresis_reason}"
                         for b in sub)

    def to_dict(self) -> dict[str, Any]:
        """JSON shape."""
        return {"gear": self.gear, "parameter": self.parameter, "unit": self.unit,
                "range": list(self.value_range), "conditions": dict(self.conditions), "z_m": self.z_m,
                "hysteresis_intervals": [list(h) for h in self.hysteresis_intervals],
                "hysteresis_speed": self.hysteresis_speed, "hysteresis_reason": self.hysteresis_reason,
                "branches": [b.to_dict() for b in self.branches]}


#: Output rows of the model's amplitudes: theta [rad], phi [rad], and the vibrometer velocity z_m phi' [m/s].
def model_outputs(z_m: float | None) -> tuple[np.ndarray, tuple[str, ...]]:
    """Output matrix (m, 6) and names: ``theta`` [rad], ``phi`` [rad], ``velocity`` = z_m phi' [m/s]
    (BENCH.md section 2) when ``z_m`` [m] is given."""
    rows = [np.eye(6)[0], np.eye(6)[2]]
    names = ["theta", "phi"]
    if z_m is not None:
        rows.append(z_m * np.eye(6)[3])
        names.append("velocity")
    return np.array(rows), tuple(names)


def limit_cycles(gear: Gear, value_range: tuple[float, float], *, parameter: str = "speed",
                 variant: str | None = None, z_m: float | None = None, max_points: int = 50,
                 max_seconds: float | None = None, check: Callable[[], None] | None = None,
                 hopf_samples: int = 200, **kwargs: Any) -> LimitCycleDiagram:
    """Limit-cycle branches of the shimmy model from every Hopf point in ``value_range``.

    Parameters
    ----------
    gear : Gear
        The gear.
    value_range : (float, float)
        Range of the continuation parameter [its unit: m/s for the speed].
    parameter : str
        ``speed``, ``load``, ``strut_outer_length`` or ``C_theta`` (:class:`ModelSystem`).
    variant : str, optional
        Model variant.
    z_m : float, optional
        Vibrometer spot distance [m] for the ``velocity`` amplitude; default the gear's ``[bench]`` z_m if any.
    max_points : int
        Points per branch.
    max_seconds : float, optional
        Wall-time budget of the whole diagram [s], shared equally by the branches still to compute (what one
        leaves goes to the next); a branch cut by it says so (``time_budget``).
    check : callable, optional
        Called before every continuation step (may raise).
    hopf_samples : int
        Samples of the Hopf-point search (:func:`calibration.hopf.critical_values`).
    **kwargs
        Fixed conditions (speed, load, strut_outer_length, gear keys) and the settings of
        :func:`continue_cycles` (intervals, degree, step, max_step, stop_at_fold).

    Returns
    -------
    LimitCycleDiagram
        A branch that cannot start (a degenerate Hopf point, l1 = 0, or a first orbit that does not converge) is
        in it without points, with the stop reason ``singular_jacobian`` and the start's error as its message.

    Raises
    ------
    NoHopfPointError
        No Hopf point in the range.
    SingularJacobianError
        No branch of the range could start.
    """
    from calibration.hopf import critical_values

    settings = {k: kwargs.pop(k) for k in ("intervals", "degree", "step", "max_step", "min_step", "stop_at_fold",
                                           "max_angle", "keep_orbits", "first_step") if k in kwargs}
    conditions = kwargs
    system = ModelSystem(gear, parameter, variant, **conditions)
    lo, hi = (float(v) for v in value_range)
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ConditionError(f"{system.parameter} range ({lo:g}, {hi:g}): expected finite lo < hi",
                             field=system.parameter)
    if z_m is None:
        z_m = gear.bench.get("z_m") if getattr(gear, "bench", None) else None
    C, names = model_outputs(z_m)
    hp_name = {"C_theta": "C_theta"}.get(system.parameter, system.parameter)
    crossings = critical_values(gear, hp_name, (lo, hi), variant=variant, samples=hopf_samples, lyapunov=True,
                                **conditions)
    if not crossings:
        raise NoHopfPointError(f"no Hopf point (shimmy onset) for {system.parameter} in [{lo:g}, {hi:g}] "
                               f"{UNITS[system.parameter]} at the given conditions: the straight rolling of "
                               "the gear does not change stability there, so no limit-cycle branch starts")
    t0 = time.perf_counter()
    branches = []
    failures = []
    for i, c in enumerate(crossings):
        # each branch gets an equal share of what is left, so that a long first branch does not starve the others
        left = (None if max_seconds is None
                else max(max_seconds - (time.perf_counter() - t0), 0.0) / (len(crossings) - i))
        l1 = math.nan if c.first_lyapunov is None else float(c.first_lyapunov)
        A = system.linear(c.value)
        try:
            hs = hopf_start(system, c.value, l1=l1, slope=c.slope, omega=2 * math.pi * c.frequency_hz,
                            label=c.label, A=A)
            b = continue_cycles(system, hs, (lo, hi), outputs=C, output_names=names, max_points=max_points,
                                max_seconds=left, check=check, **settings)
        except SingularJacobianError as exc:
            # a degenerate Hopf point (l1 = 0) or a first orbit that does not converge: this branch reports why,
            # the others are still computed
            failures.append(str(exc))
            branches.append(_failed_branch(system, c, l1, A, names, str(exc)))
            continue
        if b.hysteresis is not None:
            lam = np.linalg.eigvals(system.linear(0.5 * sum(b.hysteresis)))
            b = replace(b, straight_rolling_stable=bool(np.all(lam.real < 0)))
        branches.append(b)
    if len(failures) == len(branches):
        raise SingularJacobianError("no limit-cycle branch could start: " + "; ".join(failures))
    return LimitCycleDiagram(gear.name, system.parameter, UNITS[system.parameter], (lo, hi), branches,
                             dict(conditions), z_m)


def _failed_branch(system: ModelSystem, c: Any, l1: float, A: np.ndarray, names: tuple[str, ...],
                   message: str) -> CycleBranch:
    """The empty branch of a Hopf point ``c`` (:class:`calibration.hopf.Crossing`) whose branch could not start:
    no points, stop reason ``singular_jacobian`` and the start's error ``message``."""
    omega = 2 * math.pi * c.frequency_hz
    lam, V = np.linalg.eig(A)
    i = int(np.argmin(np.abs(lam - 1j * omega)))
    hs = HopfStart(float(c.value), float(abs(lam[i].imag)), V[:, i] / np.linalg.norm(V[:, i]), float(l1),
                   float(c.slope), c.label)
    return CycleBranch(hs, [], [], "singular_jacobian", f"the branch did not start: {message}", system.parameter,
                       names)


@njit(cache=True, nogil=True)
def _lagrange_eval(tau: np.ndarray, Y: np.ndarray, N: int, m: int, nodes: np.ndarray, out: np.ndarray) -> None:
    """Compiled body of :meth:`Orbit.states`: the degree-``m`` Lagrange polynomial of interval j = floor(tau)
    (at most N - 1) through the node rows ``Y[(j m + i) mod N m]`` at s = tau - j, into ``out`` (len(tau), k).
    The weights are multiplied in the same order as the array form had them (the same values to the bit)."""
    nm = N * m
    for q in range(tau.size):
        j = min(int(tau[q]), N - 1)
        s = tau[q] - j
        for c in range(Y.shape[1]):
            out[q, c] = 0.0
        for i in range(m + 1):
            w = 1.0
            for k in range(m + 1):
                if k != i:
                    w *= (s - nodes[k]) * (1.0 / (nodes[i] - nodes[k]))
            row = (j * m + i) % nm
            for c in range(Y.shape[1]):
                out[q, c] += w * Y[row, c]


#: Serialises the first factorisation of an orbit's matrix (:meth:`Orbit._factor`) among the threads correcting
#: perturbed orbits from it.
_FACTOR_LOCK = threading.Lock()


@dataclass(frozen=True)
class Orbit:
    """One periodic orbit of the model at one speed, with its collocation polynomials (module docstring).

    Attributes
    ----------
    point : BranchPoint
        Speed [m/s], period [s], amplitudes, Floquet multipliers, stability.
    nodes : numpy.ndarray
        Node values (N m, 6) at tau = i/(N m) [rad, rad/s, rad, rad/s, m, m].
    intervals, degree : int
        The collocation mesh (N intervals of degree m).
    system : ModelSystem
        The model it solves (speed the parameter).
    outputs : numpy.ndarray
        (m, 6) output rows of the amplitudes (:func:`model_outputs`).
    hopf : HopfStart or None
        The Hopf point of its branch (None for an orbit corrected from another).
    folds : tuple of CycleEvent
        The folds its branch passed on the way from the Hopf point to it (:func:`orbit_at`; empty otherwise).
    """

    point: BranchPoint
    nodes: np.ndarray
    intervals: int
    degree: int
    system: OdeSystem
    outputs: np.ndarray
    hopf: HopfStart | None = None
    folds: tuple[CycleEvent, ...] = field(default=(), repr=False, compare=False)
    #: The orbits :meth:`corrected` gave, by the system's parameter row at this orbit's speed (not copied by
    #: :func:`dataclasses.replace`: a new orbit starts empty).
    _corrections: dict[Any, Orbit] = field(default_factory=dict, init=False, repr=False, compare=False)
    #: The factorisation of the bordered fixed-speed matrix at this orbit (:meth:`_factor`), made once.
    _factors: dict[str, Any] = field(default_factory=dict, init=False, repr=False, compare=False)

    def __getstate__(self) -> dict[str, Any]:
        """Pickled without the factorisation (a SuperLU object does not pickle; the copy makes its own)."""
        return {**self.__dict__, "_factors": {}}

    def __setstate__(self, state: dict[str, Any]) -> None:
        self.__dict__.update(state)

    @property
    def period(self) -> float:
        """T [s]."""
        return self.point.period

    def states(self, t: np.ndarray, phase: float = 0.0, outputs: np.ndarray | None = None) -> np.ndarray:
        """The periodic extension of the orbit at times ``t`` [s]: the collocation polynomials at
        tau = (t / T + ``phase``) mod 1, (len(t), 6) [state units]; with ``outputs`` (k, 6) the outputs
        instead, (len(t), k) [output units]."""
        N, m = self.intervals, self.degree
        Y = self.nodes if outputs is None else self.nodes @ np.atleast_2d(np.asarray(outputs, float)).T
        tau = np.mod(np.asarray(t, dtype=float).ravel() / self.period + phase, 1.0) * N
        out = np.empty((tau.size, Y.shape[1]))
        _lagrange_eval(tau, np.ascontiguousarray(Y, dtype=float), N, m, np.linspace(0.0, 1.0, m + 1), out)
        return out

    def refined(self, intervals: int) -> Orbit:
        """This orbit interpolated onto a mesh of ``intervals`` intervals (same degree) and corrected there
        (:meth:`corrected`), with its Floquet multipliers on that mesh."""
        m = self.degree
        tau = np.arange(intervals * m) / (intervals * m)
        start = replace(self, nodes=self.states(tau * self.period), intervals=int(intervals))
        return replace(start.corrected(self.system), hopf=self.hopf)

    def corrected(self, system: OdeSystem, multipliers: bool = True) -> Orbit:
        """The orbit of ``system`` (e.g. the model with perturbed coefficients) at the same speed, by Newton's
        method at fixed parameter from this orbit (period and node values as the start; phase condition
        against this orbit). Raises :class:`SingularJacobianError` when Newton fails. ``multipliers=False``
        skips the Floquet multipliers (reported empty, stability copied from this orbit).

        Remembered per system: a model (:class:`ModelSystem`, continued in speed, load or C_theta) whose parameter
        row at this speed equals one corrected before gets that orbit again (its right-hand side is the same
        function), so the predicted features and the limit cycle's band of one prediction share their 2p
        perturbed orbits."""
        key = None
        if isinstance(system, ModelSystem) and system.parameter in _DIRECT:
            key = (system.parameter, system.row(self.point.parameter).tobytes(), bool(multipliers))
            done = self._corrections.get(key)
            if done is not None:
                return done
        out = self._corrected(system, multipliers)
        if key is not None:
            self._corrections[key] = out
        return out

    def _factor(self) -> tuple[Any, np.ndarray]:
        """The sparse LU of the bordered collocation matrix K of :attr:`system` at this orbit, with the phase row
        against this orbit and the fixed-parameter row (the matrix of the first Newton iterate of
        :meth:`corrected` for this system), and that phase row; made once per orbit (a lock: the perturbed orbits
        are corrected on threads). Raises :class:`SingularJacobianError`."""
        with _FACTOR_LOCK:
            done = self._factors.get("bordered")
            if done is None:
                n = self.system.n
                mesh = _Mesh(n, self.intervals, self.degree)
                p, T = self.point.parameter, self.period
                col = _Collocation(self.system, mesh, T, max(abs(p), 1.0))
                e = np.zeros(mesh.size + 2)
                e[-1] = 1.0
                try:
                    lu, _, phase, _ = col.settle(np.concatenate([self.nodes.ravel(), [T, p]]), e)
                except _SingularError as exc:
                    raise SingularJacobianError(f"singular collocation Jacobian at p = {p:g}: {exc}") from exc
                done = self._factors["bordered"] = (lu, phase)
            return done

    def _chord(self, col: _Collocation, y0: np.ndarray, tol: float = 1e-10) -> np.ndarray | None:
        """The orbit of ``col``'s system at this orbit's parameter by chord iterations from ``y0`` (this orbit) on
        :meth:`_factor`: y <- y - K^-1 (R(y), g_phase(y), p(y) - p), R the collocation residual of that system,
        until the update's weighted norm is below ``tol`` (Newton's test in :meth:`_Collocation.newton`). None
        when an iteration shrinks the update by less than :data:`CHORD_RATE` (the systems differ too much for the
        shared matrix) or after :data:`CORRECTION_CHORD_ITER` iterations."""
        lu, phase = self._factor()
        size = col.mesh.size
        p = self.point.parameter
        w = col.weights
        y = y0.copy()
        last = math.inf
        for _ in range(CORRECTION_CHORD_ITER):
            r = np.concatenate([col.residual(y), [float(phase @ y[:size]), float(y[-1] - p)]])
            if not np.all(np.isfinite(r)):
                return None
            dy = lu.solve(r)
            y -= dy
            step = math.sqrt(float(np.sum(w * dy * dy)))
            if not math.isfinite(step) or step > CHORD_RATE * last:
                return None
            if step < tol:
                return y
            last = step
        return None

    def _corrected(self, system: OdeSystem, multipliers: bool) -> Orbit:
        n = system.n
        mesh = _Mesh(n, self.intervals, self.degree)
        p = self.point.parameter
        col = _Collocation(system, mesh, self.period, max(abs(p), 1.0))
        e = np.zeros(mesh.size + 2)
        e[-1] = 1.0
        y0 = np.concatenate([self.nodes.ravel(), [self.period, p]])
        try:
            # chord iterations on this orbit's matrix (one factorisation for every system corrected from it),
            # Newton's method when they do not contract
            y = self._chord(col, y0) if system is not self.system else None
            if y is None:
                y, _, _ = col.newton(y0, mesh.phase_row(self.nodes), e, lambda yy: float(yy[-1] - p), max_iter=12)
        except _SingularError as exc:
            raise SingularJacobianError(f"singular collocation Jacobian at p = {p:g}: {exc}") from exc
        except _NoConvergenceError as exc:
            raise SingularJacobianError(f"the corrected orbit at p = {p:g} did not converge") from exc
        U = y[:mesh.size].reshape(-1, n)
        amp = _amplitudes(mesh, U, self.outputs)
        if multipliers:
            mu = col.multipliers(y)
            stable = bool(np.all(np.abs(mu) < 1.0))
        else:
            mu, stable = np.zeros(0, dtype=complex), self.point.stable
        pt = BranchPoint(float(y[-1]), float(y[-2]),
                         {nm: float(a) for nm, a in zip(self.point.amplitudes, amp, strict=True)}, mu, stable)
        return Orbit(pt, U.copy(), self.intervals, self.degree, system, self.outputs, None)

    def newton_step(self, systems: Sequence[OdeSystem]) -> np.ndarray:
        """The amplitudes and period of the orbit of each of ``systems`` (e.g. the model with perturbed coefficients)
        at the same parameter after one Newton step from this orbit: the first iterate of :meth:`corrected`,
        y_k = y - K^-1 (R_k(y), g_phase, 0), K the bordered collocation Jacobian at this orbit with the phase row
        and the fixed-parameter row, R_k the collocation residual of system k. One factorisation serves every
        system. For a small change of the equations it agrees with :meth:`corrected` to second order in the
        change, so central differences of two opposite changes give the derivatives of :meth:`corrected`'s
        amplitudes and period (the linearisation of :func:`amplitude_band`).

        Returns
        -------
        numpy.ndarray
            (len(systems), outputs + 1): the amplitudes (order of ``point.amplitudes``) [output units] and the
            period [s] of each.

        Raises :class:`SingularJacobianError` when the bordered matrix is singular."""
        n = self.system.n
        mesh = _Mesh(n, self.intervals, self.degree)
        size = mesh.size
        p, T = self.point.parameter, self.period
        y = np.concatenate([self.nodes.ravel(), [T, p]])
        lu, phase = self._factor()
        Xc, Dc = mesh.at_gauss(self.nodes)
        X, D = Xc.reshape(-1, n), Dc.reshape(-1, n)
        rhs = np.zeros((size + 2, len(systems)))
        rhs[size] = float(phase @ y[:size])
        for k, s in enumerate(systems):
            rhs[:size, k] = (D - T * s.f(X, p)).ravel()
        dy = lu.solve(rhs)
        if not np.all(np.isfinite(dy)):
            raise SingularJacobianError(f"singular collocation Jacobian at p = {p:g}")
        out = np.empty((len(systems), self.outputs.shape[0] + 1))
        for k in range(len(systems)):
            U = self.nodes - dy[:size, k].reshape(-1, n)
            out[k, :-1] = _amplitudes(mesh, U, self.outputs)
            out[k, -1] = T - dy[size, k]
        return out

    def fold_shifts(self, systems: Sequence[OdeSystem]) -> np.ndarray:
        """First-order change of the parameter of this orbit, a fold of cycles, when the right-hand side changes
        from :attr:`system` to each of ``systems`` (e.g. the model with perturbed coefficients) [unit of p].

        At a fold the Jacobian of the collocation equations F(u, T, p) = 0 and the phase condition with respect
        to (u, T) is singular, with a left null vector psi; a change dF of the equations moves the fold by
        dp = -<psi, dF> / <psi, F_p> to first order (the implicit-function theorem on the fold's defining system,
        whose other terms are annihilated by psi). psi comes from one transposed solve with the bordered matrix
        of the continuation (last row the fold's tangent), dF = -T (f_k - f) at the Gauss points. Linear in the
        change: the central difference of two perturbed systems is the derivative of the fold.

        Raises :class:`SingularJacobianError` when the bordered matrix is singular (not a regular fold)."""
        n = self.system.n
        mesh = _Mesh(n, self.intervals, self.degree)
        size = mesh.size
        p, T = self.point.parameter, self.period
        col = _Collocation(self.system, mesh, T, max(abs(p), 1.0))
        y = np.concatenate([self.nodes.ravel(), [T, p]])
        w = col.weights
        # the fold's tangent (t_p ~ 0): first from a border along the orbit's own displacement (which the branch's
        # growth direction is not orthogonal to), then that tangent as the border, for a well-conditioned solve
        row = np.concatenate([(self.nodes - self.system.x_eq[None, :]).ravel(), [0.0, 0.0]]) * w
        try:
            for _ in range(2):
                lu, t_un, _, _ = col.settle(y, row)
                t = t_un / math.sqrt(float(np.sum(w * t_un * t_un)))
                row = w * t
            e = np.zeros(size + 2)
            e[-1] = 1.0
            psi = lu.solve(e, trans="T")[:size]
        except _SingularError as exc:
            raise SingularJacobianError(f"singular collocation Jacobian at the fold p = {p:g}: {exc}") from exc
        Xc, _ = mesh.at_gauss(self.nodes)
        X = Xc.reshape(-1, n)
        f0 = self.system.f(X, p)
        Fp = -T * self.system.dfdp(X, p).ravel()
        den = float(psi @ Fp)
        if not (math.isfinite(den) and den != 0.0):
            raise SingularJacobianError(f"the fold at p = {p:g} does not move with the parameter (<psi, F_p> = 0)")
        return np.array([float(psi @ (-T * (s.f(X, p) - f0).ravel())) / -den for s in systems])


#: Continuation settings of :func:`orbit_at` with ``fast``: a coarse mesh and long steps to reach the speed,
#: after which the orbit is corrected on the default mesh (the same orbit as the default settings give, to
#: Newton's tolerance).
FAST_CONTINUATION = {"intervals": 12, "step": 0.3, "max_step": 8.0}


def orbit_at(gear: Gear, speed: float, speed_range: tuple[float, float], *, variant: str | None = None,
             z_m: float | None = None, max_points: int = 200, max_seconds: float | None = None,
             fast: bool = False, **conditions: Any) -> Orbit | None:
    """The orbit of the limit-cycle branches at ``speed`` [m/s] (:func:`limit_cycle_at`, which gives its JSON
    shape), with its collocation polynomials; None when no branch reaches ``speed``.

    ``fast``: each branch is continued on the coarse mesh of :data:`FAST_CONTINUATION` and the orbit it lands on
    is then corrected at ``speed`` on the default mesh (60 intervals of degree 4), with its Floquet multipliers
    there: the same orbit as without (up to a time shift), several times faster.

    Parameters
    ----------
    gear : Gear
        The gear.
    speed : float
        The speed [m/s].
    speed_range : (float, float)
        Speeds searched for Hopf points [m/s]; must contain ``speed``.
    variant : str, optional
        Model variant.
    z_m : float, optional
        Vibrometer spot [m] for the ``velocity`` amplitude; default the gear's ``[bench]`` z_m.
    max_points : int
        Orbits per branch at most.
    max_seconds : float, optional
        Wall-time budget [s].
    fast : bool
        Coarse continuation, then the correction on the default mesh.
    **conditions
        Fixed conditions and overrides (load, strut_outer_length, gear keys) [SI].
    """
    from calibration.hopf import critical_speeds

    lo, hi = (float(v) for v in speed_range)
    if not lo <= speed <= hi:
        raise ConditionError(f"speed {speed:g} m/s lies outside the range [{lo:g}, {hi:g}] m/s", field="speed")
    system = ModelSystem(gear, "speed", variant, **conditions)
    if z_m is None:
        z_m = gear.bench.get("z_m") if gear.bench else None
    C, names = model_outputs(z_m)
    settings = dict(FAST_CONTINUATION) if fast else {}
    found = []
    t0 = time.perf_counter()
    for c in sorted(critical_speeds(gear, (lo, hi), variant=variant, **conditions), key=lambda c: abs(c.value - speed)):
        try:
            hs = hopf_start(system, c.value, l1=float(c.first_lyapunov), slope=c.slope,
                            omega=2 * math.pi * c.frequency_hz, label=c.label, A=system.linear(c.value))
        except SingularJacobianError:
            continue
        if hs.parameter == speed:
            continue
        left = None if max_seconds is None else max_seconds - (time.perf_counter() - t0)
        # the range ends at ``speed`` on its side of the Hopf point: the branch lands there when it first gets
        # there, whichever way it starts and however often it folds before
        rng = (lo, speed) if speed > hs.parameter else (speed, hi)
        try:
            b = continue_cycles(system, hs, rng, outputs=C, output_names=names, max_points=max_points,
                                max_seconds=left, keep_orbits=True, multipliers=not fast, **settings)
        except SingularJacobianError:      # a degenerate Hopf point starts no branch: try the next one
            continue
        end = b.points[-1]
        if b.stop_reason == "range_end" and end.parameter == speed and len(b._orbits) == len(b.points):
            orbit = Orbit(end, b.orbit(-1), settings.get("intervals", 60), 4, system, C, hs)
            if fast:
                try:
                    orbit = orbit.refined(60)
                except SingularJacobianError:
                    continue
            found.append((b, replace(orbit, folds=tuple(b.folds))))
            if orbit.point.stable:
                break
    if not found:
        return None
    return next((o for _, o in found if o.point.stable), found[0][1])


def limit_cycle_at(gear: Gear, speed: float, speed_range: tuple[float, float], *, variant: str | None = None,
                   z_m: float | None = None, max_points: int = 200, max_seconds: float | None = None,
                   **conditions: Any) -> dict[str, Any] | None:
    """The limit cycle the branches predict at ``speed`` [m/s], for a condition where straight rolling shimmies.

    The branch of every Hopf point in ``speed_range`` [m/s], nearest first, is continued over ``speed_range`` cut
    at ``speed`` (the branch lands on it when it gets there, :func:`continue_cycles`): directly when its small
    cycle lies on the side of ``speed``, after its fold when the Hopf point is subcritical and the small cycle
    lies on the other side (the large stable cycle past a subcritical Hopf point), or after a fold and a return.
    The first stable orbit found at ``speed`` is returned, with the branch's Hopf point, or the orbit of the
    nearest Hopf point when none is stable there.

    Parameters
    ----------
    gear : Gear
        The gear.
    speed : float
        The speed [m/s].
    speed_range : (float, float)
        Speeds searched for Hopf points [m/s]; must contain ``speed``.
    variant : str, optional
        Model variant.
    z_m : float, optional
        Vibrometer spot [m] for the ``velocity`` amplitude; default the gear's ``[bench]`` z_m.
    max_points : int
        Orbits per branch at most.
    max_seconds : float, optional
        Wall-time budget [s].
    **conditions
        Fixed conditions and overrides (load, strut_outer_length, gear keys) [SI].

    Returns
    -------
    dict or None
        ``speed``, ``amplitudes`` (theta [rad], phi [rad], velocity [m/s]), ``frequency_hz`` [Hz], ``period``
        [s], ``stable``, ``hopf`` (its Hopf point); None when no branch reaches ``speed``.
    """
    orbit = orbit_at(gear, speed, speed_range, variant=variant, z_m=z_m, max_points=max_points,
                     max_seconds=max_seconds, **conditions)
    return None if orbit is None else orbit_summary(orbit)


def orbit_summary(orbit: Orbit) -> dict[str, Any]:
    """The JSON shape of :func:`limit_cycle_at` for an :class:`Orbit` ``orbit``: speed [m/s], amplitudes
    (theta [rad], phi [rad], velocity [m/s]), frequency [Hz], period [s], stability, its Hopf point."""
    pt = orbit.point
    return {"speed": pt.parameter, "amplitudes": dict(pt.amplitudes), "frequency_hz": 1.0 / pt.period,
            "period": pt.period, "stable": pt.stable, "hopf": orbit.hopf.to_dict() if orbit.hopf else None}


#: Step in the fitted (logarithmic) coordinates of the band's central differences [-].
BAND_STEP = 1e-3
#: An orbit closer to its branch's Hopf point or to one of its folds than this many standard deviations of that
#: point's speed gets no band [-].
BAND_EXCLUSION = 2.0
#: Largest relative difference between the standard deviations at :data:`BAND_STEP` and at a tenth of it for an
#: orbit's band to be served [-].
BAND_STEP_AGREEMENT = 0.1


def diagram_band(gear: Gear, cal: Any, diagram: LimitCycleDiagram, *, z_m: float | None = None,
                 max_points: int = 200, hopf_samples: int = 200, max_seconds: float | None = None,
                 **conditions: Any) -> list[dict[str, Any]]:
    """Standard deviations of each branch's Hopf speed and fold speed under a calibration's covariance.

    The linearisation of the critical speed (:mod:`calibration.predict`): sigma = sqrt(g^T Sigma g), with g the
    derivative with respect to the fitted internal parameters (ln theta for positive ones) by central differences
    of step :data:`BAND_STEP`, Sigma the calibration's covariance. For each perturbed coefficient set the Hopf
    point is solved again (:func:`calibration.hopf.critical_values`, the crossing nearest the branch's with the
    same direction; one search serves every branch) and, when the branch folds, its branch is continued again to
    the first fold. Within ``max_seconds`` the Hopf searches come first, then the branches that fold share the
    time left equally (time a branch leaves unused passes to the next); what is not reached has no standard
    deviation and ``note`` says "the band's share of the budget (... s) ran out".

    Parameters
    ----------
    gear : Gear
        The gear.
    cal : CalibrationResult
        The calibration (:class:`calibration.fit.CalibrationResult`): point values and covariance.
    diagram : LimitCycleDiagram
        The diagram at the point values (:func:`limit_cycles` with the calibrated overrides).
    z_m : float, optional
        Vibrometer spot [m] (as for the diagram).
    max_points : int
        Orbits per re-continued branch at most.
    hopf_samples : int
        Samples of each Hopf-point search.
    max_seconds : float, optional
        Wall-time budget [s] of the whole band.
    **conditions
        The fixed conditions of the diagram (without the calibrated coefficients) [SI].

    Returns
    -------
    list of dict
        Per branch: ``hopf_std`` [m/s] and ``fold_std`` [m/s] (None without a fold), ``method`` ``linearised``,
        ``note`` (why a std is None, else None); the stds None when the calibration has no covariance.
    """
    from calibration.hopf import critical_values

    t0 = time.perf_counter()
    perturbed = _perturbed_conditions(cal, conditions)
    out: list[dict[str, Any]] = [{"hopf_std": None, "fold_std": None, "method": "linearised", "note": None}
                                 for _ in diagram.branches]
    if perturbed is None:
        for o in out:
            o["note"] = NO_COVARIANCE
        return out
    overs, cov = perturbed
    ran_out = f"the band's share of the budget ({max_seconds:.3g} s) ran out" if max_seconds is not None else ""

    def late(deadline: float | None) -> bool:
        return deadline is not None and time.perf_counter() > deadline

    lo, hi = diagram.value_range
    end = None if max_seconds is None else t0 + max_seconds
    # 1. the perturbed Hopf points, +step then -step in each coefficient: one search for every branch
    models = []
    for over in overs:
        if late(end):
            for o in out:
                o["note"] = f"{ran_out} in the Hopf points' search: no band of the Hopf and fold speeds"
            return out
        found = critical_values(gear, diagram.parameter, (lo, hi), variant=cal.variant, samples=hopf_samples,
                                **over)
        models.append((ModelSystem(gear, diagram.parameter, cal.variant, **over), found))
    C, out_names = model_outputs(z_m)
    folding = [k for k, b in enumerate(diagram.branches) if b.folds]
    for k, b in enumerate(diagram.branches):
        hopfs = []
        for _, found in models:
            same = [c for c in found if (c.slope > 0) == (b.hopf.slope > 0)]
            hopfs.append(min(same, key=lambda c: abs(c.value - b.hopf.parameter)) if same else None)
        gh = np.array([math.nan if hp is None or hm is None else (hp.value - hm.value) / (2 * BAND_STEP)
                       for hp, hm in zip(hopfs[0::2], hopfs[1::2], strict=True)])
        if np.all(np.isfinite(gh)):
            out[k]["hopf_std"] = float(math.sqrt(max(gh @ cov @ gh, 0.0)))
        if k not in folding:
            continue
        # 2. the perturbed folds: this branch's share of the time left
        i = folding.index(k)
        deadline = None if end is None else time.perf_counter() + (end - time.perf_counter()) / (len(folding) - i)
        folds: list[float | None] = []
        for (system, _), c in zip(models, hopfs, strict=True):
            if late(deadline):
                break
            fold = None
            if c is not None:
                try:
                    hs = hopf_start(system, c.value, l1=float(c.first_lyapunov), slope=c.slope,
                                    omega=2 * math.pi * c.frequency_hz, label=c.label, A=system.linear(c.value))
                    nb = continue_cycles(system, hs, (lo, hi), outputs=C, output_names=out_names,
                                         max_points=max_points, stop_at_fold=True,
                                         max_seconds=None if deadline is None else deadline - time.perf_counter())
                    fold = nb.folds[0].parameter if nb.folds else None
                except SingularJacobianError:     # a perturbed branch that does not start: no fold band
                    fold = None
            folds.append(fold)
        if len(folds) < len(models) or late(deadline):
            out[k]["note"] = f"{ran_out} in the perturbed branches: no band of the fold speed"
            continue
        if any(f is None for f in folds):
            out[k]["note"] = "a perturbed branch did not reach its fold: no band of the fold speed"
            continue
        gf = np.array([(fp - fm) / (2 * BAND_STEP) for fp, fm in zip(folds[0::2], folds[1::2], strict=True)])
        out[k]["fold_std"] = float(math.sqrt(max(gf @ cov @ gf, 0.0)))
    return out


def _sigma(values: np.ndarray, step: float, cov: np.ndarray) -> np.ndarray:
    """sqrt(g^T Sigma g) of every column of ``values`` (2p rows: +step then -step in each coefficient in turn),
    g the central difference of step ``step`` [column units]."""
    J = (values[0::2] - values[1::2]) / (2 * step)
    return np.sqrt(np.maximum(np.einsum("ji,jk,ki->i", J, cov, J), 0.0))


def _step_disagreement(sd: np.ndarray, sd_small: np.ndarray, names: Sequence[str], values: np.ndarray
                       ) -> str | None:
    """Why the band of an orbit is refused when its standard deviations at :data:`BAND_STEP` (``sd``) and a tenth
    of it (``sd_small``) differ by more than :data:`BAND_STEP_AGREEMENT` (relative) for an output of ``names``
    (amplitudes then the period, ``values``); None when they agree."""
    for name, a, b, v in zip(names, sd, sd_small, values, strict=True):
        if not (math.isfinite(a) and math.isfinite(b)) or abs(a - b) > BAND_STEP_AGREEMENT * max(a, b) + 1e-12 * abs(v):
            return (f"the standard deviation depends on the difference step ({name} {a:.3g} at step {BAND_STEP:g}, "
                    f"{b:.3g} at {BAND_STEP / 10:g}): the linearised band does not hold")
    return None


def _hopf_std(hopf: HopfStart, centre: Any, systems: Sequence[Any], cov: np.ndarray) -> float | None:
    """Standard deviation of the speed of the Hopf point ``hopf`` of ``centre`` [unit of p] under the models
    ``systems`` (:func:`_perturbed_systems`, step :data:`BAND_STEP`), to first order without a new search:
    d lambda = w^H dA q / (w^H q) (eigenvalue perturbation, q and w the right and left critical eigenvectors of
    the straight-rolling Jacobian A at p_c, dA = A_k - A), dp_c = -Re d lambda / (d Re lambda / dp); sigma =
    sqrt(g^T Sigma g) with g the central difference of dp_c. None when it is not defined (no Jacobian, a
    defective pair, zero slope)."""
    p = hopf.parameter
    if not (hasattr(centre, "linear") and math.isfinite(hopf.slope) and hopf.slope != 0.0):
        return None
    A = centre.linear(p)
    q = np.asarray(hopf.q, dtype=complex)
    lam = complex(np.vdot(q, A @ q) / np.vdot(q, q))
    mu, V = np.linalg.eig(A.T)                        # A^T w = conj(lambda) w: w^H A = lambda w^H
    w = V[:, int(np.argmin(np.abs(mu - lam.conjugate())))]
    den = complex(np.vdot(w, q))
    if abs(den) < 1e-12 * np.linalg.norm(w) * np.linalg.norm(q):
        return None
    dp = np.array([-(complex(np.vdot(w, (s.linear(p) - A) @ q)) / den).real / hopf.slope for s in systems])
    sd = _sigma(dp[:, None], BAND_STEP, cov)[0]
    return float(sd) if math.isfinite(sd) else None


def _exclusions(hopf: HopfStart | None, folds: Sequence[CycleEvent], centre: Any, systems: Sequence[Any],
                cov: np.ndarray, unit: str) -> tuple[list[tuple[str, float, float]], list[str]]:
    """The points near which an orbit gets no band: (what, speed, standard deviation of its speed) of the Hopf
    point (:func:`_hopf_std`) and of every fold (:meth:`Orbit.fold_shifts`), and notes on those whose standard
    deviation is unknown (orbits near them are not excluded)."""
    out, notes = [], []
    if hopf is not None:
        sd = _hopf_std(hopf, centre, systems, cov)
        if sd is None:
            notes.append(f"the Hopf speed's standard deviation is not known: orbits near {hopf.parameter:.6g} {unit} "
                         "are checked by the difference step only")
        else:
            out.append(("the Hopf point", hopf.parameter, sd))
    for f in folds:
        try:
            if f.orbit is None:
                raise SingularJacobianError("no fold orbit")
            shifts = f.orbit.fold_shifts(systems)
            sd = float(_sigma(shifts[:, None], BAND_STEP, cov)[0])
            out.append(("the fold", f.parameter, sd))
        except SingularJacobianError:
            notes.append(f"the fold at {f.parameter:.6g} {unit} is not regular: orbits near it are checked by the "
                         "difference step only")
    return out, notes


def _excluded(p: float, exclusions: Sequence[tuple[str, float, float]], unit: str) -> str | None:
    """Why the orbit at ``p`` gets no band (within :data:`BAND_EXCLUSION` std of one of ``exclusions``), else
    None."""
    for what, at, sd in exclusions:
        if abs(p - at) < BAND_EXCLUSION * sd:
            return (f"within {BAND_EXCLUSION:g} std of {what} ({at:.6g} +- {sd:.3g} {unit}): the linearised band "
                    "does not hold")
    return None


def amplitude_band(gear: Gear, cal: Any, speed: float, speed_range: tuple[float, float], *,
                   z_m: float | None = None, orbit: Orbit | None = None, diagram: LimitCycleDiagram | None = None,
                   hysteresis: bool = True, max_points: int = 200, hopf_samples: int = 200,
                   **conditions: Any) -> dict[str, Any] | None:
    """The limit cycle at ``speed`` [m/s] under a calibration: its amplitudes, period and the hysteresis speed, each
    with its standard deviation from the calibration's covariance, by linearisation.

    Linearisation as for the critical speed (:mod:`calibration.predict`) and :func:`diagram_band`: sigma =
    sqrt(g^T Sigma g), g the derivative with respect to the fitted internal parameters (ln theta for positive ones)
    by central differences of step :data:`BAND_STEP`, Sigma the calibration's covariance. For each perturbed
    coefficient set the orbit at ``speed`` is corrected by Newton's method from the point values' orbit
    (:meth:`Orbit.corrected`, no continuation), which gives the derivatives of the amplitudes of theta [rad], phi
    [rad] and the vibrometer velocity [m/s] and of the period [s]; the hysteresis speed's derivative is that of
    its fold (:meth:`Orbit.fold_shifts`: one adjoint solve at the fold, no continuation either).

    The linearisation holds while the perturbed orbit stays on the same smooth piece of the branch: near the Hopf
    point and a fold the amplitude varies as the square root of the distance to it and its derivative grows without
    bound. So the amplitude band is refused (stds None, ``note`` says why), as in :func:`branch_band`, within
    :data:`BAND_EXCLUSION` standard deviations of the Hopf speed (:func:`_hopf_std`) or of a fold the branch passed
    (``orbit.folds``, and the hysteresis fold; :meth:`Orbit.fold_shifts`), and when the standard deviations at
    :data:`BAND_STEP` and at a tenth of it (one Newton step, :meth:`Orbit.newton_step`, which agrees with the
    corrected orbit to second order in that step) differ by more than :data:`BAND_STEP_AGREEMENT`.

    Parameters
    ----------
    gear : Gear
        The gear.
    cal : CalibrationResult
        The calibration (:class:`calibration.fit.CalibrationResult`): point values, covariance, variant.
    speed : float
        The speed [m/s].
    speed_range : (float, float)
        Speeds of the branches [m/s] (Hopf points searched there, :func:`orbit_at`); must contain ``speed``.
    z_m : float, optional
        Vibrometer spot [m] for the ``velocity`` amplitude; default the gear's ``[bench]`` z_m.
    orbit : Orbit, optional
        The orbit at ``speed`` at the point values (:func:`orbit_at` with the calibrated overrides); default
        computed.
    diagram : LimitCycleDiagram, optional
        The diagram over ``speed_range`` at the point values (:func:`limit_cycles` with the calibrated overrides),
        whose hysteresis speed is banded; default computed when ``hysteresis``.
    hysteresis : bool
        Band the hysteresis speed too.
    max_points : int
        Orbits per branch at most.
    hopf_samples : int
        Samples of the diagram's Hopf-point search.
    **conditions
        The fixed conditions (load, strut_outer_length, pressures, gear keys) without the calibrated coefficients
        [SI].

    Returns
    -------
    dict or None
        ``speed`` [m/s], ``amplitudes`` and ``amplitude_std`` (theta [rad], phi [rad], velocity [m/s]), ``period``
        and ``period_std`` [s], ``frequency_hz`` and ``frequency_std`` [Hz], ``stable``, ``hopf`` (the branch's
        Hopf point), ``hysteresis_speed`` and ``hysteresis_speed_std`` [m/s] (None without one),
        ``hysteresis_reason``, ``method`` (``linearised``) and ``note`` (why a std is None); None when no branch
        reaches ``speed``. Every std is None when the calibration has no covariance.
    """
    from calibration.bench import calibrated_overrides

    over = {**conditions, **calibrated_overrides(cal.values())}
    if orbit is None:
        orbit = orbit_at(gear, speed, speed_range, variant=cal.variant, z_m=z_m, max_points=max_points, fast=True,
                         **over)
    if orbit is None:
        return None
    pt = orbit.point
    out: dict[str, Any] = {
        "speed": pt.parameter, "amplitudes": dict(pt.amplitudes), "amplitude_std": dict.fromkeys(pt.amplitudes),
        "period": pt.period, "period_std": None, "frequency_hz": 1.0 / pt.period, "frequency_std": None,
        "stable": pt.stable, "hopf": orbit.hopf.to_dict() if orbit.hopf else None, "hysteresis_speed": None,
        "hysteresis_speed_std": None, "hysteresis_reason": None, "method": "linearised", "note": None}
    fold = None
    if hysteresis:
        if diagram is None:
            try:
                diagram = limit_cycles(gear, speed_range, variant=cal.variant, z_m=z_m, max_points=max_points,
                                       hopf_samples=hopf_samples, **over)
            except CycleError as exc:
                diagram = None
                out["hysteresis_reason"] = str(exc)
        if diagram is not None:
            out["hysteresis_speed"] = diagram.hysteresis_speed
            out["hysteresis_reason"] = diagram.hysteresis_reason
            fold = next((b.hysteresis_fold for b in diagram.branches if b.hysteresis_speed is not None), None)
    perturbed = _perturbed_systems(gear, cal, "speed", conditions)
    if perturbed is None:
        out["note"] = NO_COVARIANCE
        return out
    systems, cov = perturbed
    keys = list(pt.amplitudes)
    folds = list(orbit.folds) + ([fold] if fold is not None and fold.orbit is not None
                                 and all(f.parameter != fold.parameter for f in orbit.folds) else [])
    exclusions, notes = _exclusions(orbit.hopf, folds, orbit.system, systems, cov, "m/s")
    refused = _excluded(pt.parameter, exclusions, "m/s")
    if refused is None:
        row0 = orbit.system.row(pt.parameter)
        vals = np.empty((len(systems), len(keys) + 1))
        try:
            for k, system in enumerate(systems):
                if np.array_equal(system.row(pt.parameter), row0):     # a coefficient the model does not use (q)
                    vals[k] = [pt.amplitudes[n] for n in keys] + [pt.period]
                    continue
                o = orbit.corrected(system, multipliers=False)
                vals[k] = [o.point.amplitudes[n] for n in keys] + [o.point.period]
            small, _ = _perturbed_systems(gear, cal, "speed", conditions, step=BAND_STEP / 10)
            sd = _sigma(vals, BAND_STEP, cov)
            refused = _step_disagreement(sd, _sigma(orbit.newton_step(small), BAND_STEP / 10, cov),
                                         [*keys, "period"], vals[0])
        except SingularJacobianError as exc:
            refused = f"a perturbed orbit did not converge ({exc}): no amplitude band"
    if refused is None:
        out["amplitude_std"] = {n: float(v) for n, v in zip(keys, sd[:-1], strict=True)}
        out["period_std"] = float(sd[-1])
        out["frequency_std"] = float(sd[-1] / pt.period ** 2)
    else:
        notes.insert(0, refused)
    if fold is not None and fold.orbit is not None:
        try:
            shifts = fold.orbit.fold_shifts(systems)
            out["hysteresis_speed_std"] = float(_sigma(shifts[:, None], BAND_STEP, cov)[0])
        except SingularJacobianError as exc:
            notes.append(f"the hysteresis fold is not regular ({exc}): no band of the hysteresis speed")
    out["note"] = "; ".join(notes) or None
    return out


#: The note of a band without standard deviations: the calibration has no covariance.
NO_COVARIANCE = "the calibration has no covariance: no standard deviations"


def _perturbed_conditions(cal: Any, conditions: dict[str, Any], step: float = BAND_STEP
                          ) -> tuple[list[dict[str, Any]], np.ndarray] | None:
    """The model conditions of the band's 2p central differences, +``step`` then -``step`` in each fitted internal
    coefficient (ln theta for positive ones) in turn (``conditions`` with the calibrated overrides), and the
    calibration's covariance of those coefficients; None without a (finite) covariance."""
    from calibration.bench import calibrated_overrides

    names = list(cal.parameters)
    cov = cal.log_covariance()
    if cov is None or not np.all(np.isfinite(cov)) or not names:
        return None
    logs = [cal.parameters[n].log for n in names]
    centre = np.array([math.log(cal.parameters[n].value) if lg else cal.parameters[n].value
                       for n, lg in zip(names, logs, strict=True)])
    out = []
    for j in range(len(names)):
        for sign in (1.0, -1.0):
            x = centre.copy()
            x[j] += sign * step
            theta = dict(cal.fixed)
            theta.update({n: (math.exp(v) if lg else v) for n, lg, v in zip(names, logs, x, strict=True)})
            out.append({**conditions, **calibrated_overrides(theta)})
    return out, cov


def _perturbed_systems(gear: Gear, cal: Any, parameter: str, conditions: dict[str, Any], step: float = BAND_STEP
                       ) -> tuple[list[ModelSystem], np.ndarray] | None:
    """The 2p models of :func:`_perturbed_conditions`, continued in ``parameter``, and the covariance; None
    without a (finite) covariance."""
    perturbed = _perturbed_conditions(cal, conditions, step)
    if perturbed is None:
        return None
    overs, cov = perturbed
    return [ModelSystem(gear, parameter, cal.variant, **over) for over in overs], cov


def _no_band(note: str | None) -> dict[str, Any]:
    """An orbit's entry of :func:`branch_band` without a band, and why."""
    return {"amplitude_std": None, "period_std": None, "frequency_std": None, "amplitude_note": note}


def branch_band(gear: Gear, cal: Any, diagram: LimitCycleDiagram, *, max_seconds: float | None = None,
                **conditions: Any) -> list[dict[str, Any]]:
    """The standard deviations of the amplitudes and the period of every orbit of every branch of ``diagram``
    under a calibration's covariance, by the linearisation of :func:`amplitude_band`.

    sigma = sqrt(g^T Sigma g) with g the central difference (step :data:`BAND_STEP` in the fitted internal
    coefficients) of the orbit's amplitudes and period and Sigma the calibration's covariance, as in
    :func:`amplitude_band`; each perturbed orbit is one Newton step from the branch's orbit at its speed
    (:meth:`Orbit.newton_step`: one factorisation per orbit for all 2p perturbed models, instead of a Newton
    solve per model), which gives the same derivatives to second order in the step.

    Where it does not hold, an orbit gets no band (its stds None, ``amplitude_note`` says why):

    - within :data:`BAND_EXCLUSION` standard deviations of the branch's Hopf speed (:func:`_hopf_std`, the
      eigenvalue perturbation at the Hopf point) or of one of its folds (:meth:`Orbit.fold_shifts`): there the
      amplitude varies as the square root of the distance to that point, which the coefficients' spread moves by
      more than the distance, so no linearisation over that spread holds (and, ever closer to the point, the
      perturbed orbit moves by more than its own size and the central difference collapses: the std depends on the
      step);
    - when the standard deviations at :data:`BAND_STEP` and at a tenth of it differ by more than
      :data:`BAND_STEP_AGREEMENT` (relative, any amplitude or the period). This is the cheap, direct test of the
      central difference: the Newton step is linear in the change of the equations but the amplitude is not, so
      a difference that depends on its step is not a derivative. It costs 2p more right-hand sides on the same
      factorisation (a check of the amplitude change alone against the amplitude would cost nothing but would
      not catch a difference dominated by curvature at small amplitude change).

    The orbits of a branch share the wall time equally with the branches after it (what a branch leaves unused
    passes on); the orbits not reached get no band (``amplitude_note``, and the branch's ``note``: "the band's
    share of the budget (... s) ran out").

    Parameters
    ----------
    gear : Gear
        The gear.
    cal : CalibrationResult
        The calibration (:class:`calibration.fit.CalibrationResult`): point values, covariance, variant.
    diagram : LimitCycleDiagram
        The diagram at the point values (:func:`limit_cycles` with the calibrated overrides and
        ``keep_orbits=True``).
    max_seconds : float, optional
        Wall-time budget [s] of the whole band.
    **conditions
        The fixed conditions of the diagram without the calibrated coefficients [SI].

    Returns
    -------
    list of dict
        Per branch: ``points``, per orbit ``amplitude_std`` (theta [rad], phi [rad], velocity [m/s]) or None,
        ``period_std`` [s] and ``frequency_std`` [Hz] or None, ``amplitude_note`` (why they are None, else None);
        ``exclusions`` ([what, speed, std] of the Hopf point and the folds [unit of the parameter]); ``method``
        ``linearised``; ``note`` (why some or all orbits have no band, else None).

    Raises
    ------
    CycleError
        A branch with points but without its orbits (the diagram was computed without ``keep_orbits``).
    """
    from calibration.bench import calibrated_overrides

    t0 = time.perf_counter()
    perturbed = _perturbed_systems(gear, cal, diagram.parameter, conditions)
    out = [{"points": [_no_band(None)] * len(b.points), "exclusions": [], "method": "linearised", "note": None}
           for b in diagram.branches]
    if perturbed is None:
        for o, b in zip(out, diagram.branches, strict=True):
            o["note"] = NO_COVARIANCE
            o["points"] = [_no_band(NO_COVARIANCE) for _ in b.points]
        return out
    systems, cov = perturbed
    small, _ = _perturbed_systems(gear, cal, diagram.parameter, conditions, step=BAND_STEP / 10)
    centre = ModelSystem(gear, diagram.parameter, cal.variant, **{**conditions, **calibrated_overrides(cal.values())})
    C, _ = model_outputs(diagram.z_m)
    unit = diagram.unit
    ran_out = f"the band's share of the budget ({max_seconds:.3g} s) ran out" if max_seconds is not None else ""
    end = None if max_seconds is None else t0 + max_seconds
    for i, (b, o) in enumerate(zip(diagram.branches, out, strict=True)):
        if len(b._orbits) != len(b.points):
            raise CycleError("the branch band needs the branch's orbits: compute the diagram with keep_orbits=True")
        deadline = None if end is None else time.perf_counter() + (end - time.perf_counter()) / (len(out) - i)
        notes: list[str] = []
        exclusions, notes = _exclusions(b.hopf, b.folds, centre, systems, cov, unit) if b.points else ([], [])
        o["exclusions"] = [list(e) for e in exclusions]
        failed, near, stepped = [], 0, 0
        for k, pt in enumerate(b.points):
            if deadline is not None and time.perf_counter() > deadline:
                o["points"][k:] = [_no_band(f"{ran_out} before this orbit")] * (len(b.points) - k)
                notes.insert(0, f"{ran_out} at the orbit at {pt.parameter:.6g} {unit}: no band from there on")
                break
            why = _excluded(pt.parameter, exclusions, unit)
            if why is not None:
                o["points"][k] = _no_band(why)
                near += 1
                continue
            nodes = b.orbit(k)
            orbit = Orbit(pt, nodes, nodes.shape[0] // b.degree, b.degree, centre, C, b.hopf)
            try:
                vals = orbit.newton_step(systems + small)
            except SingularJacobianError:
                failed.append(pt.parameter)
                o["points"][k] = _no_band("singular collocation Jacobian: no band")
                continue
            sd = _sigma(vals[:len(systems)], BAND_STEP, cov)
            why = _step_disagreement(sd, _sigma(vals[len(systems):], BAND_STEP / 10, cov), [*pt.amplitudes, "period"],
                                     vals[0])
            if why is not None:
                o["points"][k] = _no_band(why)
                stepped += 1
                continue
            o["points"][k] = {"amplitude_std": {n: float(v) for n, v in zip(pt.amplitudes, sd[:-1], strict=True)},
                              "period_std": float(sd[-1]), "frequency_std": float(sd[-1] / pt.period ** 2),
                              "amplitude_note": None}
        if near:
            notes.append(f"{near} orbit(s) within {BAND_EXCLUSION:g} std of the Hopf point or a fold: no band there "
                         "(the linearised band does not hold)")
        if stepped:
            notes.append(f"{stepped} orbit(s) whose standard deviation depends on the difference step: no band there")
        if failed:
            notes.append(f"singular collocation Jacobian at {len(failed)} orbit(s) (first at {failed[0]:.6g} "
                         f"{unit}): no band there")
        o["note"] = "; ".join(notes) or None
    return out

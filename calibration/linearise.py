"""Statistical (Gaussian-equivalent) linearisation of the shimmy model under the rim disturbance.

The bench forward model (BENCH.md section 4) predicts the expected Welch spectrum of the *linear* model,
A = the Jacobian at straight rolling (MODEL.md section 7), while records come from the *nonlinear* model
(MODEL.md section 3; BENCH.md section 7). At bench amplitudes (theta_rms ~ 6 mrad, slip ~ 0.3 deg at
5 m/s) the sine-law aligning moment (Eq. 5) softens and the side force (Eq. 7) saturates, which biases
the linear prediction (BENCH.md sections 8.3, 10.1: f_d -0.013 Hz, A_d -1.6 % at 5 m/s).

This module replaces A by the equivalent linear matrix of statistical linearisation (Roberts & Spanos,
*Random Vibration and Statistical Linearization*, Wiley 1990 / Dover 2003, chapters 5-6): for the system
x' = f(x) + B w(t) with w white, E[w(t) w(t+tau)] = W delta(tau) (BENCH.md section 2: B = (0,0,0,0,1,1)^T,
W = S_w/2 = q V/2), and a zero-mean Gaussian response x ~ N(0, P),

    A_eq = E[ df/dx (x) ]                                   (Atalik-Utku form, R&S section 6.3)
    A_eq P + P A_eq^T + W B B^T = 0                          (stationary covariance, R&S section 5.3)

iterated to self-consistency from P_0 of the Jacobian. The expectation is taken of the Jacobian of the
model's own right-hand side (:func:`calibration.model.rhs`), so every nonlinear term is included (tyre
force Eq. 7, aligning moment Eq. 5, load transfer Eq. 6 with the load-dependent h_i and sigma_i of
Eqs. 11-12, the lever arms a_L, a_R, the trigonometry of psi and phi): evaluated as

    A_eq = J + sum_i w_i [J_fd(x_i) - J_fd(0)],   x_i = D U Lambda^(1/2) z_i

with J the analytic Jacobian (so A_eq = J exactly at vanishing intensity), J_fd a central difference, z_i
the nodes of a tensor Gauss-Hermite rule (probabilists', ``nodes`` points per dimension) in the
non-degenerate principal directions of the correlation matrix D^-1 P D^-1 = U Lambda U^T. For the
symmetric bench (p_L = p_R) the antisymmetric tyre mode Delta_L - Delta_R is not excited, so P has rank 5.

The bench forward model takes A_eq in place of J with ``linearisation="statistical"``
(:func:`calibration.bench.predict_channels`, :func:`calibration.bench.linear_system`).

Assumptions and limits:

- Zero mean. Straight rolling is an exact equilibrium and variant ``paper`` with p_L = p_R is symmetric
  under (theta, phi, Delta_L, Delta_R) -> (-theta, -phi, -Delta_R, -Delta_L) (MODEL.md section 1), as is
  the disturbance; the stationary mean is then zero. Gradients of quadratic terms (load transfer times
  deflection) average to zero under a zero-mean Gaussian; their second-order effect through the
  non-Gaussian response is not captured.
- The stable branch only. If the Jacobian at straight rolling is unstable the condition is returned
  unconverged (the forward model uses its limit-cycle branch there, BENCH.md section 4). Approaching the
  Hopf point from the stable side the linear variance grows as 1/|zeta|; the iteration then needs more
  steps (it is under-relaxed) and the Gaussian assumption degrades
  (the response becomes a noisy limit cycle with a non-Gaussian amplitude density), see BENCH.md
  section 10.2.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from calibration.model import DISTURBANCE_INPUT, IDX, ModelParameters, jacobian, jacobian_fd

#: Gauss-Hermite points per principal direction (3: E[df/dx] exact for polynomial f up to degree 6 in each direction).
DEFAULT_NODES = 3
#: Convergence tolerance on the relative change of A_eq between iterations [-].
DEFAULT_TOL = 1e-9
#: Floor of the change scale of an entry, relative to its row's largest (state-scaled) entry [-].
CHANGE_FLOOR = 1e-6
#: Maximum number of fixed-point iterations.
DEFAULT_MAX_ITER = 200
#: Principal directions with a correlation eigenvalue below this fraction of the largest are dropped [-].
RANK_TOL = 1e-12


@dataclass(frozen=True)
class Linearisation:
    """Result of :func:`statistical_linearisation` for N conditions.

    Attributes
    ----------
    matrix : numpy.ndarray
        A_eq, ``shape + (n, n)``, same convention and units as :func:`calibration.model.jacobian`
        [1/s and mixed SI units of dx/dt per x]. Equal to ``jacobian`` where not converged.
    covariance : numpy.ndarray
        Stationary response covariance P of A_eq, ``shape + (n, n)`` [state units squared]; NaN where the
        Jacobian is unstable or the iteration failed.
    jacobian : numpy.ndarray
        The linearisation at straight rolling, ``shape + (n, n)``.
    iterations : numpy.ndarray
        Fixed-point iterations done, ``shape`` (int).
    converged : numpy.ndarray
        ``shape`` bool: the relative change of A_eq fell below ``tol``.
    linear_stable : numpy.ndarray
        ``shape`` bool: the Jacobian at straight rolling is stable (the only branch linearised).
    change : numpy.ndarray
        ``shape``: last relative change of A_eq [-].
    """

    matrix: np.ndarray
    covariance: np.ndarray
    jacobian: np.ndarray
    iterations: np.ndarray
    converged: np.ndarray
    linear_stable: np.ndarray
    change: np.ndarray


def lyapunov_covariance(A: np.ndarray, intensity: Any, noise_input: np.ndarray = DISTURBANCE_INPUT) -> np.ndarray:
    """Stationary covariance P solving A P + P A^T + W B B^T = 0 (R&S section 5.3; BENCH.md section 7 step 2).

    Parameters
    ----------
    A : numpy.ndarray
        ``(..., n, n)`` stable system matrices [1/s and mixed].
    intensity : array_like
        Two-sided white-noise intensity W, E[w(t) w(t+tau)] = W delta(tau), broadcast over the leading
        dimensions [(m/s)^2 s]; BENCH.md section 2: W = q V / 2.
    noise_input : numpy.ndarray
        B, ``(n,)`` [-]; default the rim disturbance's :data:`calibration.model.DISTURBANCE_INPUT`.

    Returns
    -------
    numpy.ndarray
        ``(..., n, n)`` symmetric covariance [state units squared]; NaN for an unstable A.
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[-1]
    lead = A.shape[:-2]
    Af = A.reshape(-1, n, n)
    W = np.broadcast_to(np.asarray(intensity, dtype=float), lead).reshape(-1)
    b = np.asarray(noise_input, dtype=float).reshape(n, 1)
    BB = b @ b.T
    out = np.full_like(Af, np.nan)
    for k in range(Af.shape[0]):
        if np.max(np.linalg.eigvals(Af[k]).real) >= 0.0:
            continue
        S = scipy.linalg.solve_continuous_lyapunov(Af[k], -W[k] * BB)
        out[k] = 0.5 * (S + S.T)
    return out.reshape(*lead, n, n)


def gauss_hermite_nodes(P: np.ndarray, nodes: int = DEFAULT_NODES, rank_tol: float = RANK_TOL
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Tensor Gauss-Hermite rule for E[g(x)], x ~ N(0, P), in the non-degenerate principal directions.

    With D = sqrt(diag P) and the correlation matrix D^-1 P D^-1 = U Lambda U^T, x = D U_r Lambda_r^(1/2) z
    with z on the r-dimensional tensor grid of ``numpy.polynomial.hermite_e.hermegauss`` (weight
    exp(-z^2/2)), r = the eigenvalues above ``rank_tol`` times the largest. Exact for polynomial g of
    degree <= 2 nodes - 1 in each z.

    Parameters
    ----------
    P : numpy.ndarray
        ``(n, n)`` covariance [state units squared].
    nodes : int
        Points per direction.
    rank_tol : float
        Relative eigenvalue threshold [-].

    Returns
    -------
    (X, w) : tuple of numpy.ndarray
        Nodes ``(m, n)`` [state units] and weights ``(m,)`` summing to 1.
    """
    P = 0.5 * (np.asarray(P, dtype=float) + np.asarray(P, dtype=float).T)
    n = P.shape[0]
    d = np.sqrt(np.clip(np.diag(P), 0.0, None))
    scale = np.where(d > 0.0, d, 1.0)
    R = P / np.outer(scale, scale)
    lam, U = np.linalg.eigh(R)
    keep = lam > rank_tol * max(float(lam.max()), 0.0)
    if not np.any(keep):
        return np.zeros((1, n)), np.ones(1)
    L = (scale[:, None] * U[:, keep]) * np.sqrt(lam[keep])
    z1, w1 = np.polynomial.hermite_e.hermegauss(int(nodes))
    w1 = w1 / math.sqrt(2.0 * math.pi)
    r = L.shape[1]
    grids = np.meshgrid(*([z1] * r), indexing="ij")
    Z = np.stack([g.ravel() for g in grids], axis=1)
    wg = np.meshgrid(*([w1] * r), indexing="ij")
    w = np.prod(np.stack([g.ravel() for g in wg], axis=1), axis=1)
    return Z @ L.T, w


def equivalent_linear_iteration(J: np.ndarray, jacobian_at: Callable[[np.ndarray, np.ndarray], np.ndarray],
                                intensity: Any, noise_input: np.ndarray = DISTURBANCE_INPUT, *,
                                nodes: int = DEFAULT_NODES, tol: float = DEFAULT_TOL,
                                max_iter: int = DEFAULT_MAX_ITER) -> Linearisation:
    """Self-consistent Gaussian statistical linearisation of x' = f(x) + B w (R&S sections 6.3-6.4).

    Iterates A_{k+1} = E_{P_k}[df/dx], P_k from :func:`lyapunov_covariance` of A_k, from A_0 = J, until
    the largest change |A_{k+1} - A_k|_ij, in the state scales D = sqrt(diag P_0) (i.e. of D^-1 A D),
    relative to |(D^-1 J D)_ij| + CHANGE_FLOOR max_j |(D^-1 J D)_ij|, is <= tol (A is then the last iterate
    A_k, whose E_{P_k}[df/dx] differs from it by less than tol). When the change falls by less than half in an
    iteration (slow or oscillating: a strong nonlinearity, or near the Hopf point) the update is
    under-relaxed, A <- A + omega (A_new - A), omega halved down to 1/8; an update that would make A
    unstable is halved up to 6 more times before the condition is given up.

    Parameters
    ----------
    J : numpy.ndarray
        ``(N, n, n)`` Jacobians at x = 0 [1/s and mixed].
    jacobian_at : callable
        ``jacobian_at(X, owner)`` -> ``(m, n, n)`` Jacobians df/dx at the states ``X`` ``(m, n)`` of the
        conditions ``owner`` ``(m,)`` (int indices into N); must return ``J[owner]`` at X = 0.
    intensity : array_like
        Two-sided intensity W of w, ``(N,)`` or scalar [(m/s)^2 s].
    noise_input : numpy.ndarray
        B ``(n,)`` [-].
    nodes : int
        Gauss-Hermite points per principal direction (:func:`gauss_hermite_nodes`).
    tol : float
        Relative convergence tolerance [-].
    max_iter : int
        Iteration limit.

    Returns
    -------
    Linearisation
        Arrays of shape ``(N,)`` / ``(N, n, n)``.
    """
    J = np.asarray(J, dtype=float)
    N, n, _ = J.shape
    W = np.broadcast_to(np.asarray(intensity, dtype=float), (N,)).copy()
    A = J.copy()
    P = lyapunov_covariance(J, W, noise_input)
    linear_stable = np.all(np.isfinite(P.reshape(N, -1)), axis=1)
    # change of A_ij measured in the state scales D = sqrt(diag P_0): (D^-1 A D)_ij against the same entry of
    # J, floored at CHANGE_FLOOR times its row's largest (so entries that are zero in J are comparable)
    d = np.sqrt(np.clip(np.diagonal(np.nan_to_num(P), axis1=1, axis2=2), 0.0, None))
    d = np.where(d > 0.0, d, 1.0)
    ratio = d[:, None, :] / d[:, :, None]
    Js = np.abs(J) * ratio
    scale = (Js + CHANGE_FLOOR * np.max(Js, axis=2, keepdims=True)) / ratio
    iterations = np.zeros(N, dtype=int)
    converged = np.zeros(N, dtype=bool)
    failed = ~linear_stable
    change = np.full(N, np.nan)
    omega = np.ones(N)
    for _ in range(max_iter):
        active = np.flatnonzero(~converged & ~failed)
        if active.size == 0:
            break
        Xs, ws, owners = [], [], []
        for k in active:
            X, w = gauss_hermite_nodes(P[k], nodes)
            Xs.append(X)
            ws.append(w)
            owners.append(np.full(w.size, k))
        X = np.concatenate(Xs)
        w = np.concatenate(ws)
        owner = np.concatenate(owners)
        Jx = jacobian_at(X, owner) * w[:, None, None]
        starts = np.cumsum([0] + [len(v) for v in ws[:-1]])
        A_new = np.add.reduceat(Jx, starts, axis=0)
        for row, k in enumerate(active):
            step = A_new[row] - A[k]
            iterations[k] += 1
            previous = change[k]
            change[k] = float(np.max(np.abs(step) / scale[k]))
            if change[k] <= tol:
                converged[k] = True
                continue
            if iterations[k] > 1 and change[k] > 0.5 * previous:
                omega[k] = max(0.5 * omega[k], 0.125)     # slow or oscillating: under-relax
            step = omega[k] * step
            for _halving in range(7):
                P_try = lyapunov_covariance(A[k] + step, W[k], noise_input)
                if np.all(np.isfinite(P_try)):
                    break
                step = 0.5 * step
            else:
                failed[k] = True
                continue
            A[k] = A[k] + step
            P[k] = P_try
    A = np.where(failed[:, None, None], J, A)
    P = np.where(failed[:, None, None], np.nan, P)
    return Linearisation(A, P, J, iterations, converged, linear_stable, change)


def model_jacobian_at(params: ModelParameters) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
    """``jacobian_at(X, owner)`` for :func:`equivalent_linear_iteration` from the model's right-hand side.

    df/dx(x) = J + [J_fd(x) - J_fd(0)], J the analytic Jacobian (MODEL.md section 7) and J_fd the central
    difference of :func:`calibration.model.rhs` (MODEL.md section 3): exact J at x = 0, and the
    finite-difference truncation error cancels to first order in the correction.

    Parameters
    ----------
    params : ModelParameters
        N conditions (flattened in row order).
    """
    values = params.values
    J0 = jacobian(params).reshape(-1, 6, 6)
    Jfd0 = jacobian_fd(ModelParameters(values, (values.shape[0],), params.variant, params.gear)).reshape(-1, 6, 6)

    def jacobian_at(X: np.ndarray, owner: np.ndarray) -> np.ndarray:
        rows = ModelParameters(np.ascontiguousarray(values[owner]), (owner.size,), params.variant, params.gear)
        return J0[owner] + jacobian_fd(rows, X) - Jfd0[owner]

    return jacobian_at


def disturbance_intensity(params: ModelParameters, q: Any) -> np.ndarray:
    """Two-sided intensity W = S_w / 2 = q V / 2 of the rim slip velocity (BENCH.md section 2) [(m/s)^2 s].

    Parameters
    ----------
    params : ModelParameters
        N conditions (the speed V [m/s] is read from them).
    q : array_like
        Disturbance level [m], ``(N,)`` or scalar.
    """
    return 0.5 * np.broadcast_to(np.asarray(q, dtype=float), (params.size,)) * params.values[:, IDX["V"]]


def statistical_linearisation(params: ModelParameters, q: Any, *, nodes: int = DEFAULT_NODES,
                              tol: float = DEFAULT_TOL, max_iter: int = DEFAULT_MAX_ITER) -> Linearisation:
    """Gaussian-equivalent linear matrix A_eq and stationary covariance of every condition.

    A_eq = E[df/dx] under x ~ N(0, P) with A_eq P + P A_eq^T + (q V / 2) B B^T = 0, B = (0,0,0,0,1,1)^T,
    iterated to self-consistency (R&S sections 6.3-6.4; disturbance of BENCH.md section 2; the nonlinear
    right-hand side of MODEL.md section 3, Eqs. 1-18). See the module docstring for the method and limits.

    Parameters
    ----------
    params : ModelParameters
        Model parameters of the conditions (e.g. :func:`calibration.bench.bench_parameters`).
    q : array_like
        Disturbance level [m], S_w = q V (one-sided, (m/s)^2/Hz); ``params.shape`` or scalar.
    nodes : int
        Gauss-Hermite points per principal direction.
    tol : float
        Relative convergence tolerance on A_eq [-].
    max_iter : int
        Iteration limit.

    Returns
    -------
    Linearisation
        Arrays of shape ``params.shape`` / ``params.shape + (6, 6)``.
    """
    flat = ModelParameters(params.values, (params.size,), params.variant, params.gear)
    W = disturbance_intensity(flat, np.broadcast_to(np.asarray(q, dtype=float), params.shape).reshape(-1))
    J = jacobian(flat)
    res = equivalent_linear_iteration(J, model_jacobian_at(flat), W, DISTURBANCE_INPUT, nodes=nodes, tol=tol,
                                      max_iter=max_iter)
    shp = params.shape
    return Linearisation(res.matrix.reshape(*shp, 6, 6), res.covariance.reshape(*shp, 6, 6),
                         res.jacobian.reshape(*shp, 6, 6), res.iterations.reshape(shp),
                         res.converged.reshape(shp), res.linear_stable.reshape(shp), res.change.reshape(shp))

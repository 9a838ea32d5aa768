"""A compiled Levenberg-Marquardt solver for the small peak fits of the feature definitions.

Both feature definitions fit five parameters (ln a, f_n, ln zeta, b0, b1) to a few dozen log-PSD bins:
the main peak of BENCH.md section 5.2 step 2 (:mod:`calibration.spectrum`) and the bending peak of
section 9.3 (:mod:`calibration.bending`). The calibration extracts these features from the predicted
spectra at every model evaluation and a prediction's uncertainty extracts them 2p + 1 times, so the
solver's own overhead matters: ``scipy.optimize.least_squares`` (trf) spends about 0.7 ms per iteration
in Python on such a problem, this loop a few microseconds.

Method (Marquardt 1963; Nocedal & Wright, *Numerical Optimization*, section 10.3): at x, with the
residuals r and Jacobian J of the caller's compiled function, solve (J^T J + mu diag(J^T J)) s = -J^T r,
project x + s on the box [lb, ub], accept the trial if its cost 0.5 sum r^2 does not increase (then
mu <- mu / 3), otherwise mu <- 4 mu and retry (at most 30 times). Stop when an accepted step lowers the
cost by at most ``tol`` relative and moves every parameter by at most ``tol`` relative (to |x_i| + 1),
when no trial is accepted, or after ``max_iter`` iterations; the caller learns which (a fit that
stalled or stopped on a bound may want a solver made for active bounds).
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np
from numba import njit


@njit(cache=True)
def levenberg_marquardt(resid_jac, args, x0: np.ndarray, n: int, lb: np.ndarray, ub: np.ndarray,  # noqa: ANN001
                        tol: float, max_iter: int) -> tuple[np.ndarray, float, int, bool]:
    """Minimise 0.5 sum r(x)^2 over the box lb <= x <= ub (module docstring); compiled.

    Parameters
    ----------
    resid_jac : numba-compiled function
        ``resid_jac(x, args, r, J) -> cost``: fills the residuals r (n,) and the Jacobian J (n, p) at x
        and returns 0.5 sum r^2 (``inf`` or NaN where the model overflows: the trial is rejected).
    args : tuple
        Passed to ``resid_jac`` unchanged (the window's bins, log PSD, weights, ...).
    x0 : numpy.ndarray
        Start (p,) [parameter units].
    n : int
        Number of residuals [-].
    lb, ub : numpy.ndarray
        Bounds (p,) [parameter units]; +-inf allowed.
    tol : float
        Relative tolerance on the cost decrease and on the step [-].
    max_iter : int
        Iterations at most [-].

    Returns
    -------
    (x, cost, iterations, converged)
        ``converged``: the tolerance test ended the iteration (not the cap, a stall or an overflow).
    """
    p = x0.size
    x = x0.copy()
    r = np.empty(n)
    J = np.empty((n, p))
    rt = np.empty(n)
    Jt = np.empty((n, p))
    cost = resid_jac(x, args, r, J)
    mu = 1e-3
    it = 0
    if not math.isfinite(cost):
        return x, math.inf, it, False
    while it < max_iter:
        it += 1
        A = J.T @ J
        g = J.T @ r
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(g))):
            return x, cost, it, False
        improved = False
        for _ in range(30):
            H = A.copy()
            for i in range(p):
                H[i, i] += mu * max(A[i, i], 1e-300)
            step = np.linalg.solve(H, -g)
            if not np.all(np.isfinite(step)):
                mu *= 4.0
                continue
            xt = np.minimum(np.maximum(x + step, lb), ub)
            ct = resid_jac(xt, args, rt, Jt)
            if math.isfinite(ct) and ct <= cost:
                dx = 0.0
                for i in range(p):
                    dx = max(dx, abs(xt[i] - x[i]) / (abs(x[i]) + 1.0))
                dc = cost - ct
                x[:] = xt
                r[:] = rt
                J[:, :] = Jt
                cost = ct
                mu = max(mu / 3.0, 1e-12)
                improved = True
                if dc <= tol * max(cost, 1e-300) and dx <= tol:
                    return x, cost, it, True
                break
            mu *= 4.0
        if not improved:
            return x, cost, it, False
    return x, cost, it, False


def minimiser_sensitivity(resid_jac: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray]], x: np.ndarray,
                          dr: np.ndarray, step: np.ndarray) -> np.ndarray:
    """First-order change of a least-squares minimiser x* when the data move (implicit-function theorem).

    At a minimum of c(x) = 0.5 sum r(x, d)^2 the gradient J^T r vanishes. If the data d move so that the
    residuals move by dr (the model unchanged: r = data - model), the minimiser moves by
    dx = -H^-1 J^T dr, H the exact Hessian of c (J^T J plus the residual-curvature term, which matters
    when the fit is not exact). H is the central difference of the analytic gradient J^T r.

    Parameters
    ----------
    resid_jac : callable
        ``resid_jac(x) -> (r, J)``: residuals (n,) and Jacobian (n, p) at x.
    x : numpy.ndarray
        The minimiser (p,) [parameter units].
    dr : numpy.ndarray
        (m, n): m directions of change of the residuals [residual units per unit of the direction].
    step : numpy.ndarray
        (p,) difference steps for the Hessian [parameter units].

    Returns
    -------
    numpy.ndarray
        (p, m): dx* per unit of each direction [parameter units].
    """
    x = np.asarray(x, dtype=float)
    p = x.size
    r, J = resid_jac(x)
    H = np.empty((p, p))
    for j in range(p):
        xp, xm = x.copy(), x.copy()
        xp[j] += step[j]
        xm[j] -= step[j]
        rp, Jp = resid_jac(xp)
        rm, Jm = resid_jac(xm)
        H[:, j] = (Jp.T @ rp - Jm.T @ rm) / (2.0 * step[j])
    H = 0.5 * (H + H.T)
    return -np.linalg.solve(H, J.T @ np.atleast_2d(dr).T)

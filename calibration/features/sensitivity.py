"""The sensitivity of a least-squares minimiser to its data: the implicit-function theorem on a fit.

The feature definitions fit five parameters (ln a, f_n, ln zeta, b0, b1) to a few dozen log-PSD bins: the
main peak of BENCH.md section 5.2 step 2 (:mod:`calibration.features.peak`) and the bending peak of section
9.3 (:mod:`calibration.features.bending`). A prediction's uncertainty needs the features' derivatives with
respect to the coefficients; re-fitting 2p perturbed spectra costs 2p fits, while the minimiser's own
sensitivity to its data costs one Hessian (:func:`minimiser_sensitivity`) and gives the same first-order
change.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np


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

"""First Lyapunov coefficient at a Hopf point: sub- or supercritical onset of shimmy.

At a Hopf point x0 of dx/dt = f(x) with Jacobian A = f_x(x0), A q = i omega q, A^T p = -i omega p,
normalised <q, q> = 1 and <p, q> = 1 (<a, b> = conj(a)^T b), the first Lyapunov coefficient is
[Kuznetsov 2004, Eq. (3.20) and Sec. 8.7.2; as MatCont computes it, Kuznetsov 1999]

    l1 = 1/(2 omega) Re[ <p, C(q, q, qbar)> - 2 <p, B(q, A^{-1} B(q, qbar))>
                         + <p, B(qbar, (2 i omega I - A)^{-1} B(q, q))> ]

with B and C the second and third derivatives of f at x0 as symmetric multilinear forms.
l1 < 0: supercritical (a small stable limit cycle is born past the boundary, shimmy grows gently);
l1 > 0: subcritical (an unstable cycle shrinks onto the equilibrium, shimmy jumps to large amplitude
and can exist before the linear boundary).

Normalisation. With <q, q> = 1 and <p, q> = 1 the complex normal form on the centre manifold is
dw/dt = i omega w + c1 w |w|^2 + ..., w = <p, x - x0>, and l1 = Re(c1)/omega. For the real normal form
dx/dt = mu x - omega y + (x^2 + y^2)(a x - b y), dy/dt = omega x + mu y + (x^2 + y^2)(b x + a y)
(that is dz/dt = (mu + i omega) z + (a + i b) |z|^2 z with z = x + i y), q = (1, -i)/sqrt(2) and
w = z/sqrt(2), so c1 = 2 (a + i b) and **l1 = 2 a / omega** (the tests check this and an embedded
6-dimensional example with centre-manifold corrections). The value of l1 depends on the units of the
state (it scales as 1/|x|^2 under x -> k x); its sign does not.

Derivatives. B and C are evaluated by finite differences of f along real directions only: for a
direction u, f''[u, u] by the 5-point and f'''[u, u, u] by the 7-point central stencils (both
O(h^4)), B(u, v) = (f''[u+v, u+v] - f''[u-v, u-v])/4 by polarisation, complex arguments by splitting
into real and imaginary parts (q = a + i b):

    B(q, qbar) = B(a, a) + B(b, b),   B(q, q) = B(a, a) - B(b, b) + 2 i B(a, b),
    C(q, q, qbar) = C(a, a, a) + C(a, b, b) + i [C(a, a, b) + C(b, b, b)],
    C(a, b, b) = (c(a+b) + c(a-b) - 2 c(a))/6,  C(a, a, b) = (c(a+b) - c(a-b) - 2 c(b))/6,  c(u) = f'''[u,u,u].

Steps: the step along u is ``step / max_j(|u_j| / scales_j)``, i.e. ``step`` in units of the state's
nonlinear scales. With step = 1e-2 the truncation error is ~1e-8 relative and rounding ~1e-10
(third derivatives lose eps/step^3); the result carries an error estimate from a second evaluation
at twice the step (|l1(h) - l1(2h)|/15, the O(h^4) Richardson estimate).

References
----------
Kuznetsov, Y. A. (2004). Elements of Applied Bifurcation Theory, 3rd ed., Springer, Sec. 3.5, 5.4.
Kuznetsov, Y. A. (1999). Numerical normalization techniques for all codim 2 bifurcations of
equilibria in ODEs. SIAM J. Numer. Anal. 36(4):1104-1124.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration import tyre
from calibration.model import IDX, jacobian_point, rhs_point

__all__ = ["LyapunovResult", "first_lyapunov_coefficient", "model_first_lyapunov", "model_scales"]


@dataclass(frozen=True, eq=False)
class LyapunovResult:
    """First Lyapunov coefficient at a Hopf point.

    Attributes
    ----------
    l1 : float
        First Lyapunov coefficient [1/s per (state unit)^2], with <q, q> = 1 and <p, q> = 1.
    omega : float
        Hopf angular frequency [rad/s].
    q, p : numpy.ndarray
        Right and adjoint critical eigenvectors (normalised as above).
    error : float
        Estimated absolute error of l1 (Richardson, from a second evaluation at twice the step).
    real_part : float
        Re of the critical eigenvalue at the point [1/s] (0 at an exact Hopf point).
    """

    l1: float
    omega: float
    q: np.ndarray
    p: np.ndarray
    error: float
    real_part: float

    @property
    def criticality(self) -> str:
        """``supercritical`` (l1 < 0) or ``subcritical`` (l1 > 0)."""
        return "supercritical" if self.l1 < 0 else "subcritical"


def _second(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, f0: np.ndarray, u: np.ndarray,
            h: float) -> np.ndarray:
    """f''(x0)[u, u] by the 5-point central stencil with step h along u."""
    fp1, fm1 = f(x0 + h * u), f(x0 - h * u)
    fp2, fm2 = f(x0 + 2 * h * u), f(x0 - 2 * h * u)
    return (-fp2 + 16 * fp1 - 30 * f0 + 16 * fm1 - fm2) / (12 * h * h)


def _third(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, u: np.ndarray, h: float) -> np.ndarray:
    """f'''(x0)[u, u, u] by the 7-point central stencil with step h along u."""
    s = [f(x0 + k * h * u) for k in (-3, -2, -1, 1, 2, 3)]
    return (0.125 * s[0] - s[1] + 1.625 * s[2] - 1.625 * s[3] + s[4] - 0.125 * s[5]) / h ** 3


def _l1_once(f: Callable[[np.ndarray], np.ndarray], x0: np.ndarray, A: np.ndarray, q: np.ndarray, p: np.ndarray,
             omega: float, scales: np.ndarray, step: float) -> float:
    f0 = f(x0)

    def hstep(u: np.ndarray) -> float:
        m = np.max(np.abs(u) / scales)
        return step / m if m > 0 else step

    def beta(u: np.ndarray) -> np.ndarray:            # f''[u, u]
        if not np.any(u):
            return np.zeros_like(x0)
        return _second(f, x0, f0, u, hstep(u))

    def cube(u: np.ndarray) -> np.ndarray:            # f'''[u, u, u]
        if not np.any(u):
            return np.zeros_like(x0)
        return _third(f, x0, u, hstep(u))

    def B(u: np.ndarray, v: np.ndarray) -> np.ndarray:   # real bilinear
        return 0.25 * (beta(u + v) - beta(u - v))

    def Bc(x: np.ndarray, y: np.ndarray) -> np.ndarray:  # complex bilinear from the real one
        xr, xi, yr, yi = x.real, x.imag, y.real, y.imag
        return (B(xr, yr) - B(xi, yi)) + 1j * (B(xr, yi) + B(xi, yr))

    a, b = q.real, q.imag
    ca, cb, cp, cm = cube(a), cube(b), cube(a + b), cube(a - b)
    C_abb = (cp + cm - 2 * ca) / 6
    C_aab = (cp - cm - 2 * cb) / 6
    Cqqq = (ca + C_abb) + 1j * (C_aab + cb)
    Bqqbar = beta(a) + beta(b)
    Bqq = beta(a) - beta(b) + 2j * B(a, b)
    r = np.linalg.solve(A, Bqqbar)
    s = np.linalg.solve(2j * omega * np.eye(len(x0)) - A, Bqq)
    term = (np.vdot(p, Cqqq) - 2 * np.vdot(p, Bc(q, r.astype(complex))) + np.vdot(p, Bc(q.conj(), s)))
    return float(term.real / (2 * omega))


def first_lyapunov_coefficient(f: Callable[[np.ndarray], np.ndarray], A: np.ndarray, *, x0: Any = None,
                               omega: float | None = None, scales: Any = None,
                               step: float = 1e-2) -> LyapunovResult:
    """First Lyapunov coefficient of dx/dt = f(x) at the Hopf point x0 (module docstring).

    Parameters
    ----------
    f : callable
        Right-hand side, ``f(x) -> dx/dt`` for one state (n,) [state units per s].
    A : numpy.ndarray
        (n, n) Jacobian of f at x0 (analytic or accurate finite difference) [1/s].
    x0 : array_like, optional
        The equilibrium; default 0.
    omega : float, optional
        Hopf frequency [rad/s]; default the imaginary part of the eigenvalue of A closest to the
        imaginary axis (with Im > 0).
    scales : array_like, optional
        Nonlinear scale of each state component [state units]; default 1.
    step : float
        Finite-difference step [-], in units of ``scales``.

    Returns
    -------
    LyapunovResult
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    x0 = np.zeros(n) if x0 is None else np.asarray(x0, dtype=float)
    scales = np.ones(n) if scales is None else np.broadcast_to(np.asarray(scales, dtype=float), (n,))
    lam, V = np.linalg.eig(A)
    if omega is None:
        cand = np.flatnonzero(lam.imag > 1e-12 * np.max(np.abs(lam)))
        if len(cand) == 0:
            raise ValueError("first_lyapunov_coefficient: A has no complex pair")
        i = cand[np.argmin(np.abs(lam[cand].real))]
    else:
        i = int(np.argmin(np.abs(lam - 1j * abs(omega))))
    om = float(abs(lam[i].imag))
    q = V[:, i] / np.linalg.norm(V[:, i])
    lt, U = np.linalg.eig(A.T)
    k = int(np.argmin(np.abs(lt - np.conj(lam[i]))))
    p = U[:, k].astype(complex)
    p = p / np.conj(np.vdot(p, q))            # <p, q> = conj(p)^T q = 1
    l1 = _l1_once(f, x0, A, q, p, om, scales, step)
    l1_2 = _l1_once(f, x0, A, q, p, om, scales, 2 * step)
    return LyapunovResult(l1, om, q, p, abs(l1 - l1_2) / 15.0, float(lam[i].real))


def model_scales(q_row: np.ndarray, omega: float) -> np.ndarray:
    """Nonlinear scales of the model's state at straight rolling [rad, rad/s, rad, rad/s, m, m].

    ``q_row`` is one row of :attr:`calibration.model.ModelParameters.values` [SI units], ``omega`` the
    Hopf frequency [rad/s].

    Angles 0.05 rad (the wheel load of Eq. 6 and the lever arms change by order one over ~0.17 rad),
    rates omega times that, tyre deformations sigma0 eta_m / pi (the aligning moment of Eq. 5 changes
    by order one over a slip angle eta_m/pi; sigma0 the relaxation length at F_z/2, Eq. 12).
    """
    F0 = 0.5 * q_row[IDX["F_z"]]
    p = 0.5 * (q_row[IDX["p_L"]] + q_row[IDX["p_R"]])
    kv = tyre.vertical_stiffness(p, q_row[IDX["k_v"]])
    sig = tyre.relaxation_length(p, F0, kv, q_row[IDX["R"]], q_row[IDX["w"]], q_row[IDX["sig_sqrt"]])
    d = abs(sig) * q_row[IDX["eta_m"]] / math.pi
    ang = 0.05
    return np.array([ang, ang * omega, ang, ang * omega, d, d])


def model_first_lyapunov(q_row: Any, omega: float | None = None, step: float = 1e-2) -> LyapunovResult:
    """First Lyapunov coefficient of the shimmy model at straight rolling for one parameter row.

    Parameters
    ----------
    q_row : array_like
        One row of :attr:`calibration.model.ModelParameters.values` at (or very near) a Hopf point.
    omega : float, optional
        Hopf frequency [rad/s]; default the pair closest to the imaginary axis.
    step : float
        Finite-difference step [-], in units of :func:`model_scales`.

    Returns
    -------
    LyapunovResult
        l1 in the model's SI state units (rad, rad/s, m): only its sign is unit-free.
    """
    row = np.ascontiguousarray(np.asarray(q_row, dtype=float))
    A = np.empty((6, 6))
    jacobian_point(row, A)
    out = np.empty(6)

    def f(x: np.ndarray) -> np.ndarray:
        rhs_point(np.ascontiguousarray(x, dtype=float), row, out)
        return out.copy()

    lam = np.linalg.eigvals(A)
    if omega is None:
        cand = lam[lam.imag > 0]
        om = float(cand[np.argmin(np.abs(cand.real))].imag)
    else:
        om = float(abs(omega))
    return first_lyapunov_coefficient(f, A, omega=om, scales=model_scales(row, om), step=step)

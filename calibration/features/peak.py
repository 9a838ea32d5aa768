"""The peak fit of BENCH.md section 5.2 step 2: a kernel-convolved SDOF peak on a log-linear background.

On the bins |f_k - f_c| <= W, W = max(1.5 Hz, 0.25 f_c), the fit minimises sum_k [ln P_k - ln M(f_k)]^2 with

    M(f) = [K * S1](f) + exp(b0 + b1 (f - f_c)/f_c),   S1 = a u^2 / ((1 - u^2)^2 + (2 zeta u)^2),   u = f/f_n,

K the Hann kernel of :mod:`calibration.features.welch` (the convolution by 64-point Gauss-Legendre
quadrature, :func:`_model`, compiled). The window re-centres on f_n, 2 to 5 passes (:func:`_fit_peak`), and
every pass is polished by Newton's steps to its minimum (:func:`_newton`, with the exact Hessian of
:func:`_cost_hessian`), so the result does not depend on where the fit starts: a record's jackknife
replicates and a sibling channel's fit start from it (:class:`PeakFit`). The features built on this fit are
:mod:`calibration.features.main_peak`'s.

Units: frequencies [Hz], PSD [(m/s)^2/Hz]; the parameters are (ln a, f_n [Hz], ln zeta, b0, b1).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
from numba import njit
from scipy.optimize import least_squares

from calibration.features.welch import KERNEL_HALF_WIDTH_BINS, SpectrumError, _kernel_c0

# --- BENCH.md section 5.2 step 2: the peak fit --------------------------------------------------------
#: Gauss-Legendre points of the kernel convolution in phi, f' = f_n + zeta f_n tan(phi).
QUADRATURE_POINTS = 64
#: Fit window half width W = max(WINDOW_MIN, WINDOW_REL * f_c) [Hz].
WINDOW_MIN = 1.5
WINDOW_REL = 0.25
#: Initial damping, bounds of the damping [-], x_scale of (ln a, f_n, ln zeta, b0, b1), tolerances.
ZETA0 = 0.03
ZETA_BOUNDS = (1e-4, 0.5)
X_SCALE = (1.0, 0.1, 1.0, 1.0, 1.0)
LSQ_TOL = 1e-10
#: Polish of every pass's minimiser (Newton's steps on the analytic gradient, exact Hessian with its
#: (f_n, ln zeta) block by a forward difference of step POLISH_HESSIAN_STEP x_scale): converged when a step is
#: below POLISH_TOL x_scale, at most POLISH_MAX_ITER steps. The features are then the minimum itself,
#: independent of the start.
POLISH_TOL = 1e-9
POLISH_HESSIAN_STEP = 1e-5
POLISH_MAX_ITER = 20
#: A Newton step longer than this [x_scale units] takes the Hessian anew at its end (so does one that shrank
#: less than tenfold), a shorter one keeps it (it still contracts the error by about 1e-5 per step).
POLISH_REFRESH = 1e-2
#: The refit of a start's peak level and background (ln a, b0, b1) on a new window (:func:`_refit_levels`):
#: stops when the cost falls by less than LEVEL_TOL relative, at most LEVEL_MAX_ITER steps.
LEVEL_TOL = 1e-12
LEVEL_MAX_ITER = 30
#: Re-centring of the fit window: stop when the centre moves less than this [Hz], 2 to 5 passes.
RECENTRE_TOL = 1e-4
MIN_PASSES = 2
MAX_PASSES = 5
#: A peak is resolved if its half-power width 2 zeta f_n >= RESOLVED_WIDTH_BINS * delta_f.
RESOLVED_WIDTH_BINS = 0.5


# ============================================================================= peak fit (section 5.2)

_GL_X, _GL_W = np.polynomial.legendre.leggauss(QUADRATURE_POINTS)


class PeakParameters:
    """f_n and zeta of a fit whose ``params`` are (ln a, f_n [Hz], ln zeta, b0, b1): the main peak's
    (:class:`PeakFit`) and the bending peak's (:class:`calibration.features.bending.BendingFit`)."""

    params: tuple[float, ...]

    @property
    def natural_frequency(self) -> float:
        """Fitted f_n [Hz]."""
        return self.params[1]

    @property
    def zeta(self) -> float:
        """Fitted zeta [-]."""
        return math.exp(self.params[2])


@dataclass(frozen=True)
class PeakFit(PeakParameters):
    """State of a peak fit (BENCH.md section 5.2 step 2); the ``start`` of a warm-started fit.

    Attributes
    ----------
    centre : float
        Centre f_c of the last pass's window and background [Hz].
    half_width : float
        Window half width W = max(1.5 Hz, 0.25 f_c) [Hz].
    params : tuple[float, ...]
        (ln a, f_n [Hz], ln zeta, b0, b1) of the model about ``centre``; a in [(m/s)^2/Hz].
    coarse_frequency : float
        f_p, the 3-point parabola of the coarse peak [Hz].
    n_passes : int
        Fit passes done (2-5; 1-5 warm-started).
    converged : bool
        The last re-centring moved the centre by < 1e-4 Hz (False: stopped at 5 passes).
    cost : float
        Half the sum of squared log residuals of the last pass.
    n_bins : int
        Bins in the last window.
    df : float
        Bin spacing [Hz].
    passes : tuple
        (lo, hi, centre [Hz], params) of each pass fitted, its window the bins ``lo:hi``: what a sibling's fit
        starts from when this fit is its ``guess`` (:func:`calibration.features.main_peak.features_from_psd`).
        Not serialised.
    """

    centre: float
    half_width: float
    params: tuple[float, ...]
    coarse_frequency: float
    n_passes: int
    converged: bool
    cost: float
    n_bins: int
    df: float
    passes: tuple = field(default=(), compare=False, repr=False)

    @property
    def resolved(self) -> bool:
        """The fitted peak is resolved: 2 zeta f_n >= :data:`RESOLVED_WIDTH_BINS` bins (BENCH.md 5.2 step 3)."""
        return 2.0 * self.zeta * self.natural_frequency >= RESOLVED_WIDTH_BINS * self.df

    def model(self, f: Any) -> np.ndarray:
        """The fitted model M(f) = [K * S1](f) + exp(b0 + b1 (f - f_c)/f_c) [(m/s)^2/Hz] at ``f`` [Hz]."""
        f = np.asarray(f, dtype=float)
        return _model(np.asarray(self.params), f.ravel(), self.centre, self.df, False)[0].reshape(f.shape)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict."""
        return {"centre": self.centre, "half_width": self.half_width, "params": list(self.params),
                "coarse_frequency": self.coarse_frequency, "n_passes": self.n_passes,
                "converged": self.converged, "cost": self.cost, "n_bins": self.n_bins, "df": self.df}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PeakFit:
        """Inverse of :meth:`to_dict`: ``data`` is its dict."""
        d = dict(data)
        d["params"] = tuple(float(v) for v in d["params"])
        return cls(**d)


@njit(cache=True)
def _sinc_d_scalar(y: float, s: float, c: float) -> tuple[float, float]:
    """sinc(y) and its derivative given s = sin(pi y), c = cos(pi y); series for |y| < 1e-2."""
    if abs(y) < 1e-2:
        z2 = (math.pi * y) ** 2
        return (1.0 - z2 / 6.0 * (1.0 - z2 / 20.0 * (1.0 - z2 / 42.0)),
                -math.pi * math.pi * y / 3.0 * (1.0 - z2 / 10.0 * (1.0 - z2 / 28.0)))
    v = s / (math.pi * y)
    return v, (c - v) / y


@njit(cache=True, nogil=True)   # releases the GIL: peak fits on threads overlap in the kernel
def _model_kernel(x: np.ndarray, fw: np.ndarray, fc: float, df: float, c0: float, half_width_bins: float,
                  glx: np.ndarray, glw: np.ndarray, jac: bool, M: np.ndarray, J: np.ndarray) -> None:
    """Compiled body of :func:`_model`: fills M (n,) and, if ``jac``, J (n, 5)."""
    a = math.exp(x[0])
    fn = x[1]
    z = math.exp(x[2])
    b0 = x[3]
    b1 = x[4]
    E = z * fn
    L = half_width_bins * df
    c = c0 / df
    pref = a * fn / z
    for k in range(fw.size):
        d0 = fw[k] - fn
        s_lo = (d0 - L) / E
        s_hi = (d0 + L) / E
        p_lo = math.atan(s_lo)
        p_hi = math.atan(s_hi)
        mid = 0.5 * (p_hi + p_lo)
        rad = 0.5 * (p_hi - p_lo)
        # moving limits: ds/df_n = -(1 + zeta s)/E, ds/dln(zeta) = -s, dphi = ds/(1 + s^2)
        dlo_fn = -(1.0 + z * s_lo) / E / (1.0 + s_lo * s_lo)
        dhi_fn = -(1.0 + z * s_hi) / E / (1.0 + s_hi * s_hi)
        dlo_z = -s_lo / (1.0 + s_lo * s_lo)
        dhi_z = -s_hi / (1.0 + s_hi * s_hi)
        dmid_fn = 0.5 * (dhi_fn + dlo_fn)
        drad_fn = 0.5 * (dhi_fn - dlo_fn)
        dmid_z = 0.5 * (dhi_z + dlo_z)
        drad_z = 0.5 * (dhi_z - dlo_z)
        gsum = 0.0
        sum_fn = 0.0
        sum_z = 0.0
        for j in range(glx.size):
            t = math.tan(mid + rad * glx[j])
            sec2 = 1.0 + t * t
            u = 1.0 + z * t
            v = 2.0 + z * t
            Q = t * t * v * v + 4.0 * u * u
            G = u * u / Q
            xb = (d0 - E * t) / df                      # f_k - f' in bins
            s = math.sin(math.pi * xb)
            co = math.cos(math.pi * xb)
            v0, e0 = _sinc_d_scalar(xb, s, co)
            vm, em = _sinc_d_scalar(xb - 1.0, -s, -co)
            vp, ep = _sinc_d_scalar(xb + 1.0, -s, -co)
            h = 0.5 * v0 + 0.25 * (vm + vp)
            K = c * h * h
            gsum += glw[j] * sec2 * K * G
            if jac:
                Kp = (2.0 * c / df) * h * (0.5 * e0 + 0.25 * (em + ep))   # dK/dnu
                Q_t = 2.0 * t * v * v + 2.0 * t * t * v * z + 8.0 * u * z
                Q_z = 2.0 * t * t * t * v + 8.0 * u * t
                G_t = (2.0 * u * z * Q - u * u * Q_t) / (Q * Q)
                G_z = (2.0 * u * t * Q - u * u * Q_z) / (Q * Q)
                g_t = 2.0 * t * K * G - E * sec2 * Kp * G + sec2 * K * G_t   # dg/dt at fixed (f_n, zeta)
                sum_fn += glw[j] * (g_t * sec2 * (dmid_fn + drad_fn * glx[j]) - sec2 * Kp * u * G)
                sum_z += glw[j] * (g_t * sec2 * (dmid_z + drad_z * glx[j])
                                   + sec2 * (-E * t * Kp * G + K * z * G_z))
        conv = pref * rad * gsum
        rel = (fw[k] - fc) / fc
        bg = math.exp(b0 + b1 * rel)
        M[k] = conv + bg
        if jac:
            J[k, 0] = conv
            J[k, 1] = conv / fn + pref * (drad_fn * gsum + rad * sum_fn)
            J[k, 2] = -conv + pref * (drad_z * gsum + rad * sum_z)
            J[k, 3] = bg
            J[k, 4] = bg * rel


def _model(x: np.ndarray, fw: np.ndarray, fc: float, df: float, jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Peak model M on the window bins ``fw`` [Hz] and, optionally, dM/d(ln a, f_n, ln zeta, b0, b1).

    [K * S1](f_k) = int K(f_k - f') S1(f') df' over the kernel support |f_k - f'| <= L = 8 delta_f, with
    f' = f_n + E tan(phi), E = zeta f_n, by 64-point Gauss-Legendre quadrature in phi over the image
    [atan((f_k - f_n - L)/E), atan((f_k - f_n + L)/E)] of the support (BENCH.md section 5.2 step 2).
    The integrand S1(f') E sec^2(phi) is written as (a f_n/zeta) sec^2(phi) G(t), t = tan(phi),
    G = u^2/(t^2 (2 + zeta t)^2 + 4 u^2), u = 1 + zeta t = f'/f_n, free of the cancellation in 1 - u^2.
    The Jacobian is the exact derivative of this quadrature (moving nodes included). Compiled (numba):
    one pass over the (bins x 64) nodes.
    """
    fw = np.ascontiguousarray(fw, dtype=np.float64)
    M = np.empty(fw.size)
    J = np.empty((fw.size, 5) if jac else (0, 5))
    _model_kernel(np.asarray(x, dtype=np.float64), fw, float(fc), float(df), _kernel_c0(),
                  float(KERNEL_HALF_WIDTH_BINS), _GL_X, _GL_W, jac, M, J)
    return M, (J if jac else None)


def _half_width(fc: float) -> float:
    return max(WINDOW_MIN, WINDOW_REL * fc)


def _window_bins(f: np.ndarray, fc: float, df: float) -> tuple[int, int, float]:
    """The fit window about ``fc`` [Hz]: bins ``lo:hi`` of ``f`` within fc +- W, and W [Hz]."""
    W = _half_width(fc)
    tol = 1e-9 * df
    lo = int(np.searchsorted(f, fc - W - tol, side="left"))
    hi = int(np.searchsorted(f, fc + W + tol, side="right"))
    return lo, hi, W


def _cost_hessian(x: np.ndarray, fw: np.ndarray, fc: float, df: float, r: np.ndarray, M: np.ndarray,
                  JM: np.ndarray, central: bool = False) -> np.ndarray:
    """The exact Hessian of c = 0.5 sum r^2, r = ln P - ln M, on the window bins ``fw`` [Hz] at ``x``.

    H = sum (dM dM^T / M^2) (1 + r) - sum r d2M / M. The model is a [K * S1](f_n, zeta) + exp(b0 + b1 rel),
    so every second derivative of M is one of its first derivatives or the background's, except the
    (f_n, ln zeta) block of the convolution, which is a forward difference of the analytic Jacobian
    (step :data:`POLISH_HESSIAN_STEP` x_scale; two model evaluations), or with ``central`` a central one
    (four; truncation error about 1e-10 relative, for the fit's sensitivity).
    """
    n = fw.size
    conv = JM[:, 0]
    bg = JM[:, 3]
    rel = (fw - fc) / fc
    D2 = np.zeros((n, 5, 5))
    D2[:, 0, 0] = conv
    D2[:, 0, 1] = D2[:, 1, 0] = JM[:, 1]
    D2[:, 0, 2] = D2[:, 2, 0] = JM[:, 2]
    D2[:, 3, 3] = bg
    D2[:, 3, 4] = D2[:, 4, 3] = bg * rel
    D2[:, 4, 4] = bg * rel * rel
    for j in (1, 2):
        h = POLISH_HESSIAN_STEP * X_SCALE[j]
        xj = x.copy()
        xj[j] += h
        _, Jp = _model(xj, fw, fc, df, True)
        if central:
            xj[j] -= 2.0 * h
            _, Jm = _model(xj, fw, fc, df, True)
            D2[:, 1:3, j] = (Jp[:, 1:3] - Jm[:, 1:3]) / (2.0 * h)
        else:
            D2[:, 1:3, j] = (Jp[:, 1:3] - JM[:, 1:3]) / h
    D2[:, 1, 2] = D2[:, 2, 1] = 0.5 * (D2[:, 1, 2] + D2[:, 2, 1])
    G = JM / M[:, None]
    H = (G * (1.0 + r)[:, None]).T @ G - np.einsum("k,kij->ij", r / M, D2)
    return 0.5 * (H + H.T)


def _newton(evaluate: Callable[[np.ndarray], tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]],
            hessian: Callable[[np.ndarray, np.ndarray, np.ndarray, np.ndarray], np.ndarray], x: np.ndarray,
            lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, float] | None:
    """The minimum of c(x) = 0.5 sum r(x)^2 near ``x``: Newton's steps on the analytic gradient with the
    exact Hessian (:func:`_cost_hessian`), damped (H + mu diag H) where a step would raise the cost.

    ``evaluate(x) -> (r, J_r, M, J_M)``, ``hessian(x, r, M, J_M) -> H``. Returns (x*, c(x*)) once an undamped
    step is below :data:`POLISH_TOL` in x_scale units, or None (the caller keeps or recomputes its own
    answer) when a step reaches a bound (a minimum on a bound is not stationary) or :data:`POLISH_MAX_ITER`
    steps do not converge.
    """
    scale = np.array(X_SCALE)
    r, Jr, M, JM = evaluate(x)
    cost = 0.5 * float(r @ r)
    if not (math.isfinite(cost) and np.all(np.isfinite(Jr))):
        return None
    g = Jr.T @ r
    H = hessian(x, r, M, JM)
    mu = 0.0
    last = math.inf
    for _ in range(POLISH_MAX_ITER):
        A = H + mu * np.diag(np.abs(np.diag(H)))
        try:
            dx = -scipy.linalg.cho_solve(scipy.linalg.cho_factor(A, check_finite=False), g, check_finite=False)
        except (np.linalg.LinAlgError, ValueError):   # not positive definite: damp
            mu = max(4.0 * mu, 1e-3)
            continue
        step = float(np.max(np.abs(dx) / scale))
        xn = x + dx
        if not np.all(np.isfinite(xn)):
            return None
        if np.any(xn <= lb) or np.any(xn >= ub):
            if mu == 0.0 and step < 1e-6:
                return None
            mu = max(4.0 * mu, 1e-3)
            continue
        rn, Jn, Mn, JMn = evaluate(xn)
        cn = 0.5 * float(rn @ rn)
        if not math.isfinite(cn) or cn > cost + 1e-9 * cost + 1e-300:
            mu = max(4.0 * mu, 1e-3)
            continue
        x, cost, r, M, JM, g = xn, cn, rn, Mn, JMn, Jn.T @ rn
        if mu == 0.0 and step < POLISH_TOL:
            return x, cost
        mu = 0.0 if mu < 1e-2 else 0.1 * mu
        if step > POLISH_REFRESH or (step > 0.1 * last and step > 1e-7):
            H = hessian(x, r, M, JM)
        last = step
    return None


def _fit_pass(f: np.ndarray, lnP: np.ndarray, fc: float, x0: np.ndarray, df: float, max_nfev: int | None = None,
              near: bool = False, newton_only: bool = False) -> tuple[np.ndarray, float, float, int, bool] | None:
    """One least-squares pass on the window about ``fc``; returns (x, W, cost, n_bins, polished).

    The minimiser is polished to the stationary point of the cost (:func:`_newton`), so that it does not
    depend on the start. A ``near`` start (the previous pass's minimum, a warm start) is taken to the minimum
    by Newton's steps alone; scipy's trust-region reflective fit is run from ``x0`` when that fails, and
    always from a cold start. A fit that ends on a bound, or whose polish fails, is scipy's answer
    (``polished`` False). ``max_nfev`` (a diagnostic) caps scipy's fit and skips the polish. With
    ``newton_only``, None instead of scipy's fit when Newton's steps from ``x0`` fail.
    """
    lo, hi, W = _window_bins(f, fc, df)
    fw, lw = f[lo:hi], lnP[lo:hi]
    if fw.size < 6:
        raise SpectrumError(f"the peak-fit window {fc - W:.3g}-{fc + W:.3g} Hz holds only {fw.size} bins")
    lb = np.array([-np.inf, fc - W, math.log(ZETA_BOUNDS[0]), -np.inf, -np.inf])
    ub = np.array([np.inf, fc + W, math.log(ZETA_BOUNDS[1]), np.inf, np.inf])
    x0 = np.clip(x0, lb, ub)
    cache: dict[str, Any] = {}

    def evaluate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        key = x.tobytes()
        if cache.get("key") != key:
            with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # trf shrinks on inf trial points
                M, J = _model(x, fw, fc, df, True)
                cache.update(key=key, r=lw - np.log(M), J=-J / M[:, None], M=M, JM=J)
        return cache["r"], cache["J"], cache["M"], cache["JM"]

    def hessian(x: np.ndarray, r: np.ndarray, M: np.ndarray, JM: np.ndarray) -> np.ndarray:
        return _cost_hessian(x, fw, fc, df, r, M, JM)

    inner_lb, inner_ub = _inner_bounds(lb, ub)
    if near and max_nfev is None:
        done = _newton(evaluate, hessian, x0, inner_lb, inner_ub)
        if done is not None:
            return done[0], W, done[1], int(fw.size), True
        if newton_only:
            return None
    res = least_squares(lambda x: evaluate(x)[0], x0, jac=lambda x: evaluate(x)[1], bounds=(lb, ub),
                        method="trf", x_scale=np.array(X_SCALE), xtol=LSQ_TOL, ftol=LSQ_TOL, gtol=LSQ_TOL,
                        max_nfev=max_nfev)
    if max_nfev is None and np.all(res.x > inner_lb) and np.all(res.x < inner_ub):
        done = _newton(evaluate, hessian, np.array(res.x), inner_lb, inner_ub)
        if done is not None:
            return done[0], W, done[1], int(fw.size), True
    return res.x, W, float(res.cost), int(fw.size), False


def _inner_bounds(lb: np.ndarray, ub: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The bounds shrunk as :func:`fit_inside` reads them: a polished minimum lies strictly inside."""
    span = ub - lb
    fin = np.isfinite(span)
    pad = np.where(fin, 0.5e-6 * np.where(fin, span, 0.0), 0.0)
    lo = np.where(np.isfinite(lb), lb + pad, -np.inf)
    hi = np.where(np.isfinite(ub), ub - pad, np.inf)
    # zeta's bounds in ln zeta: ZETA_BOUNDS (1 +- 1e-6), as fit_inside
    lo[2] = math.log(ZETA_BOUNDS[0] * (1 + 1e-6))
    hi[2] = math.log(ZETA_BOUNDS[1] * (1 - 1e-6))
    return lo, hi


def fit_inside(params: Any, centre: float, half_width: float) -> bool:
    """A peak fit's f_n [Hz] and zeta [-] strictly inside their bounds: where the implicit-function theorem on
    the fit holds (a fit on a bound does not move smoothly with its spectrum).

    ``params`` are the fit's (ln a, f_n [Hz], ln zeta, b0, b1); its f_n bound is ``centre`` +- ``half_width``
    [Hz], its zeta bounds :data:`ZETA_BOUNDS`.
    """
    fn, zeta = float(params[1]), math.exp(float(params[2]))
    return (abs(fn - centre) < (1.0 - 1e-6) * half_width
            and ZETA_BOUNDS[0] * (1 + 1e-6) < zeta < ZETA_BOUNDS[1] * (1 - 1e-6))


def _recentre(x: np.ndarray, fc: float, fc_new: float) -> np.ndarray:
    """Re-express the background b0 + b1 (f - fc)/fc about fc_new (same line in f)."""
    y = np.array(x, dtype=float)
    y[4] = x[4] * fc_new / fc
    y[3] = x[3] + x[4] * (fc_new - fc) / fc
    return y


def _fit_peak(f: np.ndarray, P: np.ndarray, lnP: np.ndarray, fp: float, df: float,
              start: PeakFit | None, max_nfev: int | None = None, guess: PeakFit | None = None) -> PeakFit:
    """The peak fit with re-centring passes (BENCH.md section 5.2 step 2).

    Each pass is polished to its minimum (:func:`_fit_pass`), which then depends on the pass's window (its
    bins) alone: a pass whose window holds the same bins as the previous pass's has that pass's minimum
    (the background re-expressed about the new centre), so it is not re-fitted. ``guess`` (the fit of a
    similar spectrum) gives the first pass its starting values (:func:`_guess_start`) in place of the
    initial values of section 5.2; the windows and, to round-off, the result are those of the cold start.

    ``max_nfev`` (per pass) is left at scipy's default (500) for every feature; only the ``non_stationary``
    diagnostic caps it.
    """
    if guess is not None and (start is not None or max_nfev is not None or not guess.passes
                              or abs(guess.df - df) > 1e-9 * df):
        guess = None
    near = start is not None
    if start is None:
        fc = fp
        x = _cold_start(f, P, lnP, fc, df)
        min_passes = MIN_PASSES
    else:
        # Continue the start's sequence of passes: re-centre on its f_n. The start was already re-centred
        # at least once, so one pass that moves the centre by < 1e-4 Hz ends the fit.
        fc = float(start.natural_frequency)
        x = _recentre(np.asarray(start.params, dtype=float), start.centre, fc)
        min_passes = 1
    passes: list[tuple[int, int, float, tuple[float, ...]]] = []
    polished = False
    for n in range(1, MAX_PASSES + 1):
        lo, hi, _ = _window_bins(f, fc, df)
        if polished and passes and (lo, hi) == passes[-1][:2]:
            W, moved = _half_width(fc), 0.0          # the same bins: the previous pass's minimum
        else:
            out = None
            if guess is not None and n == 1:
                x_g = _guess_start(f, lnP, fc, lo, hi, guess)
                if x_g is not None:
                    out = _fit_pass(f, lnP, fc, x_g, df, near=True, newton_only=True)
            if out is None and n > 1 and max_nfev is None:   # the previous minimum, levels refitted here
                x_l = _refit_levels(f, lnP, fc, lo, hi, x, df)
                if x_l is not None:
                    out = _fit_pass(f, lnP, fc, x_l, df, near=True, newton_only=True)
            if out is None:   # no guess, or Newton's steps from it did not reach a minimum
                out = _fit_pass(f, lnP, fc, x, df, max_nfev, near=near)
            x, W, cost, nb, polished = out
            passes.append((lo, hi, fc, tuple(float(v) for v in x)))
            moved = abs(x[1] - fc)
        near = True
        converged = moved < RECENTRE_TOL
        if (n >= min_passes and converged) or n == MAX_PASSES:
            break
        x = _recentre(x, fc, float(x[1]))
        fc = float(x[1])
    return PeakFit(float(fc), float(W), tuple(float(v) for v in x), float(fp), n, bool(converged), cost, nb,
                   float(df), tuple(passes))


def _guess_start(f: np.ndarray, lnP: np.ndarray, fc: float, lo: int, hi: int, guess: PeakFit) -> np.ndarray | None:
    """Starting values on the window ``lo:hi`` about ``fc`` [Hz] from a similar spectrum's fit: its minimum on
    the same bins (else on its first window), re-expressed about ``fc``, with the peak's level and the
    background refitted to this spectrum (:func:`_refit_levels`)."""
    same = [p for p in guess.passes if p[:2] == (lo, hi)]
    _, _, centre, params = same[-1] if same else guess.passes[0]
    return _refit_levels(f, lnP, fc, lo, hi, _recentre(np.asarray(params, dtype=float), centre, fc), guess.df)


@njit(cache=True)
def _levels_kernel(y: np.ndarray, shape: np.ndarray, rel: np.ndarray, lw: np.ndarray, max_iter: int,
                   tol: float) -> float:
    """Compiled body of :func:`_refit_levels`: Levenberg-Marquardt (Marquardt scaling) on (ln a, b0, b1) of
    r = lw - ln(a shape + exp(b0 + b1 rel)), in place on ``y``; returns the cost 0.5 sum r^2."""
    n = lw.size
    A = np.empty((n, 3))
    r = np.empty(n)
    yt = np.empty(3)
    rt = np.empty(n)
    At = np.empty((n, 3))

    def fill(y: np.ndarray, r: np.ndarray, A: np.ndarray) -> float:
        a = math.exp(y[0])
        c = 0.0
        for k in range(n):
            peak = a * shape[k]
            bg = math.exp(y[1] + y[2] * rel[k])
            M = peak + bg
            r[k] = lw[k] - math.log(M)
            A[k, 0] = peak / M
            A[k, 1] = bg / M
            A[k, 2] = bg / M * rel[k]
            c += 0.5 * r[k] * r[k]
        return c

    cost = fill(y, r, A)
    mu = 1e-3
    for _ in range(max_iter):
        H = A.T @ A
        g = A.T @ r
        for i in range(3):
            H[i, i] *= 1.0 + mu
        step = np.linalg.solve(H, g)
        for i in range(3):
            yt[i] = y[i] + step[i]
        ct = fill(yt, rt, At)
        if math.isfinite(ct) and ct <= cost:
            done = cost - ct <= tol * cost
            y[:] = yt
            r[:] = rt
            A[:, :] = At
            cost = ct
            mu = max(mu / 4.0, 1e-9)
            if done:
                break
        else:
            mu *= 8.0
    return cost


def _refit_levels(f: np.ndarray, lnP: np.ndarray, fc: float, lo: int, hi: int, g: np.ndarray, df: float
                  ) -> np.ndarray | None:
    """``g`` (about ``fc`` [Hz]) with (ln a, b0, b1) refitted on the bins ``lo:hi`` at its f_n and zeta: the
    peak's shape C from one model evaluation, then Levenberg-Marquardt steps on
    ln P - ln(a C + exp(b0 + b1 rel)), which need no further convolution (:data:`LEVEL_TOL`). None if not
    finite."""
    g = np.array(g, dtype=float)
    fw, lw = f[lo:hi], np.ascontiguousarray(lnP[lo:hi])
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):
        _, J = _model(g, fw, fc, df, True)
        shape = J[:, 0] / math.exp(g[0])                 # the convolved peak at a = 1
    if not (np.all(np.isfinite(shape)) and np.all(shape >= 0) and np.all(np.isfinite(g))):
        return None
    y = np.array([g[0], g[3], g[4]])
    try:
        cost = _levels_kernel(y, shape, (fw - fc) / fc, lw, LEVEL_MAX_ITER, LEVEL_TOL)
    except (np.linalg.LinAlgError, ZeroDivisionError):
        return None
    if not (math.isfinite(cost) and np.all(np.isfinite(y))):
        return None
    g[0], g[3], g[4] = y
    return g


def _cold_start(f: np.ndarray, P: np.ndarray, lnP: np.ndarray, fc: float, df: float) -> np.ndarray:
    """The initial values of BENCH.md section 5.2 step 2 on the window about ``fc`` [Hz]."""
    lo, hi, _ = _window_bins(f, fc, df)
    b0 = float(lnP[lo:hi].min())
    p_c = float(np.interp(fc, f, P))
    a = 4.0 * ZETA0 ** 2 * max(p_c - math.exp(b0), 1e-3 * p_c)
    return np.array([math.log(a), fc, math.log(ZETA0), b0, 0.0])



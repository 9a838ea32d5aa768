"""Bending-peak features (f_b, A_b, zeta_b) of a lateral bench record (BENCH.md section 9.3).

The 2-50 Hz features of BENCH.md section 5 cannot see the strut's lateral bending mode (180-290 Hz on the
bench gear), so they cannot determine C_phi and separate k_lambda from q only weakly (BENCH.md 9.2). The
bending peak of the *same* lateral record does both. This module is its one feature definition, applied to
a measured record (:func:`measure_bending`, mean Welch PSD of the record plus a jackknife) and to a
prediction (:func:`bending_from_psd` on the expected Welch PSD of the model, :mod:`calibration.bench`).

Definition (BENCH.md section 9.3; the choices that section leaves open are fixed here and in
:data:`BENDING_PARAMS`):

1. **Spectrum.** The Welch estimate of BENCH.md 5.1 (10 s Hann segments, 50 % overlap, Delta f = 0.1 Hz)
   on the bins 95-525 Hz (the 100-500 Hz search band plus the largest fit window 0.05 x 500 Hz).
2. **Coarse peak.** k* = first argmax of P over 100 <= f <= 500 Hz; at the first or last band bin the
   channel has no bending peak (``bending_unavailable``, reason ``edge``). f_p = 3-point parabola on ln P
   about k* (as BENCH.md 5.2 step 1).
3. **Fit.** On the bins |f_k - f_c| <= W, W = 0.05 f_c, minimise sum_k w_k [ln P_k - ln M(f_k)]^2 with
   the *plain* (non-convolved) SDOF model plus a log-linear background,

       M(f) = a u^2 / ((1 - u^2)^2 + (2 zeta u)^2) + exp(b0 + b1 (f - f_c)/f_c),   u = f/f_n,

   and the cos-tapered weight w_k = 1 for |f_k - f_c| <= W/2, cos^2(pi (|f_k - f_c| - W/2)/W) beyond
   (zero at the window edge, so a bin that enters or leaves the window changes nothing). The bending peak
   is ~36 bins wide at half power, so the Hann kernel (ENBW 0.15 Hz) is not convolved in.
   A compiled Levenberg-Marquardt (analytic Jacobian, Marquardt scaling, projection on the bounds f_n in
   [f_c - W, f_c + W], zeta in [1e-4, 0.5], b0 <= ln max P; stops when cost and step change by < 1e-12
   relative) -- ~20x cheaper than ``scipy.optimize.least_squares``, which matters because the
   calibration extracts these features at every evaluation. First pass: four starts zeta0 = 0.003,
   0.01, 0.03, 0.1 (a = 4 zeta0^2 max(P(f_c) - e^b0, 1e-3 P(f_c)), b0 = ln min P - ln 10, b1 = 0,
   f_n = f_c), the lowest cost kept. Then re-centre f_c <- f_n, re-express the background and refit
   warm-started until the centre moves < 1e-6 Hz (at most 8 passes): the window is then a smooth
   function of the spectrum, and so are the features (BENCH.md 9.3 warns of jumps between local minima
   without the taper and the multistart; ``tests/calibration/features/test_bending.py`` scans 1e-3 steps).
4. **Features.** f_b = f_n, zeta_b = zeta, A_b = sqrt(integral of P over f_b +- B), B = 0.02 f_b
   (BENCH.md writes B = 0.02 f_d, the peak's own frequency), trapezoid of the linear interpolant.
5. **Uncertainties** (BENCH.md 5.3): delete-one-segment jackknife, replicate fits warm-started from the
   record's fit, u = sqrt(1 + 2 rho) u_jk, floors u(f_b) >= 0.01 Hz, u(A_b) >= 1 % A_b,
   u(zeta_b) >= 0.001 (the floor BENCH.md 9.3 reports u(zeta_b) at).

Availability: bins up to 525 Hz need a Nyquist frequency fs/2 above 525 Hz (fs > 1050 Hz); below that
the channel is flagged ``bending_unavailable`` with the reason, never an error.

Units: frequencies [Hz], PSD [(m/s)^2/Hz], amplitude [m/s], damping [-].
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit

from calibration.features import main_peak, peak, welch
from calibration.features.sensitivity import minimiser_sensitivity

#: Peak search band [Hz] (BENCH.md 9.3).
BENDING_BAND = (100.0, 500.0)
#: Fit window half width W = BENDING_WINDOW_REL f_c [Hz].
BENDING_WINDOW_REL = 0.05
#: Amplitude half band B = BENDING_AMPLITUDE_REL f_b [Hz].
BENDING_AMPLITUDE_REL = 0.02
#: Bins of the bending spectrum [Hz]: the search band widened by the largest window.
BENDING_BINS = (BENDING_BAND[0] * (1.0 - BENDING_WINDOW_REL), BENDING_BAND[1] * (1.0 + BENDING_WINDOW_REL))
#: Initial damping ratios of the first pass [-] (the 4-start of BENCH.md 5.2/9.3).
BENDING_ZETA0 = (0.003, 0.01, 0.03, 0.1)
#: Initial background below the window minimum: b0 = ln min P - ln BENDING_BG0_BELOW.
BENDING_BG0_BELOW = 10.0
#: Re-centring: stop when the centre moves less than this [Hz]; at most this many passes.
BENDING_RECENTRE_TOL = 1e-6
BENDING_MAX_PASSES = 8
#: Floors of the uncertainties: f_b [Hz], A_b relative [-], zeta_b [-].
BENDING_FLOOR_FREQUENCY = 0.01
BENDING_FLOOR_AMPLITUDE_REL = 0.01
BENDING_FLOOR_ZETA = 0.001

#: Settings stored with the features (JSON-serialisable).
BENDING_PARAMS: dict[str, Any] = {
    "spec": "BENCH.md section 9.3 (details: calibration/bending.py)",
    "search_band_hz": list(BENDING_BAND),
    "bins_hz": list(BENDING_BINS),
    "window_half_width": f"{BENDING_WINDOW_REL} * f_c",
    "model": "a u^2/((1 - u^2)^2 + (2 zeta u)^2) + exp(b0 + b1 (f - f_c)/f_c), u = f/f_n (not convolved)",
    "weights": "1 for |f - f_c| <= W/2, cos^2(pi (|f - f_c| - W/2)/W) to W",
    "zeta0": list(BENDING_ZETA0),
    "recentre_tol_hz": BENDING_RECENTRE_TOL,
    "max_passes": BENDING_MAX_PASSES,
    "amplitude_half_band": f"{BENDING_AMPLITUDE_REL} * f_b",
    "floors": {"frequency_hz": BENDING_FLOOR_FREQUENCY, "amplitude_rel": BENDING_FLOOR_AMPLITUDE_REL,
               "zeta": BENDING_FLOOR_ZETA},
}


@dataclass(frozen=True)
class BendingFit(peak.PeakParameters):
    """State of a bending-peak fit: window centre f_c [Hz], half width W [Hz], parameters
    (ln a, f_n [Hz], ln zeta, b0, b1) about f_c, passes done, final cost."""

    centre: float
    half_width: float
    params: tuple[float, ...]
    n_passes: int
    cost: float

    def model(self, f: Any) -> np.ndarray:
        """The fitted M(f) [(m/s)^2/Hz] at frequencies ``f`` [Hz]."""
        return _sdof(np.asarray(self.params), np.asarray(f, dtype=float), self.centre, False)[0]


@dataclass(frozen=True)
class BendingFeatures:
    """Bending-peak features of one lateral channel (BENCH.md 9.3).

    Attributes
    ----------
    available : bool
        False when the channel has no usable bending peak; then every value is NaN.
    reason : str or None
        Why not (``bending_unavailable``): too low a sampling rate, or no peak inside the band.
    frequency_hz, frequency_std : float
        f_b and its standard uncertainty [Hz].
    amplitude, amplitude_std : float
        A_b (band RMS over f_b +- 0.02 f_b) and its standard uncertainty [m/s].
    zeta, zeta_std : float
        zeta_b and its standard uncertainty [-].
    flags : tuple[str, ...]
        ``bending_unavailable`` when not available, ``zeta_at_bound`` when the fit's zeta sits at 1e-4 or 0.5.
    """

    available: bool
    reason: str | None
    frequency_hz: float = math.nan
    frequency_std: float = math.nan
    amplitude: float = math.nan
    amplitude_std: float = math.nan
    zeta: float = math.nan
    zeta_std: float = math.nan
    flags: tuple[str, ...] = ()
    #: (M, 3) delete-one-segment replicates of (f_b, A_b, zeta_b) (BENCH.md 5.3); not stored, not compared.
    replicates: np.ndarray | None = field(default=None, repr=False, compare=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (NaN -> None)."""
        def num(v: float) -> float | None:
            return float(v) if math.isfinite(v) else None
        return {"available": self.available, "reason": self.reason, "flags": list(self.flags),
                "frequency_hz": num(self.frequency_hz), "frequency_std": num(self.frequency_std),
                "amplitude": num(self.amplitude), "amplitude_std": num(self.amplitude_std),
                "zeta": num(self.zeta), "zeta_std": num(self.zeta_std)}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> BendingFeatures:
        """Inverse of :meth:`to_dict`: ``data`` is its dict (None values become NaN)."""
        def un(v: Any) -> float:
            return math.nan if v is None else float(v)
        return cls(bool(data["available"]), data.get("reason"), un(data.get("frequency_hz")),
                   un(data.get("frequency_std")), un(data.get("amplitude")), un(data.get("amplitude_std")),
                   un(data.get("zeta")), un(data.get("zeta_std")), tuple(data.get("flags", ())))


def unavailable(reason: str) -> BendingFeatures:
    """A :class:`BendingFeatures` flagged ``bending_unavailable`` with ``reason``."""
    return BendingFeatures(False, reason, flags=("bending_unavailable",))


def bending_bins(df: float = 1.0 / welch.SEGMENT_DURATION) -> np.ndarray:
    """The Welch bins of the bending spectrum, k df over 95-525 Hz [Hz].

    Parameters
    ----------
    df : float
        Welch bin spacing [Hz].
    """
    k0 = int(math.ceil(BENDING_BINS[0] / df - 1e-9))
    k1 = int(math.floor(BENDING_BINS[1] / df + 1e-9))
    return df * np.arange(k0, k1 + 1)


def availability(fs: float) -> str | None:
    """None if a record sampled at ``fs`` [Hz] carries the bending band, else the reason it does not.

    Parameters
    ----------
    fs : float
        Sampling rate [Hz].
    """
    nyq = 0.5 * float(fs)
    top = BENDING_BINS[1]
    if nyq <= BENDING_BAND[0]:
        return (f"fs = {fs:g} Hz: the Nyquist frequency {nyq:g} Hz is below the bending-peak band "
                f"{BENDING_BAND[0]:g}-{BENDING_BAND[1]:g} Hz (BENCH.md 9.3); sample at > {2 * top:g} Hz")
    if nyq <= top:
        return (f"fs = {fs:g} Hz: the Nyquist frequency {nyq:g} Hz lies inside the bending-peak search range "
                f"{BENDING_BAND[0]:g}-{BENDING_BAND[1]:g} Hz plus its fit window (up to {top:g} Hz, BENCH.md 9.3); "
                f"sample at > {2 * top:g} Hz")
    return None


# ------------------------------------------------------------------------------------------- the fit

def _sdof(x: np.ndarray, f: np.ndarray, fc: float, jac: bool) -> tuple[np.ndarray, np.ndarray | None]:
    """Plain SDOF + background M(f) and dM/d(ln a, f_n, ln zeta, b0, b1)."""
    a, fn, z, b0, b1 = math.exp(x[0]), x[1], math.exp(x[2]), x[3], x[4]
    u = f / fn
    u2 = u * u
    one = 1.0 - u2
    D = one * one + 4.0 * z * z * u2
    S = a * u2 / D
    rel = (f - fc) / fc
    bg = np.exp(b0 + b1 * rel)
    M = S + bg
    if not jac:
        return M, None
    J = np.empty((f.size, 5))
    J[:, 0] = S
    dD_du = -4.0 * u * one + 8.0 * z * z * u
    dS_du = a * (2.0 * u * D - u2 * dD_du) / (D * D)
    J[:, 1] = dS_du * (-u / fn)
    J[:, 2] = -S * 8.0 * z * z * u2 / D
    J[:, 3] = bg
    J[:, 4] = bg * rel
    return M, J


def _taper(f: np.ndarray, fc: float, W: float) -> np.ndarray:
    d = np.abs(f - fc)
    w = np.where(d <= 0.5 * W, 1.0, np.cos(np.pi * (d - 0.5 * W) / W) ** 2)
    return np.where(d <= W, w, 0.0)


def _window(f: np.ndarray, fc: float) -> tuple[int, int, float]:
    W = BENDING_WINDOW_REL * fc
    lo = int(np.searchsorted(f, fc - W, side="left"))
    hi = int(np.searchsorted(f, fc + W, side="right"))
    return lo, hi, W


@njit(cache=True)
def _resid_jac(x: np.ndarray, fw: np.ndarray, lw: np.ndarray, sw: np.ndarray, fc: float,
               r: np.ndarray, J: np.ndarray) -> float:
    """Weighted log residuals r = sw (ln P - ln M), their Jacobian, and the cost 0.5 sum r^2 (compiled)."""
    a = math.exp(x[0])
    fn = x[1]
    z = math.exp(x[2])
    cost = 0.0
    for k in range(fw.size):
        u = fw[k] / fn
        u2 = u * u
        one = 1.0 - u2
        D = one * one + 4.0 * z * z * u2
        S = a * u2 / D
        rel = (fw[k] - fc) / fc
        bg = math.exp(x[3] + x[4] * rel)
        M = S + bg
        r[k] = sw[k] * (lw[k] - math.log(M))
        cost += 0.5 * r[k] * r[k]
        dD_du = -4.0 * u * one + 8.0 * z * z * u
        dS_du = a * (2.0 * u * D - u2 * dD_du) / (D * D)
        g = -sw[k] / M
        J[k, 0] = g * S
        J[k, 1] = g * dS_du * (-u / fn)
        J[k, 2] = g * (-S * 8.0 * z * z * u2 / D)
        J[k, 3] = g * bg
        J[k, 4] = g * bg * rel
    return cost


@njit(cache=True)
def _lm(x0: np.ndarray, fw: np.ndarray, lw: np.ndarray, sw: np.ndarray, fc: float, lb: np.ndarray,
        ub: np.ndarray, tol: float, max_iter: int) -> tuple[np.ndarray, float, int]:
    """Levenberg-Marquardt with projection on the bounds (Marquardt scaling by diag(J^T J)); compiled."""
    n = fw.size
    x = x0.copy()
    r = np.empty(n)
    J = np.empty((n, 5))
    rt = np.empty(n)
    Jt = np.empty((n, 5))
    cost = _resid_jac(x, fw, lw, sw, fc, r, J)
    mu = 1e-3
    it = 0
    if not math.isfinite(cost):
        return x, math.inf, it
    while it < max_iter:
        it += 1
        A = J.T @ J
        g = J.T @ r
        if not (np.all(np.isfinite(A)) and np.all(np.isfinite(g))):
            return x, cost, it
        improved = False
        for _ in range(30):
            H = A.copy()
            for i in range(5):
                H[i, i] += mu * max(A[i, i], 1e-300)
            step = np.linalg.solve(H, -g)
            if not np.all(np.isfinite(step)):
                mu *= 4.0
                continue
            xt = np.minimum(np.maximum(x + step, lb), ub)
            ct = _resid_jac(xt, fw, lw, sw, fc, rt, Jt)
            if math.isfinite(ct) and ct <= cost:
                dx = 0.0
                for i in range(5):
                    dx = max(dx, abs(xt[i] - x[i]) / (abs(x[i]) + 1.0))
                dc = cost - ct
                x[:] = xt
                r[:] = rt
                J[:, :] = Jt
                cost = ct
                mu = max(mu / 3.0, 1e-12)
                improved = True
                if dc <= tol * max(cost, 1e-300) and dx <= tol:
                    return x, cost, it
                break
            mu *= 4.0
        if not improved:
            return x, cost, it
    return x, cost, it


#: Relative tolerance on cost decrease and step of the compiled fit, and its iteration cap.
BENDING_LM_TOL = 1e-12
BENDING_LM_MAX_ITER = 200


def _pass(f: np.ndarray, lnP: np.ndarray, fc: float, x0: np.ndarray) -> tuple[np.ndarray, float, float]:
    lo, hi, W = _window(f, fc)
    fw, lw = np.ascontiguousarray(f[lo:hi]), np.ascontiguousarray(lnP[lo:hi])
    if fw.size < 8:
        raise welch.SpectrumError(f"the bending-fit window {fc - W:.4g}-{fc + W:.4g} Hz holds only {fw.size} bins")
    sw = np.sqrt(_taper(fw, fc, W))
    lb = np.array([-1e300, fc - W, math.log(peak.ZETA_BOUNDS[0]), -1e300, -1e300])
    ub = np.array([1e300, fc + W, math.log(peak.ZETA_BOUNDS[1]), float(lw.max()), 1e300])
    x0 = np.clip(np.asarray(x0, dtype=float), lb, ub)
    x, cost, _ = _lm(x0, fw, lw, sw, float(fc), lb, ub, BENDING_LM_TOL, BENDING_LM_MAX_ITER)
    return x, W, float(cost)


def _initial(f: np.ndarray, P: np.ndarray, lnP: np.ndarray, fc: float, zeta0: float) -> np.ndarray:
    lo, hi, _ = _window(f, fc)
    b0 = float(lnP[lo:hi].min()) - math.log(BENDING_BG0_BELOW)
    p_c = float(np.interp(fc, f, P))
    a = 4.0 * zeta0 ** 2 * max(p_c - math.exp(b0), 1e-3 * p_c)
    return np.array([math.log(a), fc, math.log(zeta0), b0, 0.0])


def _fit(f: np.ndarray, P: np.ndarray, lnP: np.ndarray, fp: float, start: BendingFit | None) -> BendingFit:
    if start is None:
        fc = fp
        best = None
        for z0 in BENDING_ZETA0:
            x, W, cost = _pass(f, lnP, fc, _initial(f, P, lnP, fc, z0))
            if best is None or cost < best[2]:
                best = (x, W, cost)
        x, W, cost = best
    else:
        fc = start.centre
        x, W, cost = _pass(f, lnP, fc, np.asarray(start.params, dtype=float))
        if not math.isfinite(cost):      # the warm start overflowed on this spectrum: start cold here
            return _fit(f, P, lnP, fc, None)
    n = 1
    while n < BENDING_MAX_PASSES and abs(x[1] - fc) >= BENDING_RECENTRE_TOL:
        x = peak._recentre(x, fc, float(x[1]))
        fc = float(x[1])
        x, W, cost = _pass(f, lnP, fc, x)
        n += 1
    return BendingFit(float(fc), float(W), tuple(float(v) for v in x), n, cost)


def _band_idx(f: np.ndarray) -> tuple[int, int]:
    lo = int(np.searchsorted(f, BENDING_BAND[0] - 1e-9, side="left"))
    hi = int(np.searchsorted(f, BENDING_BAND[1] + 1e-9, side="right"))
    return lo, hi


def _features(f: np.ndarray, P: np.ndarray, start: BendingFit | None
              ) -> tuple[float, float, float, BendingFit | None, str | None]:
    lnP = np.log(P)
    lo, hi = _band_idx(f)
    if hi - lo < 3:
        return math.nan, math.nan, math.nan, None, "the spectrum does not cover the bending band 100-500 Hz"
    if start is None:
        k, fp, edge = main_peak._coarse_peak(f, lnP, lo, hi, float(f[1] - f[0]))
        if edge:
            return (math.nan, math.nan, math.nan, None,
                    f"no bending peak inside {BENDING_BAND[0]:g}-{BENDING_BAND[1]:g} Hz: the spectrum's maximum "
                    f"there is at the band edge ({f[k]:g} Hz)")
    else:
        fp = start.centre
    fit = _fit(f, P, lnP, fp, start)
    fb = fit.natural_frequency
    B = BENDING_AMPLITUDE_REL * fb
    amp = math.sqrt(max(main_peak._band_integral(f, P, fb - B, fb + B), 0.0))
    return fb, amp, fit.zeta, fit, None


def bending_from_psd(f: Any, P: Any) -> tuple[BendingFeatures, BendingFit | None]:
    """Deterministic bending features of one PSD (no uncertainties): the prediction path.

    Parameters
    ----------
    f : array_like
        Uniformly spaced bins covering 95-525 Hz [Hz] (normally :func:`bending_bins`).
    P : array_like
        One-sided velocity PSD on ``f``, > 0 [(m/s)^2/Hz].

    Returns
    -------
    (BendingFeatures, BendingFit or None)
        The features (stds NaN) and the fit state (None when unavailable).
    """
    f = np.asarray(f, dtype=float)
    P = np.asarray(P, dtype=float)
    if f.ndim != 1 or P.shape != f.shape or f.size < 3:
        raise welch.SpectrumError(f"bending_from_psd: f and P must be 1-D of equal length; got {f.shape}, {P.shape}")
    if not (np.all(np.isfinite(P)) and np.all(P > 0)):
        raise welch.SpectrumError("bending_from_psd: the PSD must be finite and > 0 in every bin", "non_finite")
    fb, amp, zeta, fit, reason = _features(f, P, None)
    if reason is not None:
        return unavailable(reason), None
    return BendingFeatures(True, None, fb, math.nan, amp, math.nan, zeta, math.nan, _zflags(zeta)), fit


def sensitivity_applies(f: Any, P: Any, fit: BendingFit) -> bool:
    """Whether :func:`bending_sensitivity` linearises ``fit`` of the PSD ``P`` on bins ``f`` [Hz]: the fit
    converged (its last re-centring moved f_c by < BENDING_RECENTRE_TOL, so f_c = f_n) and sits strictly
    inside every bound (f_n in the window, zeta in ZETA_BOUNDS, b0 below the window's largest ln P)."""
    if abs(fit.params[1] - fit.centre) >= BENDING_RECENTRE_TOL:
        return False
    if not peak.fit_inside(fit.params, fit.centre, fit.half_width):
        return False
    lo, hi, _ = _window(np.asarray(f, dtype=float), fit.centre)
    top = float(np.log(np.asarray(P, dtype=float)[lo:hi]).max())
    return fit.params[3] < top - 1e-9 * max(1.0, abs(top))


def bending_sensitivity(f: Any, P: Any, dP: Any, fit: BendingFit) -> np.ndarray:
    """First-order change of (f_b, A_b, zeta_b) of :func:`bending_from_psd` when the PSD moves along each
    row of ``dP``, without re-fitting (the prediction's uncertainty path; as
    :func:`calibration.features.main_peak.feature_sensitivity`, on the tapered residuals of the fit's window, plus
    the motion of the window with the peak).

    Parameters
    ----------
    f : array_like
        Bins (K,) [Hz], as given to :func:`bending_from_psd`.
    P : array_like
        The PSD (K,) that was fitted [(m/s)^2/Hz].
    dP : array_like
        (m, K) directions of change of P [(m/s)^2/Hz per unit of the direction].
    fit : BendingFit
        The fit of ``P``.

    Returns
    -------
    numpy.ndarray
        (3, m): d f_b [Hz], d A_b [m/s], d zeta_b [-] per unit of each direction.
    """
    f = np.asarray(f, dtype=float)
    P = np.asarray(P, dtype=float)
    dP = np.atleast_2d(np.asarray(dP, dtype=float))
    lnP = np.log(P)
    lo, hi, W = _window(f, fit.centre)
    fw, lw = np.ascontiguousarray(f[lo:hi]), np.ascontiguousarray(lnP[lo:hi])
    sw = np.sqrt(_taper(fw, fit.centre, W))

    def resid_jac(y: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        r, J = np.empty(fw.size), np.empty((fw.size, 5))
        _resid_jac(np.ascontiguousarray(y, dtype=float), fw, lw, sw, float(fit.centre), r, J)
        return r, J

    x = np.asarray(fit.params, dtype=float)
    dx = minimiser_sensitivity(resid_jac, x, sw * dP[:, lo:hi] / P[lo:hi], 1e-5 * np.array(peak.X_SCALE))
    # The window follows the peak (re-centring to f_c = f_n) and its taper makes that a smooth first-order
    # effect: with g = d(f_n, ln zeta)/d f_c at a fixed spectrum (two warm passes at f_c +- eps), the fixed
    # point f_c = f_n gives d f_n = dx_fn / (1 - g_fn) and d ln zeta = dx_lnz + g_lnz d f_n.
    eps = 1e-4 * fit.centre
    ends = [_pass(f, lnP, fit.centre + s * eps, peak._recentre(x, fit.centre, fit.centre + s * eps))[0]
            for s in (1.0, -1.0)]
    g = (ends[0][1:3] - ends[1][1:3]) / (2.0 * eps)
    d_fb = dx[1] / (1.0 - g[0])
    d_lnz = dx[2] + g[1] * d_fb

    fb = fit.natural_frequency
    d_amp = main_peak.amplitude_sensitivity(f, P, dP, fb, d_fb, BENDING_AMPLITUDE_REL * fb, BENDING_AMPLITUDE_REL)
    return np.vstack([d_fb, d_amp, math.exp(x[2]) * d_lnz])


def _zflags(zeta: float) -> tuple[str, ...]:
    lo, hi = peak.ZETA_BOUNDS
    return ("zeta_at_bound",) if (zeta <= lo * (1 + 1e-6) or zeta >= hi * (1 - 1e-6)) else ()


def bending_segments(samples: Any, fs: float, quantity: str = "velocity") -> tuple[np.ndarray, np.ndarray]:
    """Per-segment velocity periodograms on the bending bins 95-525 Hz (BENCH.md 5.1 settings).

    Parameters
    ----------
    samples : array_like
        The record, 1-D, SI units of ``quantity`` [m/s, m or m/s^2]; >= 30 s.
    fs : float
        Sampling rate [Hz], > 1050 Hz.
    quantity : str
        ``velocity``, ``displacement`` or ``acceleration`` (converted to velocity per periodogram).

    Returns
    -------
    (f, periodograms) : tuple of numpy.ndarray
        Bins (K,) [Hz] and periodograms (M, K) [(m/s)^2/Hz].
    """
    fs = welch._check_fs(fs)
    quantity = welch._check_quantity(quantity)
    reason = availability(fs)
    if reason is not None:
        raise welch.SpectrumError(reason, "sampling_rate")
    x = welch._check_samples(samples, fs)
    lay = welch._layout(x.size, fs)
    df = lay.df
    k0 = int(math.ceil(BENDING_BINS[0] / df - 1e-9))
    k1 = int(math.floor(BENDING_BINS[1] / df + 1e-9))
    wide = welch._Layout(lay.nperseg, lay.step, lay.n_segments, df, k1)
    f, segs = welch._periodograms(x, fs, wide)
    f, segs = f[k0 - 1:], np.ascontiguousarray(segs[:, k0 - 1:])
    if quantity != "velocity":
        w2 = (2.0 * np.pi * f) ** 2
        segs = segs * w2 if quantity == "displacement" else segs / w2
    return f, segs


def measure_bending(samples: Any, fs: float, quantity: str = "velocity", *,
                    uncertainty: bool = True) -> BendingFeatures:
    """Bending-peak features of a measured lateral record with jackknife uncertainties (BENCH.md 9.3, 5.3).

    Parameters
    ----------
    samples : array_like
        The steady-speed lateral record, 1-D, SI units of ``quantity`` [m/s, m or m/s^2]; >= 30 s.
    fs : float
        Sampling rate [Hz]. At fs <= 1050 Hz the result is flagged ``bending_unavailable`` (no error).
    quantity : str
        ``velocity``, ``displacement`` or ``acceleration``.
    uncertainty : bool
        Compute the delete-one-segment jackknife uncertainties (M warm-started refits).

    Returns
    -------
    BendingFeatures

    Raises
    ------
    SpectrumError
        The record itself is unusable (empty, non-finite, constant, too short, unknown quantity).
    """
    fs = welch._check_fs(fs)
    reason = availability(fs)
    if reason is not None:
        welch._check_samples(samples, fs)
        return unavailable(reason)
    f, segs = bending_segments(samples, fs, quantity)
    M = segs.shape[0]
    total = segs.sum(axis=0)
    mean = total / M
    if not np.all(mean > 0):
        return unavailable("the bending-band spectrum has zero bins (digitally silent above 100 Hz)")
    feats, fit = bending_from_psd(f, mean)
    if not feats.available or not uncertainty:
        return feats
    reps = np.array([_features(f, (total - segs[i]) / (M - 1), fit)[:3] for i in range(M)])
    u_f = max(main_peak._jackknife_u(reps[:, 0]), BENDING_FLOOR_FREQUENCY)
    u_a = max(main_peak._jackknife_u(reps[:, 1]), BENDING_FLOOR_AMPLITUDE_REL * feats.amplitude)
    u_z = max(main_peak._jackknife_u(reps[:, 2]), BENDING_FLOOR_ZETA)
    return BendingFeatures(True, None, feats.frequency_hz, u_f, feats.amplitude, u_a, feats.zeta, u_z, feats.flags,
                           replicates=reps)


# --------------------------------------------------------------------- expected Welch on the bending bins

def bending_grid(df: float = 1.0 / welch.SEGMENT_DURATION) -> np.ndarray:
    """Frequencies at which the model PSD is needed for :func:`expected_welch_bending` [Hz].

    The lattice j delta, delta = df/16, j = 16 k0 - 128 ... 16 k1 + 128, where k0..k1 are the bending bins:
    every |f_k - m delta| of the expected-Welch sum of BENCH.md section 4 step 2 is one of them.

    Parameters
    ----------
    df : float
        Welch bin spacing [Hz].
    """
    f = bending_bins(df)
    k0 = int(round(f[0] / df))
    r = welch.KERNEL_OVERSAMPLE * welch.KERNEL_HALF_WIDTH_BINS
    n = welch.KERNEL_OVERSAMPLE * (f.size - 1) + 2 * r + 1
    return (welch.KERNEL_OVERSAMPLE * k0 - r + np.arange(n)) * (df / welch.KERNEL_OVERSAMPLE)


def expected_welch_bending(S: Any, df: float = 1.0 / welch.SEGMENT_DURATION) -> np.ndarray:
    """Expected Welch PSD on the bending bins from the model PSD on :func:`bending_grid` (BENCH.md 4 step 2).

    The same sum as :func:`calibration.features.welch.expected_welch`, P(f_k) = sum_m S(f_k - m delta) K_m delta,
    evaluated as 17 polyphase products (the lattice starts far from 0 Hz, so no |.| folding occurs).

    Parameters
    ----------
    S : array_like
        (..., G) one-sided model PSD on :func:`bending_grid` [(m/s)^2/Hz].
    df : float
        Welch bin spacing [Hz].

    Returns
    -------
    numpy.ndarray
        (..., K) expected Welch PSD on :func:`bending_bins` [(m/s)^2/Hz].
    """
    S = np.asarray(S, dtype=float)
    K = bending_bins(df).size
    o = welch.KERNEL_OVERSAMPLE
    G = o * (K - 1) + 2 * o * welch.KERNEL_HALF_WIDTH_BINS + 1
    if S.shape[-1] != G:
        raise welch.SpectrumError(f"expected_welch_bending: the model PSD has {S.shape[-1]} points; expected {G}")
    lead = S.shape[:-1]
    S2 = S.reshape(-1, G)
    pad = np.zeros((S2.shape[0], o * (K + 2 * welch.KERNEL_HALF_WIDTH_BINS)))
    pad[:, :G] = S2
    R = pad.reshape(S2.shape[0], K + 2 * welch.KERNEL_HALF_WIDTH_BINS, o)
    _, w = welch.hann_kernel_weights(df)
    Wt = np.zeros((2 * welch.KERNEL_HALF_WIDTH_BINS + 1) * o)
    Wt[:w.size] = w[::-1]                       # symmetric; t = m + 128
    Wt = Wt.reshape(-1, o)
    out = np.zeros((S2.shape[0], K))
    for n in range(Wt.shape[0]):
        out += R[:, n:n + K, :] @ Wt[n]
    return out.reshape(*lead, K)

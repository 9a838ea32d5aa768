"""Main-peak features of a bench record or prediction: dominant frequency, amplitude, damping feature, uncertainties.

This module is the *one* definition of the bench features of BENCH.md section 5 (the main, 2-50 Hz peak of a
lateral or torsion channel). It is applied to measured records (:func:`measure_features`, used by ingestion)
and, through :func:`features_from_psd` and :func:`calibration.features.welch.expected_welch`, to predicted
spectra (the bench forward model, BENCH.md section 4). Both paths run the same code, so measurement and
prediction share every detail of the definition.

Pipeline of a record (BENCH.md section 5):

1. :func:`calibration.features.welch.welch_segments` -- per-segment Welch periodograms (section 5.1): scipy's
   periodic Hann window of 10 s, 50 % overlap, constant detrend, density scaling, one-sided; bins 0.1-60 Hz.
   Displacement and acceleration records are converted to velocity per periodogram (section 6).
2. :func:`features_from_psd` on the mean periodogram -- coarse peak, kernel-convolved SDOF peak fit with a
   log-linear background (:mod:`calibration.features.peak`), resolved test, band-RMS amplitude (section
   5.2). Every pass of the fit is polished by Newton's steps to its minimum, so the features do not depend
   on where the fit starts: a sibling channel's fit (the same run, another spot) may start the next one.
3. Delete-one-segment jackknife over the segments (section 5.3), with the fits warm-started from the
   full-record fit; inflation sqrt(1 + 2 rho) for the 50 % overlap, and floors.
4. Quality flags (:data:`FLAGS`) for records that are suspicious but usable.

:data:`ALGORITHM_VERSION` and :data:`ANALYSIS_PARAMS` (every setting of the Welch estimate, the peak fit,
the features and the record conditioning of :mod:`calibration.features.lines`) are stored with every
feature row.

Units: frequencies [Hz], velocity PSD [(m/s)^2/Hz], amplitude [m/s], damping feature [-].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.features.lines import CONDITIONING_PARAMS
from calibration.features.peak import (
    LSQ_TOL,
    MAX_PASSES,
    MIN_PASSES,
    POLISH_HESSIAN_STEP,
    POLISH_MAX_ITER,
    POLISH_REFRESH,
    POLISH_TOL,
    QUADRATURE_POINTS,
    RECENTRE_TOL,
    RESOLVED_WIDTH_BINS,
    WINDOW_MIN,
    WINDOW_REL,
    X_SCALE,
    ZETA0,
    ZETA_BOUNDS,
    PeakFit,
    _cost_hessian,
    _fit_peak,
    _half_width,
    _model,
)
from calibration.features.welch import (
    F_MAX,
    KERNEL_HALF_WIDTH_BINS,
    KERNEL_OVERSAMPLE,
    MIN_SEGMENTS,
    SEGMENT_DURATION,
    SpectrumError,
    _check_fs,
    _check_quantity,
    _check_samples,
    _velocity_periodograms,
)

#: Version of the feature algorithm; stored with every feature row. Bump it whenever any number in
#: :data:`ANALYSIS_PARAMS` or any step of the definition changes.
ALGORITHM_VERSION = "bench-features/3"

# --- BENCH.md section 5.2: features ------------------------------------------------------------------
#: Band of the coarse peak search [Hz].
PEAK_BAND = (2.0, 50.0)
#: Amplitude half band B = max(AMPLITUDE_BAND_MIN, AMPLITUDE_BAND_REL * f_d) [Hz].
AMPLITUDE_BAND_MIN = 0.5
AMPLITUDE_BAND_REL = 0.1

# --- BENCH.md section 5.3: uncertainties --------------------------------------------------------------
#: Correlation of adjacent Hann periodograms at 50 % overlap; u = sqrt(1 + 2 rho) u_jackknife.
RHO = 0.0278
#: Floors: u(f_d) >= 0.01 Hz, u(A_d) >= 1 % of A_d, u(zeta_d) >= 0.001.
FLOOR_FREQUENCY = 0.01
FLOOR_AMPLITUDE_REL = 0.01
FLOOR_ZETA = 0.001

# --- quality flags (not in BENCH.md; documented in :data:`FLAGS`) --------------------------------------
#: clipping: at least max(CLIP_MIN_COUNT, CLIP_FRACTION * N) samples equal to the record maximum (or minimum).
CLIP_FRACTION = 1e-3
CLIP_MIN_COUNT = 10
#: non_stationary: the record's segments split into NONSTAT_GROUPS consecutive groups; flagged if some
#: group's f_d differs from the record's by more than NONSTAT_Z of its expected standard deviation.
NONSTAT_GROUPS = 3
NONSTAT_Z = 4.0
#: Function evaluations per pass of a group's fit (a diagnostic: f_n settles long before a narrow, noisy
#: group spectrum's fit meets the 1e-10 tolerances).
NONSTAT_MAX_NFEV = 100
#: low_peak_to_floor: peak PSD / median PSD over the peak band below this ratio [-].
LOW_PEAK_TO_FLOOR = 3.0

#: Quality flags in their canonical order (a feature's ``flags`` tuple follows this order):
#:
#: - ``edge``: the coarse peak is the first or last bin of the 2-50 Hz band, and no interior local maximum
#:   is a peak (P falling by LOW_PEAK_TO_FLOOR on both sides within the fit window; one that does is taken
#:   instead, so that a mode inside the band is never passed over for the band edge). There is no valid
#:   peak: the
#:   record must be excluded from a calibration (BENCH.md 5.2 step 1). f_d and A_d are then the coarse values
#:   for display only, and every uncertainty is NaN, so a weighted residual cannot silently use them.
#: - ``unresolved``: the fitted half-power width 2 zeta f_n < delta_f / 2 (a tone, i.e. a limit cycle):
#:   f_d is the 3-point parabola and zeta_d is NaN (BENCH.md 5.2 step 3). Usable (f_d, A_d).
#: - ``low_peak_to_floor``: P(k*) / median P over 2-50 Hz < 3 (4.8 dB). The peak hardly stands out of the
#:   floor: noise-only spectra give 1.6-3 (35-5 segments); the weakest nominal bench peak (20 m/s) gives
#:   4.1-4.8 in expectation.
#: - ``clipping``: at least max(10, 0.1 % of the samples) samples sit exactly at the record's maximum (or
#:   minimum) value: the vibrometer or the ADC saturated. A continuous signal attains its extreme value once;
#:   a quantised one a few times at a crest.
#: - ``non_stationary``: the segments split into three consecutive groups of (nearly) equal size; each
#:   group's f_d, fitted warm-started from the record's fit, is compared with the record's f_d. With m of M
#:   segments in a group, the standard deviation of the difference is u(f_d) sqrt(M/m - 1); the record is
#:   flagged if some |difference| exceeds 4 of those. Evaluated only with ``uncertainty=True``.
FLAGS = ("edge", "unresolved", "low_peak_to_floor", "clipping", "non_stationary")

#: The analysis settings, stored with every feature row (JSON-serialisable).
ANALYSIS_PARAMS: dict[str, Any] = {
    "algorithm_version": ALGORITHM_VERSION,
    "spec": "BENCH.md section 5",
    "welch": {
        "estimator": "scipy.signal.welch",
        "window": "hann (scipy periodic)",
        "segment_duration_s": SEGMENT_DURATION,
        "nperseg": "round(segment_duration_s * fs)",
        "noverlap": "nperseg // 2",
        "detrend": "constant",
        "scaling": "density",
        "sides": "onesided",
        "average": "mean",
        "bins_hz": [1.0 / SEGMENT_DURATION, F_MAX],
        "min_segments": MIN_SEGMENTS,
        "min_fs_hz": 2.0 * F_MAX,
    },
    "quantity": {
        "feature_quantity": "velocity",
        "displacement": "periodogram * (2 pi f)^2",
        "acceleration": "periodogram / (2 pi f)^2",
    },
    "peak": {
        "band_hz": list(PEAK_BAND),
        "coarse": "first argmax (at a band edge: the largest interior local maximum that P falls from by "
                  f"{LOW_PEAK_TO_FLOOR} on both sides within the window half width), 3-point parabola on ln P",
        "window_half_width_hz": f"max({WINDOW_MIN}, {WINDOW_REL} * f_c)",
        "model": "K * S1 + exp(b0 + b1 (f - f_c)/f_c), S1 = a u^2/((1 - u^2)^2 + (2 zeta u)^2), u = f/f_n",
        "kernel": {"window": "hann", "oversample": KERNEL_OVERSAMPLE, "half_width_bins": KERNEL_HALF_WIDTH_BINS},
        "quadrature": {"rule": "gauss-legendre in phi, f' = f_n + zeta f_n tan(phi), per bin over the image of "
                               "the kernel support |f_k - f'| <= half_width_bins * delta_f",
                       "points": QUADRATURE_POINTS},
        "least_squares": {"method": "trf", "x_scale": list(X_SCALE), "xtol": LSQ_TOL, "ftol": LSQ_TOL,
                          "gtol": LSQ_TOL, "residual": "ln P - ln M"},
        "polish": {"method": "newton, exact hessian ((f_n, ln zeta) block of the convolution by a forward "
                             "difference of the analytic jacobian), damped where the cost would rise",
                   "hessian_step_x_scale": POLISH_HESSIAN_STEP, "step_tol_x_scale": POLISH_TOL,
                   "hessian_refresh_step_x_scale": POLISH_REFRESH,
                   "max_iter": POLISH_MAX_ITER,
                   "applies": "every pass not ending on a bound; a pass with the previous pass's bins is not "
                              "refitted; not the non_stationary diagnostic"},
        "zeta0": ZETA0,
        "zeta_bounds": list(ZETA_BOUNDS),
        "recentre_tol_hz": RECENTRE_TOL,
        "passes": [MIN_PASSES, MAX_PASSES],
        "resolved": f"2 zeta f_n >= {RESOLVED_WIDTH_BINS} delta_f",
    },
    "amplitude": {
        "definition": "sqrt(integral of the linear interpolant of P over f_d +- B)",
        "half_band_hz": f"max({AMPLITUDE_BAND_MIN}, {AMPLITUDE_BAND_REL} * f_d)",
    },
    "uncertainty": {
        "method": "delete-one-segment jackknife, fits warm-started from the record's fit (1-5 passes), "
                  "each replicate on the record's resolved/unresolved branch",
        "rho": RHO,
        "inflation": "sqrt(1 + 2 rho)",
        "floors": {"frequency_hz": FLOOR_FREQUENCY, "amplitude_rel": FLOOR_AMPLITUDE_REL, "zeta": FLOOR_ZETA},
    },
    "conditioning": CONDITIONING_PARAMS,
    "flags": {
        "clipping": {"min_count": CLIP_MIN_COUNT, "fraction": CLIP_FRACTION},
        "non_stationary": {"groups": NONSTAT_GROUPS, "z": NONSTAT_Z, "max_nfev_per_pass": NONSTAT_MAX_NFEV},
        "low_peak_to_floor": {"ratio": LOW_PEAK_TO_FLOOR},
    },
}



# ========================================================================= features (section 5.2)

def _bin_spacing(f: np.ndarray) -> float:
    d = np.diff(f)
    df = (f[-1] - f[0]) / (f.size - 1)
    if df <= 0 or not np.allclose(d, df, rtol=1e-6, atol=0):
        raise SpectrumError("the PSD bins must be uniformly spaced and increasing [Hz]")
    return float(df)


def _check_psd(f: Any, P: Any) -> tuple[np.ndarray, np.ndarray, float]:
    f = np.asarray(f, dtype=float)
    P = np.asarray(P, dtype=float)
    if f.ndim != 1 or P.shape != f.shape or f.size < 3:
        raise SpectrumError(f"the PSD must be two 1-D arrays of equal length >= 3 (bins [Hz], PSD); got shapes "
                            f"{f.shape} and {P.shape}")
    if not (np.all(np.isfinite(f)) and np.all(np.isfinite(P))):
        raise SpectrumError("the PSD or its bins hold non-finite values", "non_finite")
    df = _bin_spacing(f)
    if f[0] > PEAK_BAND[0] + 1e-9 or f[-1] < PEAK_BAND[1] - 1e-9:
        raise SpectrumError(f"the PSD bins {f[0]:g}-{f[-1]:g} Hz do not cover the peak band "
                            f"{PEAK_BAND[0]:g}-{PEAK_BAND[1]:g} Hz")
    if np.any(P <= 0):
        raise SpectrumError("the PSD must be > 0 in every bin (the features use ln P); a zero bin means a "
                            "constant or digitally silent record")
    return f, P, df


def _band(f: np.ndarray, df: float) -> tuple[int, int]:
    tol = 1e-9 * df
    lo = int(np.searchsorted(f, PEAK_BAND[0] - tol, side="left"))
    hi = int(np.searchsorted(f, PEAK_BAND[1] + tol, side="right"))
    return lo, hi


def _coarse_peak(f: np.ndarray, lnP: np.ndarray, lo: int, hi: int, df: float) -> tuple[int, float, bool]:
    """k*, the first argmax over the band, its 3-point log-parabola f_p [Hz], and the edge flag.

    Where the argmax is the band's first or last bin (a spectrum rising into the band edge: drift below
    2 Hz, a mains or wheel line at 50 Hz), the largest interior maximum that is a peak -- ln P smoothed over
    5 bins falls by ln LOW_PEAK_TO_FLOOR on both sides within the fit window's half width -- is the peak
    instead: a resolved
    mode inside the band is never passed over for the band edge. The edge flag is set only where there is
    no such peak (a spectrum falling from the edge, as 1/f^2 noise, has none).
    """
    band = lnP[lo:hi]
    k = lo + int(np.argmax(band))
    edge = k == lo or k == hi - 1
    if edge and hi - lo >= 7:
        sm = np.convolve(band, np.ones(5) / 5.0, mode="same")  # ln P over 0.5 Hz: a mode survives, scatter not
        inner = np.flatnonzero((sm[1:-1] > sm[:-2]) & (sm[1:-1] >= sm[2:])) + 1
        inner = inner[(inner >= 2) & (inner < band.size - 2)]
        drop = math.log(LOW_PEAK_TO_FLOOR)
        peaks = []
        for i in inner:
            w = max(1, int(round(_half_width(float(f[lo + i])) / df)))
            left, right = sm[max(2, i - w):i + 1], sm[i:min(band.size - 2, i + w + 1)]
            if sm[i] - left.min() >= drop and sm[i] - right.min() >= drop:
                peaks.append(i - 2 + int(np.argmax(band[i - 2:i + 3])))
        if peaks:
            k = lo + max(peaks, key=lambda i: band[i])
            edge = False
    fp = float(f[k])
    if 0 < k < f.size - 1:
        lm, l0, lp = lnP[k - 1], lnP[k], lnP[k + 1]
        den = lm - 2.0 * l0 + lp
        if den < 0:
            fp = float(f[k] + df * 0.5 * (lm - lp) / den)
    return k, fp, edge


def _band_integral(f: np.ndarray, P: np.ndarray, lo: float, hi: float) -> float:
    """Integral of the piecewise-linear interpolant of P over [lo, hi], fractional end bins included [P Hz]."""
    lo = max(lo, float(f[0]))
    hi = min(hi, float(f[-1]))
    i0 = int(np.searchsorted(f, lo, side="right"))
    i1 = int(np.searchsorted(f, hi, side="left"))
    x = np.concatenate(([lo], f[i0:i1], [hi]))
    y = np.concatenate(([np.interp(lo, f, P)], P[i0:i1], [np.interp(hi, f, P)]))
    return float(np.trapezoid(y, x))


def _interp_rows(f: np.ndarray, Q: np.ndarray, x: float) -> np.ndarray:
    """The linear interpolant of every row of Q (m, K) on the bins ``f`` at ``x`` [Hz] (f[0] <= x <= f[-1])."""
    j = min(max(int(np.searchsorted(f, x, side="right")) - 1, 0), f.size - 2)
    t = (x - f[j]) / (f[j + 1] - f[j])
    return Q[:, j] * (1.0 - t) + Q[:, j + 1] * t


def amplitude_sensitivity(f: Any, P: Any, dP: Any, fd: float, d_fd: Any, half_band: float, d_half_band: float
                          ) -> np.ndarray:
    """First-order change of a band amplitude A = sqrt(integral of P over fd +- B) (BENCH.md 5.2 step 3,
    9.3) when P moves along each row of ``dP`` and fd by ``d_fd``: dA = [int dP + P(fd + B) d(fd + B)
    - P(fd - B) d(fd - B)] / (2 A), the integral that of :func:`_band_integral` (linear in P).

    Parameters
    ----------
    f, P : array_like
        Bins (K,) [Hz] and PSD (K,) [(m/s)^2/Hz].
    dP : array_like
        (m, K) directions of change of P [(m/s)^2/Hz per unit].
    fd : float
        Band centre [Hz].
    d_fd : array_like
        (m,) its change along each direction [Hz per unit].
    half_band, d_half_band : float
        B [Hz] and dB / d fd [-].

    Returns
    -------
    numpy.ndarray
        (m,) dA [m/s per unit].
    """
    f = np.asarray(f, dtype=float)
    P = np.asarray(P, dtype=float)
    dP = np.atleast_2d(np.asarray(dP, dtype=float))
    d_fd = np.asarray(d_fd, dtype=float)
    lo, hi = fd - half_band, fd + half_band
    d_lo, d_hi = d_fd * (1.0 - d_half_band), d_fd * (1.0 + d_half_band)
    if lo < f[0]:
        lo, d_lo = float(f[0]), np.zeros_like(d_fd)
    if hi > f[-1]:
        hi, d_hi = float(f[-1]), np.zeros_like(d_fd)
    i0 = int(np.searchsorted(f, lo, side="right"))
    i1 = int(np.searchsorted(f, hi, side="left"))
    x = np.concatenate(([lo], f[i0:i1], [hi]))
    rows = np.concatenate([_interp_rows(f, dP, lo)[:, None], dP[:, i0:i1], _interp_rows(f, dP, hi)[:, None]], axis=1)
    d_int = np.trapezoid(rows, x, axis=1)
    ends = _interp_rows(f, P[None, :], lo)[0], _interp_rows(f, P[None, :], hi)[0]
    d_int = d_int + ends[1] * d_hi - ends[0] * d_lo
    amp = math.sqrt(max(_band_integral(f, P, lo, hi), 0.0))
    return d_int / (2.0 * amp) if amp > 0 else np.full(d_fd.shape, np.nan)


def _amplitude(f: np.ndarray, P: np.ndarray, fd: float) -> float:
    B = max(AMPLITUDE_BAND_MIN, AMPLITUDE_BAND_REL * fd)
    return math.sqrt(max(_band_integral(f, P, fd - B, fd + B), 0.0))


def _order_flags(flags: set[str]) -> tuple[str, ...]:
    return tuple(name for name in FLAGS if name in flags)


def features_from_psd(f: Any, P: Any, *, start: PeakFit | None = None, guess: PeakFit | None = None
                      ) -> tuple[float, float, float, bool, tuple[str, ...], PeakFit | None]:
    """The deterministic features of one PSD (BENCH.md section 5.2).

    The same code runs for a measured record (its mean Welch PSD) and for a prediction (the expected Welch
    PSD of :func:`calibration.features.welch.expected_welch`).

    Parameters
    ----------
    f : array_like
        Uniformly spaced bins [Hz] covering 2-50 Hz (normally the Welch bins 0.1-60 Hz, bin 0 dropped).
    P : array_like
        One-sided velocity PSD on ``f``, > 0 [(m/s)^2/Hz].
    start : PeakFit, optional
        Warm start: the fit begins on the window about ``start.natural_frequency`` with ``start``'s
        parameters (background re-expressed about that centre), instead of the coarse peak and the initial
        values of section 5.2, and may stop after one pass. Used for the jackknife replicates of a record
        (section 5.3); a prediction should normally pass ``None`` (cold start, 2-5 passes), so that it is
        extracted exactly like the record's own spectrum.
    guess : PeakFit, optional
        The fit of a similar spectrum (a sibling channel of the same run: the same modes, another spot):
        only the starting values of the first pass (its peak and background scaled to this spectrum's level),
        found faster by Newton's steps. The passes and their windows are the cold start's and every pass
        ends at its polished minimum, so the features equal the cold start's to round-off (1e-12
        relative); where Newton's steps from the guess fail, the cold start is used.

    Returns
    -------
    frequency_hz : float
        f_d: fitted f_n if resolved, else the coarse-peak parabola f_p [Hz].
    amplitude : float
        A_d = sqrt(integral of P over f_d +- B), B = max(0.5 Hz, 0.1 f_d) [sqrt of P's unit times Hz: m/s].
    zeta : float
        zeta_d [-]; NaN if unresolved or at the edge.
    resolved : bool
        2 zeta f_n >= delta_f / 2.
    flags : tuple[str, ...]
        Subset of ``edge``, ``unresolved``, ``low_peak_to_floor`` (:data:`FLAGS`).
    fit_state : PeakFit or None
        The peak fit; None at the edge (no fit is done: the run has no valid peak).

    Raises
    ------
    SpectrumError
        Non-finite or non-positive PSD, non-uniform bins, bins not covering 2-50 Hz.
    """
    f, P, df = _check_psd(f, P)
    lnP = np.log(P)
    lo, hi = _band(f, df)
    k, fp, edge = _coarse_peak(f, lnP, lo, hi, df)
    flags: set[str] = set()
    if P[k] / float(np.median(P[lo:hi])) < LOW_PEAK_TO_FLOOR:
        flags.add("low_peak_to_floor")
    if edge:
        flags.add("edge")
        return fp, _amplitude(f, P, fp), math.nan, False, _order_flags(flags), None
    state = _fit_peak(f, P, lnP, fp, df, start, guess=guess if start is None else None)
    fn, zeta = state.natural_frequency, state.zeta
    resolved = state.resolved
    if not resolved:
        flags.add("unresolved")
    fd = fn if resolved else fp
    return fd, _amplitude(f, P, fd), (zeta if resolved else math.nan), bool(resolved), _order_flags(flags), state


def unresolved_features(f: Any, P: Any) -> tuple[float, float]:
    """(f_d [Hz], A_d [m/s]) that :func:`features_from_psd` gives for a PSD on its unresolved branch (not at the
    edge), without the peak fit: the coarse-peak parabola f_p and the band RMS about it (BENCH.md 5.2). Equal to
    :func:`features_from_psd`'s values wherever its fit finds the peak unresolved (a tone: a limit cycle).

    Parameters
    ----------
    f : array_like
        Uniformly spaced bins [Hz], as for :func:`features_from_psd`.
    P : array_like
        One-sided velocity PSD on ``f``, > 0 [(m/s)^2/Hz].
    """
    f, P, df = _check_psd(f, P)
    lo, hi = _band(f, df)
    _, fp, _ = _coarse_peak(f, np.log(P), lo, hi, df)
    return fp, _amplitude(f, P, fp)


def _directional(f: np.ndarray, P: np.ndarray, dP: np.ndarray, d_fd: np.ndarray,
                 value: Callable[[np.ndarray, float], float], fd: float) -> np.ndarray:
    """d value(P, f_d) along each direction (dP row, d f_d), by a central difference of relative size 1e-4."""
    out = np.empty(dP.shape[0])
    for i in range(dP.shape[0]):
        scale = float(np.max(np.abs(dP[i] / P)))
        eps = 1e-4 / scale if scale > 0 else 1.0
        out[i] = (value(P + eps * dP[i], fd + eps * d_fd[i]) - value(P - eps * dP[i], fd - eps * d_fd[i])) / (2 * eps)
    return out


def feature_sensitivity(f: Any, P: Any, dP: Any, state: PeakFit | None, resolved: bool) -> np.ndarray:
    """First-order change of the features (f_d, A_d, zeta_d) of :func:`features_from_psd` when the PSD
    moves along each row of ``dP``, without re-fitting: the prediction's uncertainty path.

    Resolved peak: the fit's minimiser moves by dx = -H^-1 J^T d(ln P) on the fit window (the implicit-function
    theorem of :func:`calibration.features.sensitivity.minimiser_sensitivity`, with the exact Hessian of
    :func:`calibration.features.peak._cost_hessian`; window held at the fit's), so d f_d = dx_fn and
    d zeta_d = zeta dx_(ln zeta). Unresolved: f_d is the coarse log-parabola peak, differenced. A_d
    (section 5.2 step 3) moves with P and with its band's ends (:func:`amplitude_sensitivity`). Equal to the
    difference of re-fitted features to first order (``tests/calibration/features/test_feature_sensitivity.py``
    compares them).

    Parameters
    ----------
    f : array_like
        Bins (K,) [Hz], as given to :func:`features_from_psd`.
    P : array_like
        The PSD (K,) that was fitted [(m/s)^2/Hz].
    dP : array_like
        (m, K) directions of change of P [(m/s)^2/Hz per unit of the direction].
    state : PeakFit or None
        The fit of ``P`` (None at the edge: then f_d is the coarse peak and zeta_d NaN).
    resolved : bool
        The peak of ``P`` is resolved.

    Returns
    -------
    numpy.ndarray
        (3, m): d f_d [Hz], d A_d [m/s], d zeta_d [-] per unit of each direction (NaN where undefined).
    """
    f, P, df = _check_psd(f, P)
    dP = np.atleast_2d(np.asarray(dP, dtype=float))
    lnP = np.log(P)
    m = dP.shape[0]
    d_zeta = np.full(m, np.nan)
    if resolved and state is not None:
        x = np.asarray(state.params, dtype=float)
        tol = 1e-9 * df
        lo = int(np.searchsorted(f, state.centre - state.half_width - tol, side="left"))
        hi = int(np.searchsorted(f, state.centre + state.half_width + tol, side="right"))
        fw, lw = f[lo:hi], lnP[lo:hi]

        M, JM = _model(x, fw, state.centre, df, True)
        r = lw - np.log(M)
        H = _cost_hessian(x, fw, state.centre, df, r, M, JM, central=True)
        # dx = -H^-1 J_r^T dr, J_r = -J_M / M, dr = dP / P (calibration.features.sensitivity.minimiser_sensitivity)
        dx = np.linalg.solve(H, (JM / M[:, None]).T @ (dP[:, lo:hi] / P[lo:hi]).T)
        d_fd = dx[1]
        d_zeta = math.exp(x[2]) * dx[2]
    else:
        lo, hi = _band(f, df)

        def fp(Q: np.ndarray, _fd: float) -> float:
            return _coarse_peak(f, np.log(Q), lo, hi, df)[1]

        d_fd = _directional(f, P, dP, np.zeros(m), fp, 0.0)
    fd = state.natural_frequency if (resolved and state is not None) else _coarse_peak(f, lnP, *_band(f, df), df)[1]
    wide = AMPLITUDE_BAND_REL * fd > AMPLITUDE_BAND_MIN
    d_amp = amplitude_sensitivity(f, P, dP, fd, d_fd, max(AMPLITUDE_BAND_MIN, AMPLITUDE_BAND_REL * fd),
                                  AMPLITUDE_BAND_REL if wide else 0.0)
    return np.vstack([d_fd, d_amp, d_zeta])


def _replicate(f: np.ndarray, P: np.ndarray, df: float, state: PeakFit, resolved: bool,
               max_nfev: int | None = None) -> tuple[float, float, float]:
    """(f_d, A_d, zeta_d) of a replicate spectrum with the record's branch (resolved or not), warm-started."""
    if resolved:
        lnP = np.log(P)
        fit = _fit_peak(f, P, lnP, state.coarse_frequency, df, state, max_nfev)
        fd, zeta = fit.natural_frequency, fit.zeta
    else:
        lo, hi = _band(f, df)
        _, fd, _ = _coarse_peak(f, np.log(P), lo, hi, df)
        zeta = math.nan
    return fd, _amplitude(f, P, fd), zeta


# ===================================================================================== Features

def _num(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def _unnum(x: Any) -> float:
    return math.nan if x is None else float(x)


@dataclass(frozen=True, eq=False)
class Features:
    """The bench features of one record or prediction (BENCH.md section 5).

    Attributes
    ----------
    frequency_hz, frequency_std : float
        Dominant frequency f_d and its standard uncertainty [Hz].
    amplitude, amplitude_std : float
        Band-RMS velocity amplitude A_d and its standard uncertainty [m/s].
    zeta, zeta_std : float
        Peak damping feature zeta_d and its standard uncertainty [-]; NaN when unresolved (or at the edge).
    resolved : bool
        The peak is resolved (2 zeta f_n >= delta_f/2); False for tones (limit cycles).
    flags : tuple[str, ...]
        Quality flags, a subset of :data:`FLAGS` in that order.
    psd_freq : numpy.ndarray
        Bins of the reduced PSD, 0.1-60 Hz [Hz].
    psd : numpy.ndarray
        Mean Welch PSD on ``psd_freq``, velocity [(m/s)^2/Hz].
    n_segments : int
        Welch segments M averaged (0 for a prediction from an expected spectrum).
    algorithm_version : str
        :data:`ALGORITHM_VERSION` that produced them.

    Stds are NaN when no uncertainty was computed (``uncertainty=False``) or for an ``edge`` record.
    Equality compares every field, arrays by value.
    """

    frequency_hz: float
    frequency_std: float
    amplitude: float
    amplitude_std: float
    zeta: float
    zeta_std: float
    resolved: bool
    flags: tuple[str, ...]
    psd_freq: np.ndarray
    psd: np.ndarray
    n_segments: int
    algorithm_version: str = ALGORITHM_VERSION
    #: (M, 3) delete-one-segment replicates of (f_d, A_d, zeta_d) (section 5.3), for the correlation of the
    #: features of one run (:func:`calibration.features.channels.feature_correlation`); not stored, not compared.
    replicates: np.ndarray | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        for name in ("psd_freq", "psd"):
            a = np.array(getattr(self, name), dtype=float)
            a.setflags(write=False)
            object.__setattr__(self, name, a)
        object.__setattr__(self, "flags", tuple(self.flags))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Features):
            return NotImplemented
        scalars = ("frequency_hz", "frequency_std", "amplitude", "amplitude_std", "zeta", "zeta_std")
        return (all(_same(getattr(self, n), getattr(other, n)) for n in scalars)
                and self.resolved == other.resolved and self.flags == other.flags
                and self.n_segments == other.n_segments and self.algorithm_version == other.algorithm_version
                and np.array_equal(self.psd_freq, other.psd_freq) and np.array_equal(self.psd, other.psd))

    __hash__ = None  # type: ignore[assignment]

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict: NaN becomes None, arrays become lists (strict JSON, no NaN tokens)."""
        return {
            "algorithm_version": self.algorithm_version,
            "frequency_hz": _num(self.frequency_hz), "frequency_std": _num(self.frequency_std),
            "amplitude": _num(self.amplitude), "amplitude_std": _num(self.amplitude_std),
            "zeta": _num(self.zeta), "zeta_std": _num(self.zeta_std),
            "resolved": bool(self.resolved), "flags": list(self.flags), "n_segments": int(self.n_segments),
            "psd_freq": self.psd_freq.tolist(), "psd": self.psd.tolist(),
        }

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> Features:
        """Inverse of :meth:`to_dict`: ``data`` is its dict (None becomes NaN)."""
        return cls(
            frequency_hz=_unnum(data["frequency_hz"]), frequency_std=_unnum(data["frequency_std"]),
            amplitude=_unnum(data["amplitude"]), amplitude_std=_unnum(data["amplitude_std"]),
            zeta=_unnum(data.get("zeta")), zeta_std=_unnum(data.get("zeta_std")),
            resolved=bool(data["resolved"]), flags=tuple(data.get("flags", ())),
            psd_freq=np.asarray(data["psd_freq"], dtype=float), psd=np.asarray(data["psd"], dtype=float),
            n_segments=int(data["n_segments"]), algorithm_version=data.get("algorithm_version", ALGORITHM_VERSION),
        )


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def _clipped(x: np.ndarray) -> bool:
    """At least max(10, 0.1 % of N) samples equal to the record's maximum, or to its minimum."""
    need = max(CLIP_MIN_COUNT, CLIP_FRACTION * x.size)
    return bool(np.count_nonzero(x == x.max()) >= need or np.count_nonzero(x == x.min()) >= need)


def _jackknife_u(values: np.ndarray) -> float:
    """sqrt(1 + 2 rho) * sqrt((M - 1)/M sum (theta_i - mean)^2) (BENCH.md section 5.3)."""
    m = values.size
    return math.sqrt(1.0 + 2.0 * RHO) * math.sqrt((m - 1) / m * float(np.sum((values - values.mean()) ** 2)))


def measure_features(samples: Any, fs: float, quantity: str = "velocity", *, uncertainty: bool = True) -> Features:
    """Bench features of a measured record, with their uncertainties and quality flags (BENCH.md section 5).

    Parameters
    ----------
    samples : array_like
        The steady-speed part of the record, 1-D, in SI units of ``quantity`` [m/s, m or m/s^2]; >= 30 s.
    fs : float
        Sampling rate [Hz], > 120 Hz.
    quantity : str
        ``velocity`` (default), ``displacement`` or ``acceleration``.
    uncertainty : bool
        Compute the jackknife uncertainties (section 5.3) and the ``non_stationary`` flag; otherwise the
        stds are NaN (M + 1 fewer peak fits).

    Returns
    -------
    Features

    Raises
    ------
    SpectrumError
        Empty, non-finite, constant or too short record, fs <= 120 Hz, unknown quantity.

    Notes
    -----
    Two readings of BENCH.md 5.3 that the text leaves open:

    - A jackknife replicate keeps the record's branch: for a resolved record its f_d is the fitted f_n of the
      replicate, for an unresolved one the replicate's parabola f_p (no fit), even if the replicate alone
      would fall on the other side of the resolved test. theta_(-i) is then one smooth functional.
    - The replicate fits start on the window about the record's fitted f_n with its parameters; as that
      start is already re-centred, one pass that moves the centre by < 1e-4 Hz ends a replicate's fit
      (the record's own fit does 2-5 passes).
    """
    fs = _check_fs(fs)
    quantity = _check_quantity(quantity)
    x = _check_samples(samples, fs)
    f, segs = _velocity_periodograms(x, fs, quantity)
    M = segs.shape[0]
    total = segs.sum(axis=0)
    mean = total / M
    fd, amp, zeta, resolved, flags_full, state = features_from_psd(f, mean)
    flags = set(flags_full)
    if _clipped(x):
        flags.add("clipping")
    nan = math.nan
    u_f = u_a = u_z = nan
    if uncertainty and state is not None:
        df = state.df
        reps = np.array([_replicate(f, (total - segs[i]) / (M - 1), df, state, resolved) for i in range(M)])
        u_f = max(_jackknife_u(reps[:, 0]), FLOOR_FREQUENCY)
        u_a = max(_jackknife_u(reps[:, 1]), FLOOR_AMPLITUDE_REL * amp)
        u_z = max(_jackknife_u(reps[:, 2]), FLOOR_ZETA) if resolved else nan
        for group in np.array_split(np.arange(M), NONSTAT_GROUPS):
            m = group.size
            fg, _, _ = _replicate(f, segs[group].mean(axis=0), df, state, resolved, NONSTAT_MAX_NFEV)
            if abs(fg - fd) > NONSTAT_Z * u_f * math.sqrt(M / m - 1.0):
                flags.add("non_stationary")
                break
    return Features(float(fd), u_f, float(amp), u_a, float(zeta), u_z, bool(resolved), _order_flags(flags),
                    f, mean, int(M), replicates=reps if uncertainty and state is not None else None)

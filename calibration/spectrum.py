"""Bench spectral features: Welch PSD, dominant frequency, amplitude, damping feature, uncertainties.

This module is the *one* definition of the bench features of BENCH.md section 5. It is applied to measured
records (:func:`measure_features`, used by ingestion) and, through :func:`features_from_psd` and
:func:`expected_welch`, to predicted spectra (the bench forward model, BENCH.md section 4). Both paths run
the same code, so measurement and prediction share every detail of the definition.

Pipeline of a record (BENCH.md section 5):

1. :func:`welch_segments` -- per-segment Welch periodograms (section 5.1): scipy's periodic Hann window of
   10 s, 50 % overlap, constant detrend, density scaling, one-sided; bins 0.1-60 Hz. Displacement and
   acceleration records are converted to velocity per periodogram (section 6).
2. :func:`features_from_psd` on the mean periodogram -- coarse peak, kernel-convolved SDOF peak fit with a
   log-linear background, resolved test, band-RMS amplitude (section 5.2). Every pass of the fit is
   polished by Newton's steps to its minimum, so the features do not depend on where the fit starts: a
   sibling channel's fit (the same run, another spot) may start the next one.
3. Delete-one-segment jackknife over the segments (section 5.3), with the fits warm-started from the
   full-record fit; inflation sqrt(1 + 2 rho) for the 50 % overlap, and floors.
4. Quality flags (:data:`FLAGS`) for records that are suspicious but usable.

Units: frequencies [Hz], velocity PSD [(m/s)^2/Hz], amplitude [m/s], damping feature [-].
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.fft
import scipy.linalg
import scipy.signal
import scipy.sparse
from numba import njit
from scipy.optimize import least_squares

from calibration.errors import ShimmyError
from calibration.lines import CONDITIONING_PARAMS

#: Version of the feature algorithm; stored with every feature row. Bump it whenever any number in
#: :data:`ANALYSIS_PARAMS` or any step of the definition changes.
ALGORITHM_VERSION = "bench-features/3"

# --- BENCH.md section 5.1: Welch estimate -----------------------------------------------------------
#: Welch segment length [s]; nperseg = round(SEGMENT_DURATION * fs), bin spacing 1/SEGMENT_DURATION [Hz].
SEGMENT_DURATION = 10.0
#: Minimum number of Welch segments (a 30 s record with 50 % overlap).
MIN_SEGMENTS = 5
#: Upper end of the used bins [Hz]; bin 0 (DC) is dropped.
F_MAX = 60.0
#: Record quantities accepted by :func:`measure_features`; features are computed on velocity (section 6).
QUANTITIES = ("velocity", "displacement", "acceleration")

# --- BENCH.md section 5.2: features ------------------------------------------------------------------
#: Band of the coarse peak search [Hz].
PEAK_BAND = (2.0, 50.0)
#: Expected-periodogram kernel (section 4): oversampling of the bin spacing and half width [bins].
KERNEL_OVERSAMPLE = 16
KERNEL_HALF_WIDTH_BINS = 8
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


class SpectrumError(ShimmyError):
    """A record or spectrum that the bench feature extraction cannot analyse.

    Attributes
    ----------
    code : str
        Machine-readable reason: ``empty``, ``shape``, ``non_finite``, ``sampling_rate``, ``too_short``,
        ``constant``, ``quantity`` or ``spectrum``.
    """

    def __init__(self, message: str, code: str = "spectrum") -> None:
        super().__init__(message)
        self.code = code


# ============================================================================================ Welch

@dataclass(frozen=True)
class _Layout:
    nperseg: int
    step: int
    n_segments: int
    df: float
    k_max: int


def _layout(n_samples: int, fs: float) -> _Layout:
    nperseg = int(round(SEGMENT_DURATION * fs))
    step = nperseg - nperseg // 2
    m = 0 if n_samples < nperseg else 1 + (n_samples - nperseg) // step
    df = fs / nperseg
    k_max = int(math.floor(F_MAX / df * (1.0 + 1e-12)))
    return _Layout(nperseg, step, m, df, k_max)


def _check_fs(fs: Any) -> float:
    try:
        fs = float(fs)
    except (TypeError, ValueError):
        raise SpectrumError(f"sampling rate fs = {fs!r} is not a number [Hz]", "sampling_rate") from None
    if not math.isfinite(fs) or fs <= 2.0 * F_MAX:
        raise SpectrumError(
            f"sampling rate fs = {fs:g} Hz is too low for the 0.1-{F_MAX:g} Hz analysis band: fs must be "
            f"> {2.0 * F_MAX:g} Hz (Nyquist frequency above {F_MAX:g} Hz); bench records are typically "
            f"sampled at 2-25 kHz (BENCH.md sections 5.1, 6)", "sampling_rate")
    return fs


def _check_quantity(quantity: Any) -> str:
    q = quantity.strip().lower() if isinstance(quantity, str) else quantity
    if q not in QUANTITIES:
        raise SpectrumError(
            f"unknown record quantity {quantity!r}: expected one of {', '.join(map(repr, QUANTITIES))} "
            f"(features are computed on velocity; a displacement or acceleration record is converted in the "
            f"spectral domain, BENCH.md section 6)", "quantity")
    return q


def _check_samples(samples: Any, fs: float) -> np.ndarray:
    x = np.asarray(samples)
    if x.size == 0:
        raise SpectrumError(
            f"the record is empty: no samples were given; at least {(MIN_SEGMENTS + 1) * SEGMENT_DURATION / 2:g} s "
            f"of samples are needed (BENCH.md section 5.1)", "empty")
    if x.ndim != 1:
        x = np.squeeze(x)
        if x.ndim != 1:
            raise SpectrumError(f"samples must be a 1-D array of one channel; got shape {np.shape(samples)}",
                                "shape")
    if not (np.issubdtype(x.dtype, np.floating) or np.issubdtype(x.dtype, np.integer)):
        raise SpectrumError(f"samples must be real numbers; got dtype {x.dtype}", "shape")
    x = np.ascontiguousarray(x, dtype=np.float64)
    bad = ~np.isfinite(x)
    if bad.any():
        i = int(np.argmax(bad))
        raise SpectrumError(
            f"the record contains {int(bad.sum())} non-finite samples (NaN or inf), the first at index {i} "
            f"(t = {i / fs:.6g} s); repair or cut them before the spectral analysis", "non_finite")
    lay = _layout(x.size, fs)
    if lay.n_segments < MIN_SEGMENTS:
        need_s = (MIN_SEGMENTS + 1) * SEGMENT_DURATION / 2
        need = lay.nperseg + (MIN_SEGMENTS - 1) * lay.step
        raise SpectrumError(
            f"the record is {x.size / fs:.6g} s long ({x.size} samples at {fs:g} Hz), which gives "
            f"{lay.n_segments} Welch segment(s) of {SEGMENT_DURATION:g} s; at least {need_s:g} s ({need} samples, "
            f"{MIN_SEGMENTS} segments with 50 % overlap) is needed, and 180 s is recommended "
            f"(BENCH.md section 5.1)", "too_short")
    if x[0] == x[-1] and np.all(x == x[0]):
        raise SpectrumError(f"the record is constant (every sample is {x[0]:g}): there is no spectrum to analyse",
                            "constant")
    return x


def welch_segments(samples: Any, fs: float, quantity: str = "velocity") -> tuple[np.ndarray, np.ndarray]:
    """Per-segment Welch periodograms of a record, converted to velocity (BENCH.md sections 5.1 and 6).

    Equivalent to the columns of ``scipy.signal.spectrogram(x, fs, window='hann', nperseg=round(10 fs),
    noverlap=nperseg // 2, detrend='constant', scaling='density', mode='psd')`` on the bins 0.1-60 Hz;
    their mean is ``scipy.signal.welch`` with the same settings. Segments start at sample 0; samples after
    the last full segment are unused.

    Parameters
    ----------
    samples : array_like
        The steady-speed part of the record, 1-D, in SI units of ``quantity`` [m/s, m or m/s^2].
    fs : float
        Sampling rate [Hz], > 120 Hz.
    quantity : str
        ``velocity``, ``displacement`` or ``acceleration``. Displacement periodograms are multiplied by
        (2 pi f)^2, acceleration ones divided by it.

    Returns
    -------
    f : numpy.ndarray
        The used bins f_k = k fs/nperseg, 0 < f_k <= 60 Hz [Hz] (k = 1..600 for an integer fs), shape (K,).
    periodograms : numpy.ndarray
        One-sided velocity periodograms, shape (M, K) [(m/s)^2/Hz].

    Raises
    ------
    SpectrumError
        Empty, non-finite, constant or too short (< 30 s) record, fs <= 120 Hz, unknown quantity.
    """
    fs = _check_fs(fs)
    quantity = _check_quantity(quantity)
    return _velocity_periodograms(_check_samples(samples, fs), fs, quantity)


def _velocity_periodograms(x: np.ndarray, fs: float, quantity: str) -> tuple[np.ndarray, np.ndarray]:
    f, periodograms = _periodograms(x, fs, _layout(x.size, fs))
    if quantity != "velocity":
        w2 = (2.0 * np.pi * f) ** 2
        if quantity == "displacement":
            periodograms *= w2
        else:
            periodograms /= w2
    return f, periodograms


def _periodograms(x: np.ndarray, fs: float, lay: _Layout) -> tuple[np.ndarray, np.ndarray]:
    """Detrended, Hann-windowed rFFT periodograms of the segments on bins 1..k_max, in chunks."""
    n, k = lay.nperseg, lay.k_max
    win = scipy.signal.get_window("hann", n)
    scale = 2.0 / (fs * float(np.dot(win, win)))  # one-sided density (bins 1..k_max are never DC/Nyquist)
    view = np.lib.stride_tricks.sliding_window_view(x, n)[:: lay.step][: lay.n_segments]
    out = np.empty((lay.n_segments, k))
    chunk = max(1, (1 << 22) // n)
    for i in range(0, lay.n_segments, chunk):
        seg = view[i:i + chunk]
        y = seg - seg.mean(axis=1, keepdims=True)
        y *= win
        X = scipy.fft.rfft(y, axis=1, overwrite_x=True)[:, 1:k + 1]
        out[i:i + chunk] = scale * (X.real ** 2 + X.imag ** 2)
    f = np.arange(1, k + 1) * lay.df
    return f, out


def welch_psd(samples: Any, fs: float, quantity: str = "velocity") -> tuple[np.ndarray, np.ndarray]:
    """Mean Welch PSD of a record in velocity on the bins 0.1-60 Hz (BENCH.md section 5.1).

    Parameters
    ----------
    samples : array_like
        The steady-speed part of the record, 1-D, in SI units of ``quantity`` [m/s, m or m/s^2].
    fs : float
        Sampling rate [Hz].
    quantity : str
        ``velocity``, ``displacement`` or ``acceleration`` (as :func:`welch_segments`).

    Returns
    -------
    f : numpy.ndarray
        Bins [Hz].
    psd : numpy.ndarray
        Velocity PSD [(m/s)^2/Hz], the mean of :func:`welch_segments`.
    """
    f, segs = welch_segments(samples, fs, quantity)
    return f, segs.mean(axis=0)


# ============================================================================ Hann kernel (section 4)

def _sinc_d(y: np.ndarray, s: np.ndarray, c: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """sinc(y) = sin(pi y)/(pi y) and its derivative, given s = sin(pi y), c = cos(pi y); stable at y -> 0."""
    small = np.abs(y) < 1e-2
    ys = np.where(small, 1.0, y)
    v = s / (np.pi * ys)
    d = (c - v) / ys
    if small.any():
        z2 = (np.pi * y[small]) ** 2
        v[small] = 1.0 - z2 / 6.0 * (1.0 - z2 / 20.0 * (1.0 - z2 / 42.0))
        d[small] = -np.pi * np.pi * y[small] / 3.0 * (1.0 - z2 / 10.0 * (1.0 - z2 / 28.0))
    return v, d


def _hann_h(x: np.ndarray, derivative: bool = False) -> tuple[np.ndarray, np.ndarray | None]:
    """h(x) = sinc(x)/2 + sinc(x-1)/4 + sinc(x+1)/4 (continuous Hann window transform, x in bins), and h'."""
    x = np.asarray(x, dtype=float)
    if x.ndim == 0:
        h, hp = _hann_h(x[None], derivative)
        return h[0], (hp[0] if hp is not None else None)
    s = np.sin(np.pi * x)
    c = np.cos(np.pi * x)
    v0, d0 = _sinc_d(x, s, c)
    vm, dm = _sinc_d(x - 1.0, -s, -c)
    vp, dp = _sinc_d(x + 1.0, -s, -c)
    h = 0.5 * v0 + 0.25 * (vm + vp)
    return h, (0.5 * d0 + 0.25 * (dm + dp)) if derivative else None


@lru_cache(maxsize=1)
def _kernel_c0() -> float:
    """c0 = 16 / sum_m h(m/16)^2, so that K(nu) = (c0/df) h(nu/df)^2 and sum_m K_m delta = 1."""
    m = np.arange(-KERNEL_OVERSAMPLE * KERNEL_HALF_WIDTH_BINS, KERNEL_OVERSAMPLE * KERNEL_HALF_WIDTH_BINS + 1)
    h, _ = _hann_h(m / KERNEL_OVERSAMPLE)
    return KERNEL_OVERSAMPLE / float(np.sum(h * h))


def hann_kernel(nu: Any, df: float = 1.0 / SEGMENT_DURATION) -> np.ndarray:
    """Expected-periodogram kernel K(nu) of the 10 s Hann window, truncated and normalised (BENCH.md section 4).

    K(nu) = c [sinc(x)/2 + sinc(x - 1)/4 + sinc(x + 1)/4]^2 with x = nu/df, zero for |x| > 8; c is such that
    the discrete sum over the grid nu_m = m df/16, m = -128..128, gives sum_m K(nu_m) df/16 = 1.

    Parameters
    ----------
    nu : array_like
        Frequency offset [Hz].
    df : float
        Welch bin spacing, the reciprocal of the segment duration [Hz].

    Returns
    -------
    numpy.ndarray
        K(nu) [1/Hz], the shape of ``nu``.
    """
    x = np.asarray(nu, dtype=float) / df
    h, _ = _hann_h(x)
    return np.where(np.abs(x) <= KERNEL_HALF_WIDTH_BINS, _kernel_c0() / df * h * h, 0.0)


def hann_kernel_weights(df: float = 1.0 / SEGMENT_DURATION) -> tuple[np.ndarray, np.ndarray]:
    """Offsets and weights of the expected-Welch sum of BENCH.md section 4 step 2.

    Parameters
    ----------
    df : float
        Welch bin spacing [Hz] (0.1 Hz for 10 s segments).

    Returns
    -------
    nu : numpy.ndarray
        Offsets nu_m = m delta, delta = df/16, m = -128..128 [Hz], shape (257,).
    weights : numpy.ndarray
        K_m delta [-], shape (257,); they sum to 1.
    """
    m = np.arange(-KERNEL_OVERSAMPLE * KERNEL_HALF_WIDTH_BINS, KERNEL_OVERSAMPLE * KERNEL_HALF_WIDTH_BINS + 1)
    delta = df / KERNEL_OVERSAMPLE
    return m * delta, hann_kernel(m * delta, df) * delta


@lru_cache(maxsize=16)
def _lattice_plan(k_bytes: bytes, df: float) -> tuple[np.ndarray, np.ndarray, scipy.sparse.csr_matrix]:
    """Grid, gather index and the (K, G) sparse kernel matrix of the bins k df (the Welch lattice)."""
    k = np.frombuffer(k_bytes, dtype=np.int64)
    r = KERNEL_OVERSAMPLE * KERNEL_HALF_WIDTH_BINS
    m = np.arange(-r, r + 1)
    j = np.abs(KERNEL_OVERSAMPLE * k[:, None] - m[None, :])
    grid = np.arange(int(j.max()) + 1) * (df / KERNEL_OVERSAMPLE)
    _, w = hann_kernel_weights(df)
    rows = np.repeat(np.arange(k.size), m.size)
    # folded |f_k - m delta| can repeat a grid point: the duplicates' weights add, as in the gathered sum
    mat = scipy.sparse.csr_matrix((np.tile(w, k.size), (rows, j.ravel())), shape=(k.size, grid.size))
    mat.sum_duplicates()
    grid.setflags(write=False)  # cached: shared between calls
    j.setflags(write=False)
    return grid, j, mat


def _welch_plan(f_bins: Any, df: float) -> tuple[np.ndarray, np.ndarray, scipy.sparse.csr_matrix | None]:
    f = np.asarray(f_bins, dtype=float).ravel()
    if f.size == 0 or not np.all(np.isfinite(f)) or np.any(f < 0) or not (math.isfinite(df) and df > 0):
        raise SpectrumError("expected_welch needs finite bin frequencies >= 0 [Hz] and a bin spacing df > 0 [Hz]")
    kf = f / df
    k = np.rint(kf)
    if np.all(np.abs(kf - k) <= 1e-9 * np.maximum(1.0, k)):
        return _lattice_plan(k.astype(np.int64).tobytes(), float(df))
    nu, _ = hann_kernel_weights(df)
    grid = np.abs(f[:, None] - nu[None, :])
    return grid.ravel(), np.arange(grid.size).reshape(grid.shape), None


def expected_welch_grid(f_bins: Any, df: float = 1.0 / SEGMENT_DURATION) -> np.ndarray:
    """Frequencies at which :func:`expected_welch` evaluates the model PSD [Hz].

    For bins on the lattice f_k = k df (the Welch bins) these are j delta, j = 0..16 k_max + 128 -- every
    |f_k - m delta| of the sum is one of them, so a model PSD is evaluated at ~16 points per bin instead of
    257. Otherwise the flattened |f_k - m delta|.

    Parameters
    ----------
    f_bins : array_like
        Bin frequencies f_k [Hz].
    df : float
        Welch bin spacing [Hz].

    Returns
    -------
    numpy.ndarray
        1-D array of frequencies >= 0 [Hz].
    """
    return _welch_plan(f_bins, df)[0]


def expected_welch(f_bins: Any, psd: Callable[[np.ndarray], Any] | Any,
                   df: float = 1.0 / SEGMENT_DURATION) -> np.ndarray:
    """Expectation of the Welch estimate of a process with PSD S_v (BENCH.md section 4 step 2).

        P(f_k) = sum_{m=-128}^{128} S_v(|f_k - m delta|) K_m delta,   delta = df/16

    with the Hann kernel weights of :func:`hann_kernel_weights` (they sum to 1).

    Parameters
    ----------
    f_bins : array_like
        Bin frequencies f_k [Hz], shape (K,); normally the Welch bins 0.1-60 Hz.
    psd : callable or array_like
        The one-sided model PSD S_v [(m/s)^2/Hz]. Either a vectorised callable, called once with the 1-D array
        :func:`expected_welch_grid` (f_bins, df) [Hz] and returning S_v there with shape (..., G) -- leading
        dimensions (e.g. conditions) are kept -- or that array itself.
    df : float
        Welch bin spacing [Hz] (0.1 Hz).

    Returns
    -------
    numpy.ndarray
        Expected Welch PSD on ``f_bins``, shape (..., K) [(m/s)^2/Hz].
    """
    grid, index, mat = _welch_plan(f_bins, df)
    S = np.asarray(psd(grid) if callable(psd) else psd, dtype=float)
    if S.shape[-1:] != grid.shape:
        raise SpectrumError(f"the model PSD has shape {S.shape}; expected (..., {grid.size}) values on "
                            f"expected_welch_grid(f_bins, df)")
    if mat is not None:   # the lattice: one sparse product, no (..., K, 257) gather
        S2 = S.reshape(-1, grid.size)
        return np.asarray(mat @ S2.T).T.reshape(*S.shape[:-1], index.shape[0])
    _, w = hann_kernel_weights(df)
    return S[..., index] @ w


# ============================================================================= peak fit (section 5.2)

_GL_X, _GL_W = np.polynomial.legendre.leggauss(QUADRATURE_POINTS)


@dataclass(frozen=True)
class PeakFit:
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
        starts from when this fit is its ``guess`` (:func:`features_from_psd`). Not serialised.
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
    def natural_frequency(self) -> float:
        """Fitted f_n [Hz]."""
        return self.params[1]

    @property
    def zeta(self) -> float:
        """Fitted zeta [-]."""
        return math.exp(self.params[2])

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
    PSD of :func:`expected_welch`).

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
    theorem of :func:`calibration.lm.minimiser_sensitivity`, with the exact Hessian of :func:`_cost_hessian`;
    window held at the fit's), so d f_d = dx_fn and
    d zeta_d = zeta dx_(ln zeta). Unresolved: f_d is the coarse log-parabola peak, differenced. A_d
    (section 5.2 step 3) moves with P and with its band's ends (:func:`amplitude_sensitivity`). Equal to the
    difference of re-fitted features to first order (``tests/calibration/test_feature_sensitivity.py`` compares them).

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
        # dx = -H^-1 J_r^T dr, J_r = -J_M / M, dr = dP / P (calibration.lm.minimiser_sensitivity)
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
    #: features of one run (:func:`calibration.channels.feature_correlation`); not stored, not compared.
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

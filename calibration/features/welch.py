"""The Welch estimate of a bench record and its expectation for a model PSD (BENCH.md sections 4, 5.1, 6).

The spectrum half of the bench feature definition (:mod:`calibration.features`): the same Welch settings
serve a measured record (:func:`welch_segments`, :func:`welch_psd`) and a prediction (:func:`expected_welch`,
the expectation of the estimate of a process of known PSD, through the Hann kernel :func:`hann_kernel`).

1. :func:`welch_segments` -- per-segment Welch periodograms (section 5.1): scipy's periodic Hann window of
   10 s, 50 % overlap, constant detrend, density scaling, one-sided; bins 0.1-60 Hz. Displacement and
   acceleration records are converted to velocity per periodogram (section 6). :func:`welch_psd` is their
   mean.
2. :func:`expected_welch` -- P(f_k) = sum_m S_v(|f_k - m delta|) K_m delta (section 4 step 2), with the
   truncated, normalised kernel of the 10 s Hann window (:func:`hann_kernel`, :func:`hann_kernel_weights`)
   and, on the Welch bins, one sparse product (:func:`expected_welch_grid`).

:class:`SpectrumError` is the error of the whole feature extraction (Welch, peak fit, features).

Units: frequencies [Hz], velocity PSD [(m/s)^2/Hz].
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np
import scipy.fft
import scipy.signal
import scipy.sparse

from calibration.errors import ShimmyError

# --- BENCH.md section 5.1: Welch estimate -----------------------------------------------------------
#: Welch segment length [s]; nperseg = round(SEGMENT_DURATION * fs), bin spacing 1/SEGMENT_DURATION [Hz].
SEGMENT_DURATION = 10.0
#: Minimum number of Welch segments (a 30 s record with 50 % overlap).
MIN_SEGMENTS = 5
#: Upper end of the used bins [Hz]; bin 0 (DC) is dropped.
F_MAX = 60.0
#: Record quantities accepted by :func:`calibration.features.main_peak.measure_features`; features are
#: computed on velocity (section 6).
QUANTITIES = ("velocity", "displacement", "acceleration")

# --- BENCH.md section 4: expected-periodogram kernel --------------------------------------------------
#: Expected-periodogram kernel (section 4): oversampling of the bin spacing and half width [bins].
KERNEL_OVERSAMPLE = 16
KERNEL_HALF_WIDTH_BINS = 8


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


"""Validation of an uploaded record before anything is stored: the file and its samples here, the run metadata in
:mod:`service.ingest.metadata` (the table lists the checks of both).

Every check raises a typed :class:`~service.ingest.errors.IngestError` with a specific ``code`` and a
message that says what is wrong and what is expected:

| check | error, ``code`` |
|---|---|
| file over the size limit | FileTooLargeError ``too_large`` |
| empty file / no samples | InvalidContentError ``empty`` |
| truncated / corrupt file | InvalidContentError ``truncated`` / ``corrupt`` (readers) |
| not a time response (UFF function type != 1, e.g. a PSD) | InvalidContentError ``not_time_response`` (readers) |
| a quantity other than velocity, displacement, acceleration | InvalidContentError ``unsupported_quantity`` |
| NaN or inf samples | InvalidContentError ``non_finite`` |
| uneven sampling | InvalidContentError ``uneven_sampling`` |
| too short for the analysis (< 30 s: 5 Welch segments of 10 s) | InvalidContentError ``too_short`` |
| sampling rate below the band (fs <= 120 Hz) | InvalidContentError ``fs_below_band`` |
| a constant record | InvalidContentError ``constant`` |
| a condition outside its bounds (``parameters.BOUNDS``) | InvalidMetadataError ``speed``, ``strut_outer_length``, ... |
| unknown gear | InvalidMetadataError ``unknown_gear`` |
| z_m missing | InvalidMetadataError ``z_m_missing`` |

Defaults (documented decision): ``load``, ``p_L`` and ``p_R`` default to the gear file's ``[operating] load``
and ``[tyre] p_L``/``p_R``; ``z_m`` defaults to the gear's ``[bench] z_m`` **only if the gear file has a
``[bench]`` section with z_m** (the bench gear does; the paper's full-size gear does not, so a run against
it without z_m is refused). Every defaulted field is recorded in the run's metadata (``defaults``), so a
stored run never depends on a later edit of the gear file. The bench properties ``rim_radius`` (flywheel rim
radius R_fw [m]) and ``mains_frequency`` [Hz] resolve from the run metadata, else the gear's ``[bench]``
section, else a setting (mains: ``SHIMMYLAB_MAINS_FREQUENCY``, 50 Hz; rim radius: none, unknown); they are
stored with the run (metadata ``bench``: values and sources).

Suspicious but usable records are stored with the quality flags of ``calibration.features`` (clipping,
non-stationary dominant frequency, low peak-to-floor ratio, ...) plus ``zero_run`` from
:func:`ingest_flags` (a run of exact zeros: pyuff writes NaN as 0, so a writer's NaN gap looks like this).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from calibration import features
from service.ingest.errors import FileTooLargeError, InvalidContentError

#: Magnitudes at or above this are refused like inf: pyuff writes inf as the largest double [file unit].
HUGE = 1e300
#: Shortest run of exact zeros flagged as ``zero_run``: this many seconds of samples, at least 10 samples.
ZERO_RUN_SECONDS = 0.01
ZERO_RUN_MIN = 10


# ---------------------------------------------------------------------------------------------- file


def check_file_size(path: str | Path, limit: int) -> int:
    """The file's size [bytes]; refuse files over ``limit`` [bytes] and empty files.

    Raises
    ------
    FileTooLargeError
        ``code="too_large"``.
    InvalidContentError
        ``code="empty"`` for a 0-byte file.
    """
    p = Path(path)
    size = p.stat().st_size
    if size > limit:
        raise FileTooLargeError(f"{p.name}: {size:,} bytes is over the size limit of {limit:,} bytes "
                                "(setting SHIMMYLAB_MAX_UPLOAD_BYTES)", code="too_large")
    if size == 0:
        raise InvalidContentError(f"{p.name}: the file is empty (0 bytes)", code="empty")
    return size


# ------------------------------------------------------------------------------------------- samples


def check_even_spacing(t: np.ndarray, *, abs_tol: float = 0.0, rel_tol: float = 0.01) -> float:
    """The sampling interval [s] of time stamps ``t`` [s]; refuse uneven sampling.

    The stamps must increase and lie within ``max(rel_tol * dt, abs_tol)`` of the line t0 + k dt, where
    dt = (t[-1] - t0)/(n - 1): jitter of 1 % of dt, a missing sample or a restart are refused. ``abs_tol`` [s]
    is the resolution of the stamps as written (e.g. 6 significant digits in an ASCII UFF abscissa).

    Raises
    ------
    InvalidContentError
        ``code="uneven_sampling"`` (or ``empty`` for fewer than 2 stamps).
    """
    t = np.asarray(t, dtype=np.float64)
    if t.size < 2:
        raise InvalidContentError(f"the record holds {t.size} sample(s): no sampling interval", code="empty")
    steps = np.diff(t)
    # Stamps written with few digits (``abs_tol`` > 0) may repeat; within that resolution they still count.
    increasing = steps > 0 if abs_tol == 0 else steps > -abs_tol
    if not np.all(increasing) or not t[-1] > t[0]:
        i = int(np.flatnonzero(~increasing)[0]) if not np.all(increasing) else 0
        raise InvalidContentError(
            f"uneven sampling: the time does not increase between samples {i} and {i + 1} "
            f"(t = {t[i]:.9g} s, then {t[i + 1]:.9g} s); expected evenly spaced, increasing time stamps",
            code="uneven_sampling")
    dt = float(t[-1] - t[0]) / (t.size - 1)
    dev = np.abs(t - (t[0] + dt * np.arange(t.size)))
    tol = max(rel_tol * dt, abs_tol)
    if float(dev.max()) > tol:
        i = int(np.argmax(dev))
        ratio = steps / dt
        raise InvalidContentError(
            f"uneven sampling: sample {i} is {dev[i]:.3g} s off the even grid of dt = {dt:.6g} s (intervals range "
            f"{ratio.min():.4g}-{ratio.max():.4g} dt); expected evenly spaced samples (resample the record first; a "
            "time column printed with too few decimals: give the values alone and the sampling rate)",
            code="uneven_sampling")
    return dt


def min_samples(fs: float) -> int:
    """Fewest samples the feature analysis accepts at ``fs`` [Hz]: 5 Welch segments of 10 s, 50 % overlap."""
    nperseg = int(round(features.SEGMENT_DURATION * fs))
    step = nperseg - nperseg // 2
    return nperseg + (features.MIN_SEGMENTS - 1) * step


def min_sampling_rate() -> float:
    """Lowest sampling rate of the analysis band [Hz] (exclusive): twice the top bin, 2 x 60 Hz."""
    return 2.0 * features.F_MAX


def check_samples(samples: np.ndarray, fs: float) -> None:
    """Refuse an empty, non-finite, constant or too short record, or one sampled below the band.

    Parameters
    ----------
    samples : numpy.ndarray
        The record as read [any unit].
    fs : float
        Sampling rate [Hz].

    Raises
    ------
    InvalidContentError
        ``empty``, ``non_finite``, ``fs_below_band``, ``too_short`` or ``constant``.
    """
    x = np.asarray(samples)
    if x.size == 0:
        raise InvalidContentError("the record holds no samples", code="empty")
    finite = np.isfinite(x)
    # pyuff writes inf as the largest double (np.nan_to_num, 1.79769313486e+308 in ASCII 58): treat such
    # absurd magnitudes as inf too.
    if np.issubdtype(x.dtype, np.floating) and float(np.finfo(x.dtype).max) > HUGE:
        finite &= np.abs(x) < HUGE
    if not finite.all():
        bad = np.flatnonzero(~finite)
        n_nan = int(np.isnan(x[bad]).sum())
        raise InvalidContentError(
            f"the record holds {bad.size} non-finite sample(s) ({n_nan} NaN, {bad.size - n_nan} inf or >= 1e300, "
            f"which is how pyuff writes inf), the first at sample {int(bad[0])} (t = {bad[0] / fs:.6g} s); every "
            "sample must be a finite number", code="non_finite")
    f_min = min_sampling_rate()
    if not fs > f_min:
        raise InvalidContentError(
            f"sampling rate {fs:g} Hz is below the analysis band: the features use 0.1-{features.F_MAX:g} Hz, so fs "
            f"must be > {f_min:g} Hz (bench records: 2-25 kHz)", code="fs_below_band")
    need = min_samples(fs)
    if x.size < need:
        raise InvalidContentError(
            f"the record is too short: {x.size / fs:.4g} s ({x.size} samples at {fs:g} Hz); the analysis needs at "
            f"least {need / fs:.4g} s ({features.MIN_SEGMENTS} Welch segments of {features.SEGMENT_DURATION:g} s with "
            "50 % overlap), 180 s recommended (BENCH.md section 5.1)", code="too_short")
    if x[0] == x[-1] and bool(np.all(x == x[0])):
        raise InvalidContentError(f"the record is constant (every sample is {x[0]:g}): nothing to analyse",
                                  code="constant")


def ingest_flags(samples: np.ndarray, fs: float) -> list[str]:
    """Quality flags found at ingestion: ``zero_run`` when >= max(10, 0.01 s) consecutive samples are exactly 0.

    pyuff writes NaN as 0, and a real vibrometer signal is never exactly 0 for that long.
    """
    x = np.asarray(samples)
    need = max(ZERO_RUN_MIN, int(math.ceil(ZERO_RUN_SECONDS * fs)))
    zero = np.concatenate(([False], x == 0, [False]))
    if not zero[1:-1].any():
        return []
    edges = np.flatnonzero(np.diff(zero.astype(np.int8)))
    runs = edges[1::2] - edges[::2]
    return ["zero_run"] if runs.size and int(runs.max()) >= need else []

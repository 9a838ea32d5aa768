"""Deterministic lines and measurement artefacts out of a bench record, before its features are read.

A real flywheel bench record carries, besides the model's random response (BENCH.md sections 2-3), the
rotation orders of the flywheel rim and of the wheels, mains pick-up and its harmonics, a decoder offset
and drift, and speckle drop-outs (BENCH.md section 11). None of them is part of the model's random
response, so :func:`clean_record` takes them out of the time record, and the features of BENCH.md 5 and
9.3 are then read from what is left. Nothing is masked in the spectrum, so the predicted spectra need no
matching treatment: a line is subtracted from the record, not cut out of the spectrum.

Steps of :func:`clean_record`:

1. **Drop-outs** (BENCH.md 11.2). *Holds*: runs of at least :data:`HOLD_MIN_SAMPLES` equal consecutive
   samples (the decoder repeats its last value; a continuous, noisy signal never does). *Bursts*: the local
   energy of the record's top band (above 0.6 of the Nyquist frequency: the vibrometer's white noise, none
   of the structure's response) over :data:`BURST_WINDOW` s exceeds :data:`BURST_RATIO` times its robust
   mean (its median over that of a chi-square with its degrees of freedom). A second pass, after the lines
   are out, also takes runs of nearly equal samples (a hold that pick-up added to after the decoder). The
   affected samples, padded, are replaced by their least-squares autoregressive interpolation from the good
   samples either side. Their count goes in the report.
2. **Drift**: the least-squares straight line through the record is subtracted where its slope is
   significant (the Welch constant detrend takes each segment's offset; this takes the slow drift that a
   segment's constant leaves).
3. **Lines**. Candidates: the harmonic families of the rim (k f_fw, f_fw = V/(2 pi R_fw), or the tacho's
   revolution rate), of the wheels (k f_w, f_w = V/(2 pi R)) and of the mains (k f_mains), each harmonic
   searched within its frequency tolerance, then, once some stand out, again at k times the fundamental
   they give; and every other narrow peak (*detected*). The statistic is the Hann-windowed periodogram of
   the whole record, I(f), over the continuous level about f: the median of I over 3/T to 15/T either side
   (past a line's main lobe; a mode of zeta >= 0.005 is flat there), over ln 2. A random spectrum gives
   exponential ordinates of mean 1; a sinusoid of amplitude a gives a^2 T / (3 S). A known line's
   threshold is ln(N / :data:`FALSE_ALARM`) for the N ordinates it was searched over (at least
   :data:`TRACKED_LINE_RATIO`), a detected line's :data:`LINE_RATIO`, and a detected line must keep its
   phase over the record (:data:`COHERENCE_MIN`), as a lightly damped mode's peak does not. All lines are
   then fitted jointly by linear least squares (cos and sin of each line's phase) and subtracted. With a
   tacho, rotation orders follow the flywheel's measured angle (order tracking), so a wandering speed does
   not smear them.
   A line found where a known source's line is expected is that source's. An unexplained line that
   carries more power than the whole continuous spectrum of the 2-50 Hz band is the structure's own tone
   (a limit cycle, the shimmy itself) and is kept, as are its harmonics. Without a tacho a limit cycle
   within the speed tolerance of a rotation order cannot be told from that order; with one, the order's
   frequency is known to 1/(2T).

Units: frequencies [Hz], samples in the record's SI unit, line amplitudes as velocity [m/s].
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.fft
import scipy.linalg
import scipy.signal
import scipy.stats

from calibration.errors import ShimmyError

#: Drop-outs: a hold is a run of at least this many equal consecutive samples.
HOLD_MIN_SAMPLES = 3
#: Drop-outs: after the lines are out, NEAR_HOLD_MIN_SAMPLES consecutive samples closer than this fraction
#: of the robust RMS sample-to-sample difference count as a hold (by chance: 0.008^3, once in ~2e6
#: samples), so that a hold which pick-up added to after the decoder is found too [-].
HOLD_TOLERANCE = 1.0e-2
NEAR_HOLD_MIN_SAMPLES = 4
#: Drop-outs: window of the top band's local energy [s] (at least 5 samples).
BURST_WINDOW = 5.0e-3
#: Drop-outs: chance of a false burst in a whole record; sets the threshold from the window's
#: chi-square (at least BURST_RATIO) [-].
BURST_FALSE_ALARM = 1.0e-3
#: Drop-outs: chance of a false hold in a whole record, with the record's own rate of equal neighbours [-].
HOLD_FALSE_ALARM = 1.0e-3
#: Drop-outs: bursts are looked for only where the top band starts above this [Hz] (the structure's modes
#: lie below it; at fs < 1 kHz the band would hold the bending mode).
BURST_BAND_MIN = 300.0
#: Drop-outs: the top band starts at this fraction of the Nyquist frequency [-].
BURST_BAND = 0.6
#: Drop-outs: a burst's local energy exceeds this multiple of the robust mean local energy [-].
BURST_RATIO = 8.0
#: Drop-outs: order of the autoregressive model that interpolates across a drop-out [-].
AR_ORDER = 40
#: Drop-outs: a cluster of gaps longer than this many samples is filled by a straight line instead [-].
AR_MAX_CLUSTER = 4096
#: Drop-outs: samples added either side of a detected drop-out [s].
DROPOUT_PAD = 1.0e-3
#: Drift: the straight line is removed where its slope exceeds this many standard errors [-] (the standard
#: error from the PSD at 0.1-0.5 Hz underestimates it for channels whose PSD rises towards DC).
DRIFT_Z = 8.0
#: Lines: a detected (unexplained) line's periodogram exceeds the continuous spectrum by this factor [-].
LINE_RATIO = 40.0
#: Lines: a known source's line (rotation order, mains) is searched within its frequency tolerance; its
#: threshold is ln(N / FALSE_ALARM) for N ~ 2 half-width T independent ordinates searched (the local level is
#: itself a noisy median, hence the small probability), at least TRACKED_LINE_RATIO, which is the threshold
#: of a line whose frequency is known to 1/T (an order that follows a tacho's angle; a harmonic of a found
#: fundamental) [-].
FALSE_ALARM = 1.0e-8
TRACKED_LINE_RATIO = 14.0
#: Lines: rotation orders are searched up to this frequency [Hz] (the main band and its margin; higher
#: orders' runout is small, and any that stands out is found by the detector).
ORDERS_F_TOP = 60.0
#: Lines: an unexplained line must also keep its phase over the record: the coherence of its amplitudes in
#: COHERENCE_BLOCKS consecutive blocks at least COHERENCE_MIN (random response: 1/K on average, above 0.6
#: with probability 0.4^(K-1) = 4e-5 for independent blocks; a lightly damped mode loses its phase within
#: 1/(pi zeta f), 6 s at zeta = 0.005 and 10 Hz, against blocks of T/12) [-], and be as narrow as the window:
#: its periodogram at +-1/T at most LINE_SHAPE of its peak (a sinusoid: 0.25 for the Hann window) and at
#: +-2/T, the window's first null, at most LINE_NULL [-]. A mains line, whose frequency never wanders, must
#: keep its phase too.
COHERENCE_BLOCKS = 12
COHERENCE_MIN = 0.6
LINE_SHAPE = 0.45
LINE_NULL = 0.1
#: Lines: the continuous level about a frequency is the median periodogram 3/T to 15/T either side [-].
NEIGHBOURHOOD = (3.0, 15.0)
#: Lines: relative search half width about a rotation order computed from the stated speed [-].
SPEED_TOLERANCE = 0.015
#: Lines: relative search half width about a mains harmonic [-] (grid frequency +- 0.5 %).
MAINS_TOLERANCE = 0.005
#: Lines: zero-padding factor of the whole-record periodogram [-].
PAD = 4
#: Lines: lowest frequency searched [Hz].
LINE_F_MIN = 0.5
#: Lines: highest frequency searched, as a fraction of fs [-], and absolutely [Hz] (the bending band's top).
LINE_F_TOP_REL = 0.45
LINE_F_TOP = 650.0
#: Lines: the band whose continuous power decides whether an unexplained tone is the structure's own [Hz].
TONE_BAND = (2.0, 50.0)
#: Tacho: a pulse is a crossing of the midpoint between the 1st and 99.9th percentiles; at least this many.
TACHO_MIN_PULSES = 3
#: Mains frequencies of the world's grids [Hz]: a line at one of their harmonics is never the structure's tone.
MAINS_FREQUENCIES = (50.0, 60.0)
#: Tacho: pulses stand out of the baseline by at least this many baseline noise RMS [-], and their
#: intervals scatter by at most this fraction (a flywheel's speed wanders by a fraction of a percent) [-].
TACHO_CONTRAST = 20.0
TACHO_MAX_SPREAD = 0.2
#: Tacho: a run whose tacho speed differs from the stated one by more than this is flagged [-].
TACHO_MISMATCH = 0.01

#: Welch segment length of the continuous-level estimate [s] (as BENCH.md 5.1).
_SEGMENT = 10.0

#: The settings, stored with every feature row (JSON-serialisable).
CONDITIONING_PARAMS: dict[str, Any] = {
    "spec": "BENCH.md section 11.4; calibration/lines.py",
    "dropouts": {"hold_min_samples": HOLD_MIN_SAMPLES, "hold_tolerance": HOLD_TOLERANCE,
                 "near_hold_min_samples": NEAR_HOLD_MIN_SAMPLES, "hold_false_alarm": HOLD_FALSE_ALARM,
                 "burst_band": BURST_BAND, "burst_band_min_hz": BURST_BAND_MIN, "ar_max_cluster": AR_MAX_CLUSTER,
                 "burst_window_s": BURST_WINDOW,
                 "burst_ratio": BURST_RATIO,
                 "burst_false_alarm": BURST_FALSE_ALARM, "pad_s": DROPOUT_PAD,
                 "fill": f"least-squares AR({AR_ORDER}) interpolation"},
    "drift": {"fit": "least-squares straight line over the record", "removed_if_z_above": DRIFT_Z},
    "lines": {"line_ratio": LINE_RATIO, "coherence": {"blocks": COHERENCE_BLOCKS, "min": COHERENCE_MIN},
              "shape": {"at_1_over_T": LINE_SHAPE, "at_2_over_T": LINE_NULL},
              "false_alarm": FALSE_ALARM, "orders_f_top_hz": ORDERS_F_TOP,
              "tracked_line_ratio": TRACKED_LINE_RATIO, "neighbourhood_over_T": list(NEIGHBOURHOOD),
              "speed_tolerance": SPEED_TOLERANCE, "mains_tolerance": MAINS_TOLERANCE, "pad": PAD,
              "band_hz": [LINE_F_MIN, f"min({LINE_F_TOP_REL} fs, {LINE_F_TOP})"],
              "fit": "joint linear least squares, subtracted", "tone_band_hz": list(TONE_BAND)},
    "tacho": {"min_pulses": TACHO_MIN_PULSES, "mismatch": TACHO_MISMATCH, "contrast": TACHO_CONTRAST,
              "max_interval_spread": TACHO_MAX_SPREAD},
}


class LineError(ShimmyError):
    """A record or reference channel that cannot be conditioned; ``field`` names the input."""

    def __init__(self, message: str, field: str = "reference", code: str = "reference") -> None:
        super().__init__(message)
        self.field = field
        self.code = code


@dataclass(frozen=True)
class BenchLines:
    """Where a run's deterministic lines are to be looked for.

    Attributes
    ----------
    speed : float
        Stated flywheel speed V [m/s].
    wheel_radius : float or None
        Tyre rolling radius R [m]: wheel orders at k V/(2 pi R); None: none searched.
    rim_radius : float or None
        Flywheel rim radius R_fw [m]: rim orders at k V/(2 pi R_fw); None: only with a tacho.
    mains_frequency : float or None
        Mains frequency [Hz] (50 or 60); None: no mains harmonics searched.
    """

    speed: float
    wheel_radius: float | None = None
    rim_radius: float | None = None
    mains_frequency: float | None = 50.0


@dataclass(frozen=True)
class Line:
    """A line taken out of a record.

    Attributes
    ----------
    frequency_hz : float
        Mean frequency [Hz].
    amplitude : float
        Amplitude of the sinusoid as velocity [m/s] (peak, not RMS).
    source : str
        ``rim k=3``, ``wheel k=1``, ``mains k=2`` or ``detected``.
    ratio : float
        Periodogram over continuous spectrum at the line [-] (its detection statistic).
    """

    frequency_hz: float
    amplitude: float
    source: str
    ratio: float

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict."""
        return {"frequency_hz": float(self.frequency_hz), "amplitude": float(self.amplitude),
                "source": self.source, "ratio": float(self.ratio)}


@dataclass(frozen=True)
class Tacho:
    """What a once-per-revolution tacho record says about the flywheel.

    Attributes
    ----------
    revolution_hz : float
        Mean revolution rate f_fw [Hz].
    speed : float or None
        2 pi R_fw f_fw [m/s] (None without R_fw).
    wander : float
        RMS of the per-revolution speed about its mean, relative [-].
    pulses : int
        Pulses found.
    angle : numpy.ndarray
        Flywheel angle at every sample [rad], interpolated between pulses (extrapolated at the ends).
    """

    revolution_hz: float
    speed: float | None
    wander: float
    pulses: int
    angle: np.ndarray = field(repr=False)

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict (without the angle)."""
        return {"revolution_hz": float(self.revolution_hz),
                "speed": None if self.speed is None else float(self.speed),
                "wander": float(self.wander), "pulses": int(self.pulses)}


@dataclass(frozen=True)
class Conditioning:
    """What :func:`clean_record` took out of a record.

    Attributes
    ----------
    lines : tuple of Line
        Lines subtracted, by frequency.
    kept_tones : tuple of float
        Frequencies [Hz] of unexplained tones kept as the structure's own (limit cycle) and their harmonics.
    dropouts : int
        Drop-outs found (holds and bursts).
    dropout_samples : int
        Samples replaced.
    drift : float
        Slope of the straight line removed [record SI unit per s].
    tacho : Tacho or None
        The tacho reading, if a reference record was given.
    flags : tuple of str
        ``dropouts`` (some found), ``speed_mismatch`` (tacho speed and stated speed differ > 1 %),
        ``kept_tone`` (an unexplained tone was kept as the structure's own: a limit cycle, or a rotation
        order whose radius is unknown).
    """

    lines: tuple[Line, ...] = ()
    kept_tones: tuple[float, ...] = ()
    dropouts: int = 0
    dropout_samples: int = 0
    drift: float = 0.0
    tacho: Tacho | None = None
    flags: tuple[str, ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable dict."""
        return {"lines": [ln.to_dict() for ln in self.lines], "kept_tones": [float(f) for f in self.kept_tones],
                "dropouts": int(self.dropouts), "dropout_samples": int(self.dropout_samples),
                "drift": float(self.drift), "tacho": None if self.tacho is None else self.tacho.to_dict(),
                "flags": list(self.flags)}


# ===================================================================================== tacho

def read_tacho(samples: Any, fs: float, rim_radius: float | None = None, *, field: str = "reference") -> Tacho:
    """Flywheel revolution rate, speed and wander from a once-per-revolution tacho record.

    The pulses are on the record's sparse side (either polarity): a pulse is a crossing, away from the
    baseline (the median), of half the largest excursion, its time interpolated linearly between the two
    samples either side; pulses closer than half the median interval are merged, and an interval of about
    n median intervals counts n revolutions (missing pulses). The revolution rate is a least-squares fit of
    the pulse times against the revolution count; the angle is 2 pi per revolution, interpolated linearly in
    time.

    Parameters
    ----------
    samples : array_like
        The tacho record (any unit, e.g. volts), 1-D, on the same time base as the vibration record.
    fs : float
        Sampling rate [Hz].
    rim_radius : float, optional
        R_fw [m], to turn the revolution rate into a speed.
    field : str
        The input's name in errors.

    Raises
    ------
    LineError
        Non-finite samples, or fewer than :data:`TACHO_MIN_PULSES` pulses (a flat or noise-only record).
    """
    x = np.asarray(samples, dtype=float).ravel()
    if x.size < 3 or not np.all(np.isfinite(x)):
        raise LineError(f"{field}: the tacho record is empty or holds non-finite samples", field, "tacho")
    med = float(np.median(x))
    sign = 1.0 if x.max() - med >= med - x.min() else -1.0  # the pulses are on the sparse side
    z = sign * (x - med)
    peak = float(z.max())
    spread = 1.4826 * float(np.median(np.abs(z)))
    if not peak > 0 or peak < TACHO_CONTRAST * spread:
        raise LineError(f"{field}: the tacho record has no pulses: its largest excursion ({peak:.3g}) is not "
                        f"{TACHO_CONTRAST:g} times its baseline's noise ({spread:.3g}), as a once-per-revolution "
                        "pulse train's would be", field, "tacho_no_pulses")
    mid = 0.5 * peak
    up = np.flatnonzero((z[:-1] < mid) & (z[1:] >= mid))
    times = (up + (mid - z[up]) / (z[up + 1] - z[up])) / fs
    if times.size >= 2:
        gap = np.median(np.diff(times))
        keep = np.concatenate(([True], np.diff(times) > 0.5 * gap))
        times = times[keep]
    if times.size < TACHO_MIN_PULSES:
        raise LineError(f"{field}: the tacho record has {times.size} pulse(s); at least {TACHO_MIN_PULSES} "
                        "once-per-revolution pulses are needed to read the flywheel speed", field,
                        "tacho_no_pulses")
    periods = np.diff(times)
    # a missing pulse makes an interval of about 2 (or 3 ...) revolutions: count them as such
    turns_per = np.maximum(1.0, np.round(periods / float(np.median(periods))))
    per_turn = periods / turns_per
    if float(np.std(per_turn) / np.mean(per_turn)) > TACHO_MAX_SPREAD:
        raise LineError(f"{field}: the tacho record's {times.size} pulses are not once per revolution: their "
                        f"intervals scatter by {100 * float(np.std(per_turn) / np.mean(per_turn)):.0f} %", field,
                        "tacho_no_pulses")
    turns = np.concatenate(([0.0], np.cumsum(turns_per)))
    rate = 1.0 / float(np.polyfit(turns, times, 1)[0])  # revolutions per second, a fit through every pulse
    inst = 1.0 / per_turn
    wander = float(np.std(inst) / np.mean(inst)) if inst.size > 1 else 0.0
    t = np.arange(x.size) / fs
    angle = 2.0 * np.pi * np.interp(t, times, turns)
    head, tail = t < times[0], t > times[-1]
    angle[head] = 2.0 * np.pi * (t[head] - times[0]) / per_turn[0]
    angle[tail] = 2.0 * np.pi * (turns[-1] + (t[tail] - times[-1]) / per_turn[-1])
    speed = None if rim_radius is None else 2.0 * np.pi * float(rim_radius) * rate
    return Tacho(float(rate), speed, wander, int(times.size), angle)


# ===================================================================================== drop-outs

def _runs(mask: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Starts and (exclusive) ends of the True runs of a boolean array."""
    d = np.diff(np.concatenate(([0], mask.view(np.int8), [0])))
    return np.flatnonzero(d == 1), np.flatnonzero(d == -1)


def find_dropouts(x: np.ndarray, fs: float, *, hold_tolerance: float = 0.0) -> np.ndarray:
    """Boolean mask of the drop-out samples of a record (holds and bursts, padded).

    Bursts are found in the record's top band, :data:`BURST_BAND` of the Nyquist frequency and up, which holds
    the vibrometer's white noise and none of the structure's response (its modes lie below 500 Hz and bench
    records are sampled at 2-25 kHz), so that a burst of broadband noise stands out there however large
    the vibration is.

    Parameters
    ----------
    x : numpy.ndarray
        The record [any unit], 1-D.
    fs : float
        Sampling rate [Hz].
    hold_tolerance : float
        Consecutive samples count as equal where their difference is at most this fraction of the record's
        robust RMS sample-to-sample difference [-] (0: exactly equal).
    """
    n = x.size
    bad = np.zeros(n, dtype=bool)
    d1 = np.abs(np.diff(x))
    tol = hold_tolerance * 1.4826 * float(np.median(d1)) if hold_tolerance > 0 and d1.size else 0.0
    same = np.concatenate(([False], d1 <= tol))
    need = HOLD_MIN_SAMPLES - 1 if tol == 0.0 else NEAR_HOLD_MIN_SAMPLES - 1
    p0 = float(np.mean(same[1:])) if n > 1 else 0.0  # chance that two neighbours are equal (quantised data)
    if 0.0 < p0 < 1.0:
        # a run of `need` repeats happens by chance n p0^need times: at most HOLD_FALSE_ALARM in the record
        need = max(need, math.ceil(math.log(HOLD_FALSE_ALARM / n) / math.log(p0)))
    starts, ends = _runs(same)
    for s, e in zip(starts, ends, strict=True):
        if e - s >= need:  # e - s repeats: a run of e - s + 1 equal samples
            bad[s - 1:e] = True
    w = max(5, int(round(BURST_WINDOW * fs)))
    if n > 8 * w and BURST_BAND * fs / 2.0 >= BURST_BAND_MIN:
        sos = scipy.signal.butter(6, BURST_BAND, btype="highpass", output="sos")
        hp = scipy.signal.sosfiltfilt(sos, x)
        hp[bad] = 0.0
        e = np.convolve(hp * hp, np.ones(w) / w, mode="same")
        live = e[~bad]
        if live.size:
            # the window holds nu = 2 B T_w = 2 (1 - BURST_BAND) w/2 degrees of freedom; the median of
            # chi2_nu / nu over its mean is ~ (1 - 2/(9 nu))^3 (Wilson-Hilferty)
            nu = max(2.0, (1.0 - BURST_BAND) * w)
            mean = float(np.median(live)) / (1.0 - 2.0 / (9.0 * nu)) ** 3
            # threshold: exceeded by chance in BURST_FALSE_ALARM of the records' n/w independent windows
            ratio = max(BURST_RATIO, float(scipy.stats.chi2.isf(BURST_FALSE_ALARM * w / n, nu)) / nu)
            if mean > 0:
                bad |= e > ratio * mean
    pad = max(1, int(round(DROPOUT_PAD * fs)))
    if bad.any():
        bad = np.convolve(bad.astype(np.int8), np.ones(2 * pad + 1, dtype=np.int8), mode="same") > 0
    return bad


def _ar_coefficients(x: np.ndarray, bad: np.ndarray, order: int) -> np.ndarray:
    """Prediction-error filter (1, a_1..a_p) of an AR(p) model of the record (Yule-Walker on the good samples)."""
    y = np.where(bad, 0.0, x - np.mean(x[~bad]))
    nfft = scipy.fft.next_fast_len(2 * y.size, real=True)
    Y = scipy.fft.rfft(y, nfft)
    r = scipy.fft.irfft(Y.real ** 2 + Y.imag ** 2, nfft)[:order + 1]
    g = scipy.fft.irfft(np.abs(scipy.fft.rfft((~bad).astype(float), nfft)) ** 2, nfft)[:order + 1]
    r = r / np.maximum(g, 1.0)
    r[0] *= 1.0 + 1e-9
    a = scipy.linalg.solve_toeplitz(r[:order], -r[1:order + 1])
    return np.concatenate(([1.0], a))


def _fill(x: np.ndarray, bad: np.ndarray) -> np.ndarray:
    """Replace the drop-out samples by their least-squares AR interpolation (Janssen, Veldhuis & Vries 1986):
    the unknown samples minimise the prediction-error energy of an AR(p) model over the gap and p samples
    either side. Unlike a straight line, it carries a narrowband high-frequency response (the bending mode)
    across the gap, so that the fill leaks little broadband error into the 2-50 Hz band.

    The record's straight line through the good samples (offset and drift) is taken out first and put back
    after, since the prediction-error filter does not pass a constant. The normal equations of a cluster
    are banded (bandwidth p): N_ij = r_a(|u_i - u_j|), r_a the autocorrelation of the filter, solved in
    O(n p^2) by a banded Cholesky factorisation. A cluster that touches the record's ends is solved by dense
    least squares, and a stretch of gaps longer than :data:`AR_MAX_CLUSTER` samples by a straight line.
    """
    good = np.flatnonzero(~bad)
    if good.size < 2 * AR_ORDER + 2:
        raise LineError("the record is drop-outs throughout: no good samples to read", "samples", "dropouts")
    p = AR_ORDER
    t = np.arange(x.size, dtype=float)
    slope, icpt = np.polyfit(t[good], x[good], 1)
    trend = slope * t + icpt
    y = x - trend
    a = _ar_coefficients(y, bad, p)
    ra = np.correlate(a, a, mode="full")[p:]  # r_a(0..p)
    # gaps closer than p samples are solved together, each cluster with p good samples either side
    reach = np.convolve(bad.astype(np.int8), np.ones(2 * p + 1, dtype=np.int8), mode="same") > 0
    for lo, hi in zip(*_runs(reach), strict=True):
        seg = y[lo:hi].copy()
        unk = bad[lo:hi].copy()
        n_unk = int(unk.sum())
        if seg.size - p <= n_unk or seg.size > AR_MAX_CLUSTER:  # (a dense stretch: a straight line)
            idx = lo + np.flatnonzero(unk)
            y[idx] = np.interp(idx, good, y[good])
            continue
        known = np.where(unk, 0.0, seg)
        e0 = np.convolve(known, a, mode="full")[p:seg.size]  # prediction errors of the known samples, t >= p
        u = np.flatnonzero(unk)
        if lo == 0 or hi == x.size or u[0] < p or u[-1] >= seg.size - p:
            rows = np.lib.stride_tricks.sliding_window_view(np.arange(seg.size), p + 1)
            M = np.zeros((seg.size - p, seg.size))
            M[np.arange(seg.size - p)[:, None], rows] = a[::-1]
            sol = np.linalg.lstsq(M[:, unk], -M[:, ~unk] @ seg[~unk], rcond=None)[0]
        else:
            # N x_u = -A_u^T e0, (A_u^T e0)(u) = sum_k a_k e0(u + k) over the prediction rows t = u + k
            e_full = np.zeros(seg.size + p)
            e_full[p:seg.size] = e0
            atb = np.correlate(e_full, a, mode="valid")[u]
            bands = np.zeros((p + 1, n_unk))  # upper banded storage: bands[p - d, j] = N[j - d, j]
            for d in range(min(p, n_unk - 1) + 1):
                gap = u[d:] - u[:n_unk - d]
                bands[p - d, d:] = np.where(gap <= p, ra[np.minimum(gap, p)], 0.0)
            sol = scipy.linalg.solveh_banded(bands, -atb, lower=False)
        seg[unk] = sol
        y[lo:hi] = seg
    return y + trend


# ===================================================================================== lines

@dataclass
class _Spectra:
    f: np.ndarray          # whole-record periodogram grid [Hz]
    I: np.ndarray          # Hann-windowed whole-record periodogram [unit^2/Hz]
    fw: np.ndarray         # Welch bins [Hz]
    Pw: np.ndarray         # Welch PSD [unit^2/Hz]
    T: float               # record length [s]
    df_welch: float


def _spectra(x: np.ndarray, fs: float, f_top: float) -> _Spectra:
    q = int(fs // (2.5 * f_top))  # only f <= f_top is searched: decimate a fast record first (memory, time)
    if q >= 2:
        x = scipy.signal.resample_poly(x, 1, q)
        fs = fs / q
    n = x.size
    win = scipy.signal.get_window("hann", n)
    nfft = scipy.fft.next_fast_len(PAD * n, real=True)
    X = scipy.fft.rfft((x - x.mean()) * win, nfft)
    f = np.arange(X.size) * fs / nfft
    top = int(np.searchsorted(f, f_top, side="right"))
    I = 2.0 * (X.real[:top] ** 2 + X.imag[:top] ** 2) / (fs * float(np.dot(win, win)))
    nper = int(round(_SEGMENT * fs))
    fw, Pw = scipy.signal.welch(x, fs, window="hann", nperseg=min(nper, n), noverlap=min(nper, n) // 2,
                                detrend="constant", scaling="density")
    return _Spectra(f[:top], I, fw, Pw, n / fs, float(fw[1] - fw[0]))


def _local_level(sp: _Spectra, j: np.ndarray) -> np.ndarray:
    """Continuous level about grid indices j: the median of I over offsets of 3/T to 15/T either side (past a
    line's Hann main lobe of +- 2/T), over ln 2 (an exponential's median over its mean) [unit^2/Hz]."""
    step = float(sp.f[1] - sp.f[0])
    lo, hi = int(round(NEIGHBOURHOOD[0] / (sp.T * step))), int(round(NEIGHBOURHOOD[1] / (sp.T * step)))
    offs = np.concatenate((-np.arange(lo, hi + 1), np.arange(lo, hi + 1)))
    out = np.empty(j.size)
    chunk = max(1, (1 << 20) // offs.size)
    for s in range(0, j.size, chunk):
        idx = np.clip(j[s:s + chunk, None] + offs[None, :], 0, sp.I.size - 1)
        out[s:s + chunk] = np.median(sp.I[idx], axis=1) / math.log(2.0)
    return np.maximum(out, 1e-300)


def _refine(sp: _Spectra, j: int) -> float:
    """Parabolic refinement of a periodogram maximum at grid index j on ln I [Hz]."""
    if 0 < j < sp.I.size - 1:
        lm, l0, lp = np.log(sp.I[j - 1:j + 2] + 1e-300)
        den = lm - 2.0 * l0 + lp
        if den < 0:
            return float(sp.f[j] + (sp.f[1] - sp.f[0]) * 0.5 * (lm - lp) / den)
    return float(sp.f[j])


def _search(sp: _Spectra, centre: float, half: float, source: str, order: float | None = None) -> _Candidate:
    """The largest periodogram ordinate within centre +- half [Hz], as a candidate line of ``source`` whose
    threshold is that of the largest of ~2 half T independent exponential ordinates at false-alarm
    probability :data:`FALSE_ALARM` (at least :data:`TRACKED_LINE_RATIO`)."""
    step = sp.f[1] - sp.f[0]
    half = max(half, 2.0 * step)
    lo = int(np.searchsorted(sp.f, centre - half, side="left"))
    hi = int(np.searchsorted(sp.f, centre + half, side="right"))
    searched = 2.0 * half * sp.T  # independent ordinates in the window
    threshold = TRACKED_LINE_RATIO if searched <= 2.0 else max(TRACKED_LINE_RATIO, math.log(searched / FALSE_ALARM))
    if hi - lo < 1 or centre + half + NEIGHBOURHOOD[1] / sp.T > sp.f[-1]:
        return _Candidate(centre, source, 0.0, order, threshold, 1.0, centre, half)
    j = lo + int(np.argmax(sp.I[lo:hi]))
    f0 = _refine(sp, j)
    ratio = float(sp.I[j] / _local_level(sp, np.array([j]))[0])
    return _Candidate(f0, source, ratio, order, threshold, abs(f0 - centre) / half, centre, half)


@dataclass
class _Candidate:
    frequency: float
    source: str
    ratio: float
    angle_order: float | None = None  # with a tacho: phase = angle_order * flywheel angle
    threshold: float = 0.0
    offset: float = 0.0  # |found - expected| / search half width [-]
    centre: float = 0.0  # expected frequency [Hz] and search half width [Hz] of a known source's line
    half: float = 0.0


def _family(sp: _Spectra, fundamental: float, rel: float, f_top: float, label: str,
            order_of: float | None) -> list[_Candidate]:
    """The harmonics k f of one source up to f_top, each searched within rel k f; if some stand out, the
    fundamental is re-estimated from them (weighted by their ratios) and every harmonic searched again at
    its now known frequency (threshold :data:`TRACKED_LINE_RATIO`). ``order_of``: angle order per k with a
    tacho (None: fixed frequency)."""
    if not fundamental > 0:
        return []
    ks = range(1, int(f_top / fundamental) + 1)
    # the stated speed's tolerance grows with k; above k = 3 the window stays the third harmonic's, and a
    # higher harmonic is found in the second pass at k times the fundamental its lower ones give
    first = [_search(sp, k * fundamental, rel * min(k, 3) * fundamental, f"{label} k={k}",
                     None if order_of is None else k * order_of) for k in ks]
    hits = [(k, c) for k, c in zip(ks, first, strict=True) if c.ratio > c.threshold]
    if not hits:
        return first
    # the strongest hit sets the fundamental; hits that disagree with it (another source's line inside a
    # wide search window) are left out of its estimate
    step = float(sp.f[1] - sp.f[0])
    k0, c0 = max(hits, key=lambda kc: kc[1].ratio)
    hits = [(k, c) for k, c in hits if abs(c.frequency / k - c0.frequency / k0) * k <= 2.0 * step]
    w = np.array([c.ratio for _, c in hits])
    f1 = float(np.sum(w * np.array([c.frequency / k for k, c in hits])) / np.sum(w))
    scale = f1 / fundamental  # a tracked order's angle order follows the frequency found (a wheel's radius)
    return [_search(sp, k * f1, 2.0 * step, f"{label} k={k}", None if order_of is None else k * order_of * scale)
            for k in ks]


def _angle_spectra(x: np.ndarray, fs: float, tacho: Tacho, f_top: float) -> _Spectra:
    """The spectra of the record resampled uniformly in the flywheel's angle (computed order tracking), on a
    pseudo-time at the mean revolution rate: a rotation order k sits exactly at k f_fw, however the speed
    wanders."""
    angle = tacho.angle
    span = float(angle[-1] - angle[0])
    grid = np.linspace(angle[0], angle[-1], x.size)
    pseudo_fs = 2.0 * np.pi * tacho.revolution_hz * (x.size - 1) / span  # samples per second of pseudo-time
    return _spectra(np.interp(grid, angle, x), pseudo_fs, f_top)


def _known(sp: _Spectra, bench: BenchLines | None, tacho: Tacho | None,
           sp_angle: _Spectra | None = None) -> list[_Candidate]:
    out: list[_Candidate] = []
    if bench is None:
        return out
    f_top = min(ORDERS_F_TOP, float(sp.f[-1]))
    if tacho is not None and sp_angle is not None:  # in the angle domain order k sits at k f_rev: +- 1/(2T)
        out += _family(sp_angle, tacho.revolution_hz, 0.0, f_top, "rim", 1.0)
    elif bench.rim_radius:
        out += _family(sp, bench.speed / (2.0 * math.pi * bench.rim_radius), SPEED_TOLERANCE, f_top, "rim", None)
    if bench.wheel_radius:
        tracked = tacho is not None and sp_angle is not None and bool(bench.rim_radius)
        if tracked:
            order = bench.rim_radius / bench.wheel_radius
            f_w = tacho.revolution_hz * order
            out += _family(sp_angle, f_w, SPEED_TOLERANCE, f_top, "wheel", order)  # R is known to ~1 %
        else:
            speed = tacho.speed if (tacho is not None and tacho.speed is not None) else bench.speed
            out += _family(sp, speed / (2.0 * math.pi * bench.wheel_radius), SPEED_TOLERANCE, f_top, "wheel", None)
    if bench.mains_frequency:
        out += _family(sp, float(bench.mains_frequency), MAINS_TOLERANCE, float(sp.f[-1]), "mains", None)
    return out


def _detected(sp: _Spectra) -> list[_Candidate]:
    I = sp.I
    j = np.flatnonzero((I[1:-1] > I[:-2]) & (I[1:-1] >= I[2:])) + 1
    j = j[(sp.f[j] >= LINE_F_MIN) & (sp.f[j] <= sp.f[-1] - NEIGHBOURHOOD[1] / sp.T)]
    if not j.size:
        return []
    # cheap pre-selection against the Welch PSD: a line has I / P_w >= T / T_seg > 2 for T >= 30 s
    k = np.clip(np.searchsorted(sp.fw, sp.f[j]), 1, sp.fw.size - 1)
    j = j[I[j] > 2.0 * np.maximum(sp.Pw[k - 1], sp.Pw[k])]
    if not j.size:
        return []
    ratio = I[j] / _local_level(sp, j)
    # as narrow as the window's kernel: I at +-1/T (PAD grid steps) at most LINE_SHAPE of the peak
    side = np.maximum(I[np.clip(j - PAD, 0, I.size - 1)], I[np.clip(j + PAD, 0, I.size - 1)])
    null = np.maximum(I[np.clip(j - 2 * PAD, 0, I.size - 1)], I[np.clip(j + 2 * PAD, 0, I.size - 1)])
    narrow = (side <= LINE_SHAPE * I[j]) & (null <= LINE_NULL * I[j])
    return [_Candidate(_refine(sp, int(i)), "detected", float(r), threshold=LINE_RATIO)
            for i, r, ok in zip(j, ratio, narrow, strict=True) if r > LINE_RATIO and ok]


def _coherence(x: np.ndarray, fs: float, f0: float) -> float:
    """|sum_b X_b|^2 / (K sum_b |X_b|^2) of the Hann-windowed amplitudes X_b at f0 of K consecutive blocks:
    about 1 for a line (its phase holds over the record), 1/K on average for random response (a mode's
    phase is lost within its coherence time 1/(pi zeta f), seconds) [-]."""
    k = COHERENCE_BLOCKS
    m = x.size // k
    win = np.hanning(m)
    t = np.arange(m) / fs
    e = win * np.exp(-2j * np.pi * f0 * t)
    X = np.array([np.dot(x[b * m:(b + 1) * m], e) * np.exp(-2j * np.pi * f0 * b * m / fs) for b in range(k)])
    den = k * float(np.sum(np.abs(X) ** 2))
    return float(np.abs(np.sum(X)) ** 2 / den) if den > 0 else 0.0


def _columns(c: _Candidate, t: np.ndarray, angle: np.ndarray | None) -> tuple[np.ndarray, np.ndarray]:
    tracked = c.angle_order is not None and angle is not None
    phase = c.angle_order * angle if tracked else 2.0 * np.pi * c.frequency * t
    return np.cos(phase), np.sin(phase)


def _fit_lines(x: np.ndarray, fs: float, lines: Sequence[_Candidate], angle: np.ndarray | None
               ) -> tuple[np.ndarray, np.ndarray]:
    """Joint least-squares fit of cos/sin of every line's phase: (fitted sum [unit], amplitudes [unit])."""
    n, m = x.size, 2 * len(lines)
    t = np.arange(n) / fs
    G = np.zeros((m, m))
    b = np.zeros(m)
    chunk = 1 << 16
    for s in range(0, n, chunk):
        sl = slice(s, min(n, s + chunk))
        cols = np.empty((m, sl.stop - s))
        for i, c in enumerate(lines):
            cols[2 * i], cols[2 * i + 1] = _columns(c, t[sl], None if angle is None else angle[sl])
        G += cols @ cols.T
        b += cols @ x[sl]
    coef = np.linalg.lstsq(G, b, rcond=1e-12)[0]
    fitted = np.zeros(n)
    for s in range(0, n, chunk):
        sl = slice(s, min(n, s + chunk))
        for i, c in enumerate(lines):
            cs, sn = _columns(c, t[sl], None if angle is None else angle[sl])
            fitted[sl] += coef[2 * i] * cs + coef[2 * i + 1] * sn
    return fitted, np.hypot(coef[0::2], coef[1::2])


def _velocity_amplitude(a: float, f: float, quantity: str) -> float:
    w = 2.0 * math.pi * f
    return a * w if quantity == "displacement" else (a / w if quantity == "acceleration" else a)


def _select(sp: _Spectra, known: list[_Candidate], detected: list[_Candidate], tacho: Tacho | None = None
            ) -> tuple[list[_Candidate], list[float]]:
    """The lines to subtract (known ones over their threshold, detected ones not near a known one -- within
    2/T, or the band a tracked order wanders over -- nor a kept tone), and the tones kept."""
    step = 2.0 / sp.T
    chosen = sorted((c for c in known if c.ratio > c.threshold), key=lambda c: c.offset)
    # one candidate per line: the source whose expected frequency it is nearest (relative to its tolerance)
    uniq: list[_Candidate] = []
    for c in chosen:
        if all(abs(c.frequency - u.frequency) > step for u in uniq):
            uniq.append(c)
    wander = 0.0 if tacho is None else 3.0 * tacho.wander

    def near(c: _Candidate, u: _Candidate) -> bool:
        return abs(c.frequency - u.frequency) <= max(step, wander * u.frequency if u.angle_order else 0.0)

    rest = []
    for c in detected:
        if any(near(c, u) for u in uniq):
            continue
        # a line where a known source's line is expected is that source's, however weak the source's own
        # search found it (an order amplified at a resonance stands out in the time domain first)
        owner = next((k for k in known if abs(c.frequency - k.centre) <= k.half + step), None)
        if owner is not None:
            uniq.append(dataclasses.replace(c, source=owner.source, angle_order=owner.angle_order))
        else:
            rest.append(c)
    # the band's continuous power against each unexplained tone's power a^2/2 = 3 I/(2 T)
    lo = int(np.searchsorted(sp.fw, TONE_BAND[0], side="left"))
    hi = int(np.searchsorted(sp.fw, TONE_BAND[1] + 1e-9, side="right"))
    band_power = float(np.sum(sp.Pw[lo:hi]) * sp.df_welch)

    def power(c: _Candidate) -> float:  # a^2 / 2 = 3 I / (2 T)
        return 1.5 * float(sp.I[int(np.argmin(np.abs(sp.f - c.frequency)))]) / sp.T

    # the band's continuous power: its Welch power less that of every line in it
    band_power -= sum(power(c) for c in uniq + rest if TONE_BAND[0] <= c.frequency <= TONE_BAND[1])
    kept: list[float] = []
    for c in sorted(rest, key=lambda c: -c.ratio):
        in_band = TONE_BAND[0] <= c.frequency <= TONE_BAND[1]
        harmonic = any(abs(c.frequency / f0 - round(c.frequency / f0)) * f0 <= step and round(c.frequency / f0) >= 2
                       for f0 in kept[:1])
        mains = any(abs(c.frequency - k * fm) <= MAINS_TOLERANCE * k * fm
                    for fm in MAINS_FREQUENCIES for k in range(1, int(c.frequency / fm) + 2))
        if (in_band and not kept and not mains and power(c) > max(band_power, 0.0)) or harmonic:
            kept.append(c.frequency)
    lines = uniq + [c for c in rest if all(abs(c.frequency - k) > step for k in kept)]
    return sorted(lines, key=lambda c: c.frequency), sorted(kept)


def _drift(x: np.ndarray, fs: float) -> tuple[float, float]:
    """(slope [unit/s], intercept [unit]) of the least-squares line through the record where the slope is
    significant, |slope| > DRIFT_Z se, with se^2 = 6 S_0 / T^3 the variance of a stationary record's slope
    (S_0 its one-sided PSD at 0.1-0.5 Hz, T its length); else (0, 0): an ideal record is left as it is."""
    n = x.size
    t = np.arange(n) / fs
    slope, icpt = np.polyfit(t, x, 1)
    nper = min(n, int(round(_SEGMENT * fs)))
    f, P = scipy.signal.welch(x, fs, window="hann", nperseg=nper, noverlap=nper // 2, detrend="linear")
    low = (f >= 0.1) & (f <= 0.5)
    S0 = float(np.mean(P[low])) if low.any() else float(np.mean(P[1:3]))
    se = math.sqrt(6.0 * S0 / (n / fs) ** 3)
    return (float(slope), float(icpt)) if abs(slope) > DRIFT_Z * se else (0.0, 0.0)


def clean_record(samples: Any, fs: float, bench: BenchLines | None = None, *, quantity: str = "velocity",
                 reference: Any = None, reference_field: str = "reference") -> tuple[np.ndarray, Conditioning]:
    """Take drop-outs, drift and deterministic lines out of a record (module docstring, BENCH.md 11.4).

    Parameters
    ----------
    samples : array_like
        The record, 1-D, SI units of ``quantity`` [m/s, m or m/s^2].
    fs : float
        Sampling rate [Hz].
    bench : BenchLines, optional
        Stated speed, radii and mains frequency; None: only detected lines are taken out.
    quantity : str
        ``velocity``, ``displacement`` or ``acceleration`` (for the reported amplitudes in m/s).
    reference : array_like, optional
        A once-per-revolution tacho record on the same time base (:func:`read_tacho`).
    reference_field : str
        The reference's name in errors.

    Returns
    -------
    samples : numpy.ndarray
        The cleaned record [SI unit of ``quantity``].
    conditioning : Conditioning
        What was taken out.

    Raises
    ------
    LineError
        A tacho record without pulses; a record that is drop-outs throughout.
    """
    x = np.ascontiguousarray(samples, dtype=float).ravel()
    fs = float(fs)
    n = x.size
    if n < 16 * max(5, int(round(BURST_WINDOW * fs))) or not np.all(np.isfinite(x)) or not fs > 0:
        return x, Conditioning()  # too short or not finite: the feature code says what is wrong with it
    tacho = None
    if reference is not None:
        ref = np.asarray(reference, dtype=float).ravel()
        if ref.size != n:
            raise LineError(f"{reference_field}: the tacho record has {ref.size} samples, the vibration record {n}",
                            reference_field, "tacho")
        tacho = read_tacho(ref, fs, None if bench is None else bench.rim_radius, field=reference_field)
    flags: list[str] = []
    raw = x
    t = np.arange(n) / fs
    # pass 1: exact holds and bursts out, then drift and lines found and fitted
    bad = find_dropouts(raw, fs)
    if bad.any():  # (a straight-line fill would leak the bending response into the band and hide lines)
        x = _fill(raw, bad)
    slope, icpt = _drift(x, fs)
    x = x - (slope * t + icpt) if slope else x
    f_top = min(LINE_F_TOP_REL * fs, LINE_F_TOP)
    sp = _spectra(x, fs, f_top)
    sp_angle = None if tacho is None else _angle_spectra(x, fs, tacho, min(ORDERS_F_TOP * 1.2, f_top))
    detected = [c for c in _detected(sp) if _coherence(x, fs, c.frequency) >= COHERENCE_MIN]
    known = [c if not (c.source.startswith("mains") and c.ratio > c.threshold
                       and _coherence(x, fs, c.frequency) < COHERENCE_MIN) else dataclasses.replace(c, ratio=0.0)
             for c in _known(sp, bench, tacho, sp_angle)]
    lines, kept = _select(sp, known, detected, tacho)
    out_lines: list[Line] = []
    fitted = np.zeros(n)
    if lines:
        fitted, amps = _fit_lines(x, fs, lines, None if tacho is None else tacho.angle)
        out_lines = [Line(c.frequency, _velocity_amplitude(float(a), c.frequency, quantity), c.source, c.ratio)
                     for c, a in zip(lines, amps, strict=True)]
    # pass 2: the raw record less drift and lines, where a hold that lines or mains added to after the
    # decoder (so that its samples were not exactly equal) is now a run of nearly equal samples
    x = raw - (slope * t + icpt) - fitted if (slope or lines) else raw
    if lines or bad.any():
        bad = bad | find_dropouts(x, fs, hold_tolerance=HOLD_TOLERANCE)
    if bad.any():
        x = _fill(x, bad)
        flags.append("dropouts")
    starts, _ = _runs(bad)
    if tacho is not None and tacho.speed is not None and bench is not None and bench.speed > 0 \
            and abs(tacho.speed / bench.speed - 1.0) > TACHO_MISMATCH:
        flags.append("speed_mismatch")
    if kept:
        flags.append("kept_tone")
    return x, Conditioning(tuple(out_lines), tuple(kept), int(starts.size), int(bad.sum()), float(slope), tacho,
                           tuple(flags))

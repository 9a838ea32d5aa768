"""Features of every channel of a multi-channel bench run.

A run is one test condition measured by one or more channels: ``lateral`` spots (z_m phi' at z_m below the
clamp, BENCH.md section 3), ``torsion`` spots (r theta' at radius r from the steering axis, BENCH.md 9.3)
and ``other`` channels (kept, not used by the fit). :func:`measure_channels` checks the channels against
each other and the strut, then measures the main features (BENCH.md 5) of every lateral and torsion channel
and the bending-peak features (BENCH.md 9.3, :mod:`calibration.features.bending`) of every lateral one.

Pure functions: the service maps file records to :class:`ChannelRecord` and stores the results.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.errors import ShimmyError
from calibration.features import bending, main_peak
from calibration.features.bending import BendingFeatures
from calibration.features.lines import BenchLines, Conditioning, LineError, clean_record
from calibration.features.main_peak import Features

#: Channel roles: the two the forward model predicts, and ``other`` (stored only).
CHANNEL_ROLES = ("lateral", "torsion", "other")


class ChannelError(ShimmyError):
    """A multi-channel run that cannot be analysed; ``field`` names the offending input."""

    def __init__(self, message: str, field: str) -> None:
        super().__init__(message)
        self.field = field


@dataclass(frozen=True)
class ChannelRecord:
    """One channel's record.

    Attributes
    ----------
    role : str
        ``lateral``, ``torsion`` or ``other``.
    position : float or None
        z_m below the clamp [m] (lateral) or r from the steering axis [m] (torsion); may be None for other.
    samples : numpy.ndarray
        The steady part of the record, SI units of ``quantity`` [m/s, m or m/s^2].
    fs : float
        Sampling rate [Hz].
    quantity : str
        ``velocity``, ``displacement`` or ``acceleration``.
    label : Any
        Bookkeeping (record number, node/direction).
    reference : array_like or None
        A once-per-revolution tacho record on the same time base (any unit), or None.
    """

    role: str
    position: float | None
    samples: Any
    fs: float
    quantity: str = "velocity"
    label: Any = None
    reference: Any = None


@dataclass(frozen=True)
class ChannelFeatures:
    """Measured features of one channel: main (lateral and torsion) and bending (lateral only), and what
    :func:`calibration.features.lines.clean_record` took out of its record before they were read."""

    role: str
    position: float | None
    main: Features | None
    bending: BendingFeatures | None
    label: Any = None
    conditioning: Conditioning | None = None


#: A torsion spot lies at most this many wheel tracks D from the steering axis (the fork, axle and wheels
#: reach about D/2 + R): a radius beyond it is a unit or typing error, not a spot on the gear [-].
TORSION_MAX_TRACKS = 2.0


def check_channels(records: Sequence[ChannelRecord], *, strut_below_clamp: float | None = None,
                   track: float | None = None) -> None:
    """Check a run's channels (bad input is refused): known roles, positions, a common sampling rate and length.

    Parameters
    ----------
    records : sequence of ChannelRecord
        The channels (positions [m], fs [Hz]).
    strut_below_clamp : float, optional
        L1 + L2 [m]: a lateral spot must lie at 0 < z_m <= strut_below_clamp (only z_m > 0 is checked without it).
    track : float, optional
        The gear's wheel track D [m]: a torsion spot must lie at 0 < r <= TORSION_MAX_TRACKS D (only r > 0
        is checked without it).

    Raises
    ------
    ChannelError
        With ``field`` naming the offending input (``channels[i].role``, ``channels[i].position``,
        ``channels[i].fs``, ``channels[i].samples``, ``channels``).
    """
    if not records:
        raise ChannelError("a run needs at least one channel", "channels")
    fs0 = float(records[0].fs)
    n0 = int(np.size(records[0].samples))
    for i, rec in enumerate(records):
        if rec.role not in CHANNEL_ROLES:
            raise ChannelError(f"channels[{i}].role = {rec.role!r}: expected one of {', '.join(CHANNEL_ROLES)}",
                               f"channels[{i}].role")
        pos = rec.position
        if rec.role in ("lateral", "torsion"):
            if pos is None or not math.isfinite(float(pos)):
                raise ChannelError(f"channels[{i}].position: a {rec.role} channel needs its position [m]",
                                   f"channels[{i}].position")
            pos = float(pos)
            if rec.role == "lateral" and (pos <= 0.0 or (strut_below_clamp is not None
                                                        and pos > strut_below_clamp + 1e-12)):
                top = f"{strut_below_clamp:g} m" if strut_below_clamp is not None else "the strut length"
                raise ChannelError(f"channels[{i}].position = {pos:g} m lies outside the strut: a lateral spot "
                                   f"must be 0 < z_m <= L1 + L2 = {top} below the clamp", f"channels[{i}].position")
            if rec.role == "torsion" and pos <= 0.0:
                raise ChannelError(f"channels[{i}].position = {pos:g} m: a torsion spot on the steering axis "
                                   "(r = 0) sees no r theta'; r must be > 0 m", f"channels[{i}].position")
            if rec.role == "torsion" and track is not None and pos > TORSION_MAX_TRACKS * track:
                raise ChannelError(f"channels[{i}].position = {pos:g} m: a torsion spot is on the gear, at most "
                                   f"{TORSION_MAX_TRACKS:g} wheel tracks ({TORSION_MAX_TRACKS * track:g} m) from "
                                   "the steering axis; is the radius in metres?", f"channels[{i}].position")
        if float(rec.fs) != fs0:
            raise ChannelError(f"channels[{i}].fs = {float(rec.fs):g} Hz differs from channels[0].fs = {fs0:g} Hz: "
                               "all channels of a run must share the sampling rate", f"channels[{i}].fs")
        if int(np.size(rec.samples)) != n0:
            raise ChannelError(f"channels[{i}].samples has {int(np.size(rec.samples))} samples, channels[0] has "
                               f"{n0}: all channels of a run must have the same length", f"channels[{i}].samples")


def measure_channels(records: Sequence[ChannelRecord], *, strut_below_clamp: float | None = None,
                     uncertainty: bool = True, bench: BenchLines | None = None,
                     track: float | None = None) -> list[ChannelFeatures]:
    """Features of every channel of a run (BENCH.md 5 and 9.3) after :func:`check_channels`.

    Each lateral and torsion record is first cleaned by :func:`calibration.features.lines.clean_record`: drop-outs,
    drift and deterministic lines (rotation orders, mains, detected lines) out, BENCH.md 11.4; its
    ``conditioning`` says what was taken out.

    Parameters
    ----------
    records : sequence of ChannelRecord
        The channels (samples in SI units, fs [Hz], positions [m], optional tacho ``reference``).
    strut_below_clamp : float, optional
        L1 + L2 [m], for the lateral-position check.
    track : float, optional
        The gear's wheel track D [m], for the torsion-position check.
    uncertainty : bool
        Jackknife uncertainties (BENCH.md 5.3).
    bench : BenchLines, optional
        Stated speed [m/s], radii [m] and mains frequency [Hz] where lines are looked for; None: only
        detected lines are taken out.

    Returns
    -------
    list of ChannelFeatures
        In the order of ``records``; ``other`` channels carry no features, torsion channels no bending ones.

    Raises
    ------
    ChannelError
        The channels disagree, or a channel's tacho record has no pulses (``field`` names it).
    """
    check_channels(records, strut_below_clamp=strut_below_clamp, track=track)
    out = []
    for i, rec in enumerate(records):
        if rec.role == "other":
            out.append(ChannelFeatures(rec.role, rec.position, None, None, rec.label))
            continue
        try:
            samples, cond = clean_record(rec.samples, rec.fs, bench, quantity=rec.quantity,
                                         reference=rec.reference, reference_field=f"channels[{i}].reference")
        except LineError as exc:
            field = exc.field if exc.field.startswith("channels[") else f"channels[{i}].{exc.field}"
            raise ChannelError(f"channels[{i}]: {exc}" if field != exc.field else str(exc), field) from None
        main = main_peak.measure_features(samples, rec.fs, rec.quantity, uncertainty=uncertainty)
        bend = (bending.measure_bending(samples, rec.fs, rec.quantity, uncertainty=uncertainty)
                if rec.role == "lateral" else None)
        out.append(ChannelFeatures(rec.role, None if rec.position is None else float(rec.position), main, bend,
                                   rec.label, cond))
    return out


#: The six feature slots of a channel, in the order of the calibration's residual blocks.
FEATURE_SLOTS = ("frequency", "amplitude", "zeta", "bending.frequency", "bending.amplitude", "bending.zeta")


def feature_correlation(channels: Sequence[ChannelFeatures]) -> np.ndarray:
    """Correlation of all the features of one run, from their joint delete-one-segment replicates.

    The channels of a run are measured on one record length and sampling rate, so their Welch segments
    coincide; deleting segment i from every channel at once gives one replicate of the run's whole feature
    vector (main f_d, A_d, zeta_d; bending f_b, A_b, zeta_b per channel). The correlation of these M
    replicates estimates that of the features' errors, which the jackknife u of each feature alone does not
    carry: within a channel (A_d and zeta_d trade against each other) and across channels (a lateral and a
    torsion spot see the same oscillation). ``benchmarks/bench_feature_correlation.py`` prints it for the
    bundled scan runs (|rho| up to 0.99).

    Parameters
    ----------
    channels : sequence of ChannelFeatures
        The run's channels, measured with uncertainties (their ``replicates``).

    Where a floor of BENCH.md 5.3 lifted a feature's u above the jackknife's own s (u(f_d) >= 0.01 Hz,
    u(zeta_b) >= 0.001, ...), its residual error/u varies less than one u, and the entry is the correlation
    of the residuals, rho_ij min(1, s_i/u_i) min(1, s_j/u_j), unit diagonal.

    Returns
    -------
    numpy.ndarray
        (6 C, 6 C) correlation [-], slots in channel order then :data:`FEATURE_SLOTS` order; NaN rows and
        columns where a slot has no replicates (``other`` channels, torsion bending slots, unresolved zeta,
        features measured without uncertainty, replicates that do not vary).
    """
    from calibration.features.main_peak import _jackknife_u

    cols, stds = [], []
    m = None
    for cf in channels:
        for block in (cf.main, cf.bending):
            reps = None if block is None else getattr(block, "replicates", None)
            if reps is not None:
                m = reps.shape[0] if m is None else m
                if reps.shape[0] != m:
                    raise ChannelError("the channels' features were measured on different segments", "channels")
            cols.append(reps)
            stds.append([math.nan] * 3 if block is None else
                        [float(getattr(block, k)) for k in ("frequency_std", "amplitude_std", "zeta_std")])
    n = 3 * len(cols)
    out = np.full((n, n), np.nan)
    if m is None:
        return out
    R = np.column_stack([np.full((m, 3), np.nan) if c is None else np.asarray(c, dtype=float) for c in cols])
    ok = np.all(np.isfinite(R), axis=0) & (np.std(R, axis=0) > 0)
    idx = np.flatnonzero(ok)
    if idx.size:
        rho = np.corrcoef(R[:, idx], rowvar=False).reshape(idx.size, idx.size)
        # where a floor lifted u above the jackknife's own s, the residual r = error/u varies less than 1 and
        # its correlation with the others is rho s_i s_j / (u_i u_j): scale by a = min(1, s/u)
        u = np.asarray(stds, dtype=float).reshape(-1)[idx]
        s = np.array([_jackknife_u(R[:, i]) for i in idx])
        a = np.where(np.isfinite(u) & (u > 0), np.minimum(1.0, s / u), 1.0)
        rho = rho * np.outer(a, a)
        np.fill_diagonal(rho, 1.0)
        out[np.ix_(idx, idx)] = rho
    return out

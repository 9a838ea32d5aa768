"""Validation of a record and its run metadata before anything is stored (issue 4 item 3).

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
| speed <= 0, strut length <= 0, load/pressures <= 0 | InvalidMetadataError ``speed``, ``strut_outer_length``, ... |
| unknown gear | InvalidMetadataError ``unknown_gear`` |
| z_m missing | InvalidMetadataError ``z_m_missing`` |

Defaults (documented decision): ``load``, ``p_L`` and ``p_R`` default to the gear file's ``[operating] load``
and ``[tyre] p_L``/``p_R``; ``z_m`` defaults to the gear's ``[bench] z_m`` **only if the gear file has a
``[bench]`` section with z_m** (the bench gear does; the paper's full-size gear does not, so a run against
it without z_m is refused). Every defaulted field is recorded in the run's metadata (``defaults``), so a
stored run never depends on a later edit of the gear file.

Suspicious but usable records are stored with the quality flags of ``calibration.spectrum`` (clipping,
non-stationary dominant frequency, low peak-to-floor ratio, ...) plus ``zero_run`` from
:func:`ingest_flags` (a run of exact zeros: pyuff writes NaN as 0, so a writer's NaN gap looks like this).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import asdict, dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from calibration import spectrum
from calibration.errors import GearFileError
from calibration.gear import Gear, load_gear
from service.ingest.errors import FileTooLargeError, InvalidContentError, InvalidMetadataError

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
    nperseg = int(round(spectrum.SEGMENT_DURATION * fs))
    step = nperseg - nperseg // 2
    return nperseg + (spectrum.MIN_SEGMENTS - 1) * step


def min_sampling_rate() -> float:
    """Lowest sampling rate of the analysis band [Hz] (exclusive): twice the top bin, 2 x 60 Hz."""
    return 2.0 * spectrum.F_MAX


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
            f"sampling rate {fs:g} Hz is below the analysis band: the features use 0.1-{spectrum.F_MAX:g} Hz, so fs "
            f"must be > {f_min:g} Hz (bench records: 2-25 kHz)", code="fs_below_band")
    need = min_samples(fs)
    if x.size < need:
        raise InvalidContentError(
            f"the record is too short: {x.size / fs:.4g} s ({x.size} samples at {fs:g} Hz); the analysis needs at "
            f"least {need / fs:.4g} s ({spectrum.MIN_SEGMENTS} Welch segments of {spectrum.SEGMENT_DURATION:g} s with "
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


# ------------------------------------------------------------------------------------------ metadata


@dataclass(frozen=True)
class RunMetadata:
    """What the user states about a run (BENCH.md section 6). SI units.

    Attributes
    ----------
    gear : str
        Gear name under ``data/gears`` or a path to a gear TOML file.
    strut_outer_length : float
        L1 [m], > 0.
    speed : float
        Flywheel surface speed V [m/s], > 0.
    load : float, optional
        Total vertical load F_z [N]; default the gear's ``[operating] load``.
    p_L, p_R : float, optional
        Tyre pressure / rated pressure [-]; default the gear's.
    z_m : float, optional
        Vibrometer spot below the clamp [m]; default the gear's ``[bench] z_m`` if it has one.
    record : int, optional
        1-based record number in a multi-record UFF file.
    node, direction : optional
        UFF response node and direction, instead of ``record``.
    sampling_rate : float, optional
        fs [Hz]: required for a one-column text file; otherwise checked against the file and used when more
        precise than a UFF header.
    unit : str, optional
        Unit of the values when the file does not state it.
    quantity : str, optional
        The quantity the caller expects (``velocity``, ...); refused if the record holds another.
    start_time : datetime or ISO 8601 str, optional
        Start of the record (naive times are taken as UTC).
    operator, notes, label : str, optional
        Descriptive; not part of the run's identity.
    """

    gear: str
    strut_outer_length: float
    speed: float
    load: float | None = None
    p_L: float | None = None
    p_R: float | None = None
    z_m: float | None = None
    record: int | None = None
    node: int | None = None
    direction: int | str | None = None
    sampling_rate: float | None = None
    unit: str | None = None
    quantity: str | None = None
    start_time: datetime | str | None = None
    operator: str | None = None
    notes: str | None = None
    label: str | None = None

    #: Accepted alternative keys in :meth:`from_mapping`.
    ALIASES = {"l1": "strut_outer_length", "L1": "strut_outer_length", "v": "speed", "V": "speed",
               "fs": "sampling_rate", "p_l": "p_L", "p_r": "p_R", "Fz": "load", "F_z": "load",
               "gear_id": "gear", "id": "label", "run_id": "label"}

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> RunMetadata:
        """Build from a dict (API form, manifest entry); unknown keys are refused.

        Raises
        ------
        InvalidMetadataError
            ``code="unknown_field"`` or ``missing`` (gear, strut_outer_length, speed).
        """
        names = set(cls.__dataclass_fields__)
        kwargs: dict[str, Any] = {}
        for key, value in data.items():
            name = cls.ALIASES.get(key, key)
            if name not in names:
                raise InvalidMetadataError(f"unknown metadata field {key!r}; expected {', '.join(sorted(names))}",
                                           code="unknown_field", field=key)
            kwargs[name] = value
        for required in ("gear", "strut_outer_length", "speed"):
            if kwargs.get(required) is None:
                raise InvalidMetadataError(f"metadata field {required!r} is required", code="missing", field=required)
        return cls(**kwargs)

    def to_dict(self) -> dict[str, Any]:
        """Plain dict of the fields."""
        out = asdict(self)
        if isinstance(self.start_time, datetime):
            out["start_time"] = self.start_time.isoformat()
        return out


@dataclass(frozen=True)
class ResolvedMetadata:
    """Validated metadata with the gear loaded and the defaults applied (SI units)."""

    gear: Gear
    strut_outer_length: float
    speed: float
    load: float
    p_L: float
    p_R: float
    z_m: float
    start_time: datetime | None
    operator: str | None
    notes: str | None
    label: str | None
    defaults: tuple[str, ...] = field(default_factory=tuple)


def _number(name: str, value: Any, unit: str, *, lo: float = 0.0, hi: float = math.inf, meaning: str = "") -> float:
    if isinstance(value, bool):
        value = None
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise InvalidMetadataError(f"{name} = {value!r}: expected a number in {unit}{meaning}", code=name,
                                   field=name) from None
    if not math.isfinite(v) or not (lo < v < hi):
        upper = f" and < {hi:g} {unit}" if math.isfinite(hi) else ""
        raise InvalidMetadataError(f"{name} = {v:g} {unit}: expected a finite value > {lo:g}{upper}{meaning}",
                                   code=name, field=name)
    return v


def _start_time(value: datetime | str | None) -> datetime | None:
    if value is None or value == "":
        return None
    if isinstance(value, str):
        try:
            value = datetime.fromisoformat(value.strip().replace("Z", "+00:00"))
        except ValueError:
            raise InvalidMetadataError(f"start_time {value!r}: expected ISO 8601, e.g. 2025-03-01T10:15:00+01:00",
                                       code="start_time", field="start_time") from None
    if not isinstance(value, datetime):
        raise InvalidMetadataError(f"start_time {value!r}: expected a date and time", code="start_time",
                                   field="start_time")
    return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)


def _text(name: str, value: Any, limit: int) -> str | None:
    if value is None:
        return None
    s = str(value).strip()
    if len(s) > limit:
        raise InvalidMetadataError(f"{name} is {len(s)} characters long; at most {limit}", code=name, field=name)
    return s or None


def validate_metadata(meta: RunMetadata) -> ResolvedMetadata:
    """Check the run metadata, load the gear and apply the documented defaults.

    Raises
    ------
    InvalidMetadataError
        ``unknown_gear``, ``strut_outer_length``, ``speed``, ``load``, ``p_L``, ``p_R``, ``z_m``,
        ``z_m_missing``, ``start_time``, ...
    """
    length = _number("strut_outer_length", meta.strut_outer_length, "m", hi=50.0,
                     meaning=" (the strut outer-cylinder free length L1 in metres, e.g. 0.17)")
    speed = _number("speed", meta.speed, "m/s", hi=1e4, meaning=" (the flywheel surface speed)")
    try:
        gear = load_gear(meta.gear)
    except GearFileError as exc:
        raise InvalidMetadataError(f"unknown gear: {exc}", code="unknown_gear", field="gear") from None
    defaults: list[str] = []

    def default(name: str, value: Any, fallback: float | None) -> Any:
        if value is None and fallback is not None:
            defaults.append(name)
            return fallback
        return value

    load = _number("load", default("load", meta.load, gear.params.get("load")), "N",
                   meaning=" (total vertical load on both wheels)")
    p_L = _number("p_L", default("p_L", meta.p_L, gear.params.get("p_L")), "(pressure / rated pressure)", hi=3.5)
    p_R = _number("p_R", default("p_R", meta.p_R, gear.params.get("p_R")), "(pressure / rated pressure)", hi=3.5)
    z_value = default("z_m", meta.z_m, gear.bench.get("z_m") if gear.bench else None)
    if z_value is None:
        raise InvalidMetadataError(
            f"z_m is missing: give the vibrometer spot distance below the clamp [m] (--z-m); gear {gear.name!r} has "
            "no [bench] z_m default", code="z_m_missing", field="z_m")
    z_m = _number("z_m", z_value, "m", hi=50.0, meaning=" (vibrometer spot distance below the clamp)")
    return ResolvedMetadata(
        gear=gear, strut_outer_length=length, speed=speed, load=load, p_L=p_L, p_R=p_R, z_m=z_m,
        start_time=_start_time(meta.start_time), operator=_text("operator", meta.operator, 200),
        notes=_text("notes", meta.notes, 100_000), label=_text("label", meta.label, 200), defaults=tuple(defaults))

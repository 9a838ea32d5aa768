"""Validation of a record and its run metadata before anything is stored.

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

import json
import math
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from pathlib import Path
from typing import Annotated, Any

import numpy as np
from pydantic import (
    AliasChoices,
    BaseModel,
    ConfigDict,
    Field,
    PrivateAttr,
    ValidationError,
    field_validator,
    model_validator,
)

from calibration import features
from calibration.errors import GearFileError
from calibration.gear import Gear, load_gear
from calibration.parameters import BOUNDS, QUANTITIES, REMOVED_NAMES, canonical_name
from service.common import MAX_ID
from service.conditions import OutsideEnvelopeError, check_condition
from service.ingest.channels import ChannelSpec
from service.ingest.errors import FileTooLargeError, InvalidContentError, InvalidMetadataError
from service.settings import Settings, get_settings

#: The earliest plausible start of a bench record (laser vibrometers of the PSV kind date from the 1990s).
EARLIEST_START = datetime(1980, 1, 1, tzinfo=UTC)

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


# ------------------------------------------------------------------------------------------ metadata


#: Form and manifest spellings of non-quantity fields, on top of :data:`calibration.parameters.ALIASES`.
_FIELD_ALIASES = {"gear": ("gear_id",), "label": ("id", "run_id")}


def _names(field: str) -> AliasChoices:
    q = QUANTITIES.get(field)
    return AliasChoices(*(q.names if q else (field, *_FIELD_ALIASES.get(field, ()))))


#: The bench properties, resolved from the run metadata, else the gear's ``[bench]`` section, else a setting: the
#: flywheel rim radius R_fw [m] and the mains frequency [Hz], within :data:`calibration.parameters.BOUNDS`
#: whatever their source. Where each came from is stored: ``run``, ``gear`` or ``setting`` (None: unknown).
BENCH_PROPERTIES = ("rim_radius", "mains_frequency")


def _positive(field: str, note: str = "", *, required: bool = False) -> Any:
    """A finite float within the physical bounds of ``field`` (:data:`calibration.parameters.BOUNDS`, inclusive)
    [SI unit of ``field``], optional unless ``required``, described by the glossary and ``note``.

    The bounds hold whatever the gear; the gear's own envelope (:func:`calibration.gear.envelope`) narrows them at
    ingestion (:func:`check_envelope`). An envelope's lower bound may be 0 (a default load range is
    (0, 4 x nominal]), so the lower bounds of the table keep a number like 5e-324 out."""
    bounds = BOUNDS[field]
    return Field(... if required else None, ge=bounds.lo, le=bounds.hi, allow_inf_nan=False,
                 validation_alias=_names(field),
                 description=f"{QUANTITIES[field].describe(note)}; range {bounds.text()}")


class RunMetadata(BaseModel):
    """What the user states about a run (BENCH.md section 6), SI units: the one model of the upload form, the
    manifest entries and the CLI's ``ingest`` options, and the OpenAPI schema of ``POST /runs``.

    Fields take their public names (:mod:`calibration.parameters`) or an alias (``l1``, ``fs``, ``p_l``, ...);
    empty strings and None count as not given. Construction raises
    :class:`~service.ingest.errors.InvalidMetadataError` naming the field as it was sent: ``missing``,
    ``unknown_field``, or the field's public name as ``code`` for a malformed or out-of-range value.
    """

    model_config = ConfigDict(extra="forbid", frozen=True, str_strip_whitespace=True)

    gear: str = Field(min_length=1, max_length=400, validation_alias=_names("gear"),
                      description="gear name (a bundled gear, e.g. `bench-uav`; the CLI also takes a path)")
    strut_outer_length: float = _positive("strut_outer_length", "e.g. 0.17", required=True)
    speed: float = _positive("speed", required=True)
    load: float | None = _positive("load", "default the gear's")
    p_L: float | None = _positive("p_L", "default the gear's")
    p_R: float | None = _positive("p_R", "default the gear's")
    z_m: float | None = _positive("z_m", "default the gear's [bench] z_m")
    record: int | None = Field(None, ge=0, le=MAX_ID, description="1-based record number in a multi-record UFF file")
    node: int | None = Field(None, ge=0, le=MAX_ID, description="UFF response node of the record (with `direction`)")
    direction: int | Annotated[str, Field(max_length=8)] | None = Field(
        None, description="UFF response direction: -6..6 or +X, -Y, ...")
    sampling_rate: float | None = _positive("sampling_rate", "needed for a one-column text file; else checked "
                                            "against the file")
    unit: str | None = Field(None, max_length=40, description="unit of the values when the file does not say "
                             "(m/s, mm/s, µm, g, ...)")
    quantity: str | None = Field(None, max_length=40, description="the quantity expected (`velocity`, ...); refused "
                                 "if the record holds another")
    start_time: datetime | None = Field(None, description="start of the record, ISO 8601 (naive times are UTC)")
    operator: str | None = Field(None, max_length=200, description="who measured")
    notes: str | None = Field(None, max_length=100_000, description="free text")
    label: str | None = Field(None, max_length=200, validation_alias=_names("label"),
                              description="short label of the run, e.g. H1-V05")
    channels: list[ChannelSpec] | None = Field(
        None, max_length=10_000, description='channel mapping of a multi-record file, JSON: [{"record": 1, "role": '
        '"lateral", "position": 0.08}, {"record": 2, "role": "torsion", "position": 0.05}], or by scan point: '
        '[{"point": 7, "role": "lateral", "position": 0.08}] (the point\'s vibrometer time record; position [m]: '
        'z_m below the clamp, or r from the steering axis); default: one record, or the file\'s geometry')
    rim_radius: float | None = _positive("rim_radius", "default the gear's [bench] rim_radius, else unknown")
    mains_frequency: float | None = _positive("mains_frequency", "default the gear's [bench] mains_frequency, else "
                                              "the setting SHIMMYLAB_MAINS_FREQUENCY (50)")

    #: The name each field was sent under (``l1``, ``fs``, ...), to name it as sent in later errors.
    _sent: dict[str, str] = PrivateAttr(default_factory=dict)

    def __init__(self, **data: Any) -> None:
        try:
            super().__init__(**data)
        except ValidationError as exc:
            raise metadata_error(exc) from None
        for key in data:
            name = _ALIAS_FIELD.get(canonical_name(str(key)), canonical_name(str(key)))
            if name in type(self).model_fields:
                self._sent[name] = str(key)

    def sent_name(self, field: str) -> str:
        """The name ``field`` was sent under (its public name when it was not sent)."""
        return self._sent.get(field, field)

    @model_validator(mode="before")
    @classmethod
    def _drop_empty(cls, data: Any) -> Any:
        if isinstance(data, Mapping):
            return {k: v for k, v in data.items() if v is not None and not (isinstance(v, str) and not v.strip())}
        return data

    @field_validator("direction", mode="before")
    @classmethod
    def _direction_number(cls, value: Any) -> Any:
        if isinstance(value, str) and re.fullmatch(r"\s*[+-]?\d{1,2}\s*", value):
            return int(value)
        return value

    @field_validator("channels", mode="before")
    @classmethod
    def _channels_json(cls, value: Any) -> Any:
        if isinstance(value, str | bytes):
            try:
                value = json.loads(value)
            except json.JSONDecodeError as exc:
                raise ValueError(f"not valid JSON ({exc.msg} at character {exc.pos})") from None
            except RecursionError:
                raise ValueError("nested too deeply: expected a flat list of channel objects") from None
        if isinstance(value, list) and not value:
            raise ValueError('expected a non-empty list [{"record": 1, "role": "lateral", "position": 0.08}, ...]; '
                             "leave the field out for a single record")
        return value

    @field_validator("start_time")
    @classmethod
    def _utc(cls, value: datetime | None) -> datetime | None:
        if value is None:
            return None
        value = value.replace(tzinfo=UTC) if value.tzinfo is None else value
        try:
            utc = value.astimezone(UTC)
        except (OverflowError, ValueError):
            raise ValueError("start_time lies outside the representable dates") from None
        latest = datetime.now(UTC) + timedelta(days=1)
        if not EARLIEST_START <= utc <= latest:
            raise ValueError(f"start_time {value.isoformat()} must lie between {EARLIEST_START.date()} and "
                             "tomorrow: a record's start, as the vibrometer's clock gives it")
        return value

    @classmethod
    def from_mapping(cls, data: Mapping[str, Any]) -> RunMetadata:
        """Build from a dict (API form, manifest entry); unknown keys are refused (``unknown_field``)."""
        return cls(**{str(k): v for k, v in data.items()})

    def to_dict(self) -> dict[str, Any]:
        """Plain JSON-ready dict of the fields."""
        return self.model_dump(mode="json")


def metadata_error(exc: ValidationError) -> InvalidMetadataError:
    """The :class:`InvalidMetadataError` of a failed :class:`RunMetadata`: the first failed field, named as sent (a
    removed spelling such as ``strut_length`` first, with its public name now)."""
    for e in exc.errors():
        old = str(e["loc"][0]) if e["type"] == "extra_forbidden" and e["loc"] else None
        if old in REMOVED_NAMES:
            return InvalidMetadataError(f"metadata field {old!r} is now called {REMOVED_NAMES[old]!r}; send the run's "
                                        f"{QUANTITIES[REMOVED_NAMES[old]].describe()} as {REMOVED_NAMES[old]}",
                                        code="unknown_field", field=old)
    err = exc.errors()[0]
    sent = str(err["loc"][0])[:60] if err["loc"] else None
    if sent == "channels" and len(err["loc"]) > 1:  # name the channel and its key: channels[1].role
        sent += "".join(f"[{x}]" if isinstance(x, int) else f".{x}" for x in err["loc"][1:3])
        return InvalidMetadataError(f"{sent}: {err['msg'].removeprefix('Value error, ')} (expected "
                                    '{"record": N, "role": "lateral"|"torsion"|"other", "position": metres})',
                                    code="channels", field=sent)
    name = canonical_name(sent) if sent else None
    name = _ALIAS_FIELD.get(name, name)
    info = RunMetadata.model_fields.get(name or "")
    meaning = f" ({info.description})" if info is not None and info.description else ""
    if err["type"] == "missing":
        return InvalidMetadataError(f"metadata field {sent!r} is required{meaning}", code="missing", field=sent)
    if err["type"] == "extra_forbidden":
        return InvalidMetadataError(f"unknown metadata field {sent!r}; expected {', '.join(RunMetadata.model_fields)}",
                                    code="unknown_field", field=sent)
    value = err.get("input")
    shown = f" = {value!r}"[:80] if value is not None else ""
    return InvalidMetadataError(f"{sent}{shown}: {err['msg'].removeprefix('Value error, ')}{meaning}",
                                code=name or "invalid_metadata", field=sent)


_ALIAS_FIELD = {alias: field for field, aliases in _FIELD_ALIASES.items() for alias in aliases}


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
    #: Flywheel rim radius R_fw [m]; None when neither the run nor the gear states it.
    rim_radius: float | None = None
    #: Mains frequency [Hz].
    mains_frequency: float = 50.0
    #: Where each bench property came from: ``run``, ``gear`` or ``setting`` (None: unknown).
    bench_sources: dict[str, str | None] = field(default_factory=dict)


def validate_metadata(meta: RunMetadata, gear: Gear | None = None,
                      settings: Settings | None = None) -> ResolvedMetadata:
    """Check the run metadata, load the gear (unless ``gear``, resolved through the registry, is given) and
    apply the documented defaults.

    The bench properties resolve in the order run metadata, then the gear's ``[bench]`` section (recorded in
    ``defaults``), then a setting: ``rim_radius`` [m] has no setting (None: unknown), ``mains_frequency`` [Hz]
    defaults to ``settings.mains_frequency`` (50 Hz unless ``SHIMMYLAB_MAINS_FREQUENCY`` says otherwise).

    Raises
    ------
    InvalidMetadataError
        ``unknown_gear``, ``strut_outer_length``, ``speed``, ``load``, ``p_L``, ``p_R``, ``z_m``,
        ``z_m_missing``, ``start_time``, ...
    """
    try:
        gear = gear if gear is not None else load_gear(meta.gear)
    except GearFileError as exc:
        raise InvalidMetadataError(f"unknown gear: {exc}", code="unknown_gear", field="gear") from None
    defaults: list[str] = []

    def default(name: str, value: float | None, fallback: Any) -> float | None:
        # the gear file's values are checked by load_gear against the same bounds (calibration.gear.SCHEMA)
        if value is None and fallback is not None:
            defaults.append(name)
            return float(fallback)
        return value

    load = default("load", meta.load, gear.params.get("load"))
    p_L, p_R = default("p_L", meta.p_L, gear.params.get("p_L")), default("p_R", meta.p_R, gear.params.get("p_R"))
    z_m = default("z_m", meta.z_m, gear.bench.get("z_m") if gear.bench else None)
    if z_m is None:
        raise InvalidMetadataError(
            f"z_m is missing: give the vibrometer spot distance below the clamp z_m [m]; gear {gear.name!r} has no "
            "[bench] z_m default", code="z_m_missing", field="z_m")
    bench = gear.bench or {}
    sources: dict[str, str | None] = {}
    resolved: dict[str, float | None] = {}
    for name in BENCH_PROPERTIES:
        given = getattr(meta, name)
        if given is not None:
            resolved[name], sources[name] = float(given), "run"
        elif bench.get(name) is not None:
            resolved[name], sources[name] = float(bench[name]), "gear"
            defaults.append(name)
        else:
            resolved[name], sources[name] = None, None
    if resolved["mains_frequency"] is None:
        resolved["mains_frequency"] = float((settings or get_settings()).mains_frequency)
        sources["mains_frequency"] = "setting"
    mains = BOUNDS["mains_frequency"]
    if not mains.contains(resolved["mains_frequency"]):  # a gear file's or the setting's value (the form's is checked)
        where = {"gear": f"gear {gear.name!r} [bench] mains_frequency", "setting": "the setting mains_frequency",
                 "run": "mains_frequency"}[sources["mains_frequency"] or "run"]
        raise InvalidMetadataError(f"{where} = {resolved['mains_frequency']:g} Hz: expected {mains.lo:g} to "
                                   f"{mains.hi:g} Hz (50 or 60); give the run's mains_frequency",
                                   code="mains_frequency", field="mains_frequency")
    return ResolvedMetadata(
        gear=gear, strut_outer_length=meta.strut_outer_length, speed=meta.speed,
        load=load, p_L=p_L, p_R=p_R, z_m=z_m, start_time=meta.start_time,
        operator=meta.operator, notes=meta.notes, label=meta.label, defaults=tuple(defaults),
        rim_radius=resolved["rim_radius"], mains_frequency=float(resolved["mains_frequency"]),
        bench_sources=sources)


def check_envelope(meta: RunMetadata, resolved: ResolvedMetadata) -> None:
    """Refuse a stated condition outside the gear's envelope (:func:`service.conditions.check_condition`).

    Only the values the user gave are checked (a default is the gear's nominal value, inside by construction):
    ``strut_outer_length`` [m], ``speed`` [m/s], ``load`` [N], ``p_L``, ``p_R`` [-]. One run far outside,
    e.g. ``load = 1e300``, would otherwise make every later calibration of the gear diverge.

    Raises
    ------
    InvalidMetadataError
        ``code`` the public field name, ``field`` the name as sent; the message gives the envelope range.
    """
    given = {name: getattr(resolved, name) for name in ("strut_outer_length", "speed", "load", "p_L", "p_R")
             if getattr(meta, name) is not None}
    try:
        check_condition(resolved.gear, given, physical=False)
    except OutsideEnvelopeError as exc:
        v = exc.violations[0]
        sent = meta.sent_name(v.field)
        message = v.message if sent == v.field else f"{sent} ({v.field}): {v.message}"
        raise InvalidMetadataError(message, code=v.field, field=sent) from None

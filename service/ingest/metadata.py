"""The run metadata of an upload (:class:`RunMetadata`): the condition, the gear, the vibrometer spot and the
bench properties, checked against the one bounds table (:data:`calibration.quantities.BOUNDS`), resolved
against the gear file (:func:`validate_metadata`: its defaults, its ``[bench]`` section, a setting) and checked
against the gear's envelope (:func:`check_envelope`).

The checks of the file and the samples are in :mod:`service.ingest.validate`; the defaults and the error codes
are listed there.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import UTC, datetime, timedelta
from typing import Annotated, Any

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

from calibration.errors import GearFileError
from calibration.gear import Gear, load_gear
from calibration.parameters import BOUNDS, QUANTITIES, REMOVED_NAMES, canonical_name
from service.common import MAX_ID
from service.conditions import OutsideEnvelopeError, check_condition
from service.ingest.channels import ChannelSpec
from service.ingest.errors import InvalidMetadataError
from service.settings import Settings, get_settings

#: The earliest plausible start of a bench record (laser vibrometers of the PSV kind date from the 1990s).
EARLIEST_START = datetime(1980, 1, 1, tzinfo=UTC)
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

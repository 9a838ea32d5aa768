"""Preparation of a bench record, touching no database: size limit, metadata, sha256 of the bytes, reader,
sample checks, then the run's identity and (separately, as it is the slow step) its features.

A run's identity is the sha256 of the file's bytes plus the sha256 of the canonical JSON of
:data:`IDENTITY_FIELDS` (:func:`metadata_hash`); :mod:`service.ingest.persistence` stores it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from calibration import features
from calibration.bench import strut_below_clamp
from calibration.features import (
    BenchLines,
    ChannelError,
    ChannelFeatures,
    ChannelRecord,
    check_channels,
    measure_channels,
)
from calibration.gear import Gear
from service.ingest.channels import (
    GEOMETRY_RULE,
    ChannelRead,
    ChannelSpec,
    channel_error,
    check_specs,
    geometry_mapping,
    head_frame_error,
    read_geometry_info,
    reference_record_number,
    resolve_points,
)
from service.ingest.errors import IngestError, InvalidContentError, InvalidMetadataError
from service.ingest.metadata import ResolvedMetadata, RunMetadata, check_envelope, validate_metadata
from service.ingest.readers import read_record
from service.ingest.record import Record, detect_format
from service.ingest.uff import RecordInfo, list_records, read_uff
from service.ingest.validate import check_file_size, check_samples, ingest_flags
from service.settings import Settings, get_settings

#: Fields whose values make a run's identity (with the file's sha256). Descriptive fields -- start time,
#: operator, notes, label, file name -- are not among them: re-ingesting with other notes returns the
#: existing run unchanged (rows are never edited in place).
IDENTITY_FIELDS = ("gear_sha256", "strut_outer_length", "speed", "load", "p_L", "p_R", "z_m", "record_number",
                   "sampling_rate", "quantity", "unit")

#: Identity fields present only when given: a multi-channel run's mapping, and bench properties stated in the
#: run's metadata (a gear's default is in ``gear_sha256`` already). Runs without them hash as they always did.
OPTIONAL_IDENTITY_FIELDS = ("channels", "rim_radius", "mains_frequency")

#: ``progress(stage, fraction)``: stage ``hash``, ``read``, ``validate``, ``features``, ``store`` or ``done``;
#: fraction of the whole ingestion done, 0..1.
ProgressCallback = Callable[[str, float], None]

_HASH_CHUNK = 4 * 1024 * 1024


@dataclass(frozen=True)
class PreparedRun:
    """Everything known about a run before the database is touched."""

    path: Path
    filename: str
    size: int
    sha256: str
    record: Record
    meta: ResolvedMetadata
    identity: dict[str, Any]
    metadata_sha256: str
    flags: tuple[str, ...]
    #: Every channel of the run, the primary (first lateral) one's record being ``record``.
    channels: tuple[ChannelRead, ...] = ()
    #: How the records were mapped to roles: ``single``, ``explicit`` or the geometry rule in words.
    channel_rule: str = "single"

    @property
    def primary_index(self) -> int:
        """Index of the primary channel in :attr:`channels`."""
        return next((i for i, c in enumerate(self.channels) if c.record is self.record), 0)


def file_sha256(path: str | Path, progress: Callable[[float], None] | None = None) -> str:
    """sha256 of a file's bytes [hex], read in chunks; ``progress(fraction)`` after each chunk."""
    p = Path(path)
    total = max(p.stat().st_size, 1)
    h = hashlib.sha256()
    done = 0
    with open(p, "rb") as fh:
        while chunk := fh.read(_HASH_CHUNK):
            h.update(chunk)
            done += len(chunk)
            if progress is not None:
                progress(done / total)
    return h.hexdigest()


def canonical_json(data: Any) -> str:
    """Deterministic JSON: sorted keys, no blanks, floats as ``repr`` (shortest round-trip)."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=False, ensure_ascii=False)


def metadata_hash(identity: Mapping[str, Any]) -> str:
    """sha256 [hex] of the canonical JSON of a run's identity fields."""
    missing = [k for k in IDENTITY_FIELDS if k not in identity]
    if missing:
        raise ValueError(f"identity lacks {missing}")
    # A multi-channel run's mapping is part of its identity; single-record runs hash as they always did.
    keys = IDENTITY_FIELDS + tuple(k for k in OPTIONAL_IDENTITY_FIELDS if k in identity)
    return hashlib.sha256(canonical_json({k: identity[k] for k in keys}).encode()).hexdigest()


def params_hash(params: Mapping[str, Any]) -> str:
    """sha256 [hex] of the canonical JSON of feature-analysis parameters."""
    return hashlib.sha256(canonical_json(params).encode()).hexdigest()


def coerce_metadata(metadata: RunMetadata | Mapping[str, Any]) -> RunMetadata:
    if isinstance(metadata, RunMetadata):
        return metadata
    if isinstance(metadata, Mapping):
        return RunMetadata.from_mapping(metadata)
    raise TypeError(f"metadata must be RunMetadata or a mapping, not {type(metadata).__name__}")


def report_progress(progress: ProgressCallback | None, stage: str, fraction: float) -> None:
    """Call ``progress(stage, fraction)`` (fraction clipped to 0..1), if given."""
    if progress is not None:
        progress(stage, min(max(fraction, 0.0), 1.0))


def prepare(path: str | Path, metadata: RunMetadata | Mapping[str, Any], *, settings: Settings | None = None,
            filename: str | None = None, progress: ProgressCallback | None = None,
            gear: Gear | None = None) -> PreparedRun:
    """Check a file and its metadata and read the record, touching no database.

    Parameters
    ----------
    path : str or Path
        The record file (UFF 58/58b, CSV, TXT).
    metadata : RunMetadata or mapping
        The run's condition (see :class:`~service.ingest.metadata.RunMetadata`).
    settings : Settings, optional
        For the size limit; default :func:`~service.settings.get_settings`.
    filename : str, optional
        Name to store (an upload's original name); default the path's name.
    gear : Gear, optional
        The gear the metadata's ``gear`` names, already resolved through the registry (by the caller, from
        the database); default: read the bundled file or the path it names.

    Raises
    ------
    IngestError
        Any failed check (see :mod:`service.ingest.validate`).
    """
    settings = settings or get_settings()
    p = Path(path)
    meta_in = coerce_metadata(metadata)
    report_progress(progress, "hash", 0.0)
    size = check_file_size(p, settings.max_upload_bytes)
    meta = validate_metadata(meta_in, gear=gear, settings=settings)
    check_envelope(meta_in, meta)
    sha = file_sha256(p, (lambda f: report_progress(progress, "hash", 0.1 * f)) if progress else None)
    report_progress(progress, "read", 0.1)
    selector = meta_in.record is not None or meta_in.node is not None or meta_in.direction is not None
    specs = check_specs(meta_in.channels) if meta_in.channels else None
    rule = "explicit" if specs else "single"
    if specs and selector:
        raise InvalidMetadataError("give either a channel mapping (channels) or one record (record, or node and "
                                   "direction), not both", code="channels", field="channels")
    is_uff = detect_format(p) == "uff"
    infos = list_records(p) if is_uff and (specs is not None or not selector) else None
    if specs is not None:
        specs = check_specs(resolve_points(specs, infos, p.name))
    if specs is None and not selector and infos is not None:
        specs = _geometry_specs(p, meta.z_m, infos)
        rule = GEOMETRY_RULE if specs else rule
    if specs is None:
        record = read_record(p, record=meta_in.record, node=meta_in.node, direction=meta_in.direction,
                             fs=meta_in.sampling_rate, unit=meta_in.unit)
        spec = ChannelSpec(record=record.number, role="lateral", position=meta.z_m)
        if infos is None and is_uff and record.n_records > 1:
            infos = list_records(p)
        channels = (ChannelRead(spec, record, _read_reference(p, infos, record.number, "reference")),)
    else:
        channels = _read_channels(p, specs, meta_in.sampling_rate, meta_in.unit, infos)
        primary = next(c for c in channels if c.spec.role == "lateral")
        record = primary.record
        meta = _lateral_z_m(meta, float(primary.spec.position))
        try:
            check_channels([ChannelRecord(c.spec.role, c.spec.position, c.record.samples, c.record.sampling_rate,
                                          c.record.quantity) for c in channels],
                           strut_below_clamp=float(strut_below_clamp(meta.gear, meta.strut_outer_length)),
                           track=float(meta.gear.params["D"]))
        except ChannelError as exc:
            raise InvalidMetadataError(f"{p.name}: {exc}", code="channels", field=exc.field) from None
    report_progress(progress, "validate", 0.4)
    for i, c in enumerate(channels):
        if meta_in.quantity is not None and meta_in.quantity != c.record.quantity:
            raise InvalidMetadataError(f"{p.name}: quantity {meta_in.quantity!r} expected, the record holds "
                                       f"{c.record.quantity} [{c.record.unit}]", code="quantity", field="quantity")
        try:
            check_samples(c.record.samples, c.record.sampling_rate)
        except IngestError as exc:
            if len(channels) == 1:
                raise
            raise channel_error(exc, i, c.spec) from None
    identity = {
        "gear_sha256": meta.gear.sha256, "strut_outer_length": meta.strut_outer_length, "speed": meta.speed,
        "load": meta.load, "p_L": meta.p_L, "p_R": meta.p_R, "z_m": meta.z_m, "record_number": record.number,
        "sampling_rate": float(record.sampling_rate), "quantity": record.quantity, "unit": record.unit,
    }
    if specs is not None:
        identity["channels"] = [c.spec.identity() | {"unit": c.record.unit} for c in channels]
    for name in ("rim_radius", "mains_frequency"):
        if getattr(meta_in, name) is not None:
            identity[name] = getattr(meta, name)
    flags = {f for c in channels for f in ingest_flags(c.record.samples, c.record.sampling_rate)}
    if any(c.record.details.get("read_leniently") for c in channels):
        flags.add("read_leniently")  # a record's header disagreed with its data (details["read_leniently"])
    return PreparedRun(path=p, filename=Path(filename or p.name).name, size=size, sha256=sha, record=record,
                       meta=meta, identity=identity, metadata_sha256=metadata_hash(identity),
                       flags=tuple(sorted(flags)), channels=channels, channel_rule=rule)


def _geometry_specs(path: Path, z_m: float, infos: list[RecordInfo]) -> tuple[ChannelSpec, ...] | None:
    """The geometry mapping of a multi-record UFF file's response time records (None: one record, or no usable
    geometry).

    Raises
    ------
    InvalidMetadataError
        ``code="geometry_frame"``, ``field="channels"``: the geometry is in a scanning head's 2-D frame.
    """
    if len(infos) < 2:
        return None
    geometry = read_geometry_info(path)
    if geometry.head_frame:
        raise head_frame_error(geometry, infos, path.name)
    responses = [i for i in infos if i.kind == "response"]
    if not responses:
        return None
    specs = geometry_mapping([i.node for i in responses], geometry.points, z_m, [i.number for i in responses])
    return check_specs(specs) if specs else None


def _read_reference(path: Path, infos: list[RecordInfo] | None, record: int, field: str) -> Record | None:
    """The reference time record at ``record``'s scan point (None when the file has none there)."""
    number = reference_record_number(infos, record) if infos else None
    if number is None:
        return None
    try:
        return read_uff(path, record=number, reference=True)
    except IngestError as exc:
        raise type(exc)(f"the reference record {number} (at record {record}'s point): {exc}", code=exc.code,
                        field=field) from None


def _read_channels(path: Path, specs: tuple[ChannelSpec, ...], fs: float | None, unit: str | None,
                   infos: list[RecordInfo] | None = None) -> tuple[ChannelRead, ...]:
    out = []
    for i, spec in enumerate(specs):
        try:
            rec = read_record(path, record=spec.record, fs=fs, unit=unit)
        except IngestError as exc:
            raise channel_error(exc, i, spec) from None
        reference = _read_reference(path, infos, rec.number, f"channels[{i}].reference")
        out.append(ChannelRead(spec, rec, reference))
    return tuple(out)


def _lateral_z_m(meta: ResolvedMetadata, position: float) -> ResolvedMetadata:
    """The run's z_m is its lateral channel's position; a stated z_m must agree with it."""
    if "z_m" not in meta.defaults and not np.isclose(meta.z_m, position, rtol=1e-9, atol=0.0):
        raise InvalidMetadataError(f"z_m = {meta.z_m:g} m given, but the lateral channel is at {position:g} m: the "
                                   "run's z_m is its lateral channel's position (give one of them)",
                                   code="z_m", field="z_m")
    return replace(meta, z_m=position, defaults=tuple(d for d in meta.defaults if d != "z_m"))


def compute_features(prepared: PreparedRun) -> features.Features:
    """Features of the prepared record on velocity (``calibration.features.measure_features``).

    Raises
    ------
    InvalidContentError
        The analysis refused the record (``code`` from :class:`calibration.features.SpectrumError`).
    """
    rec = prepared.record
    try:
        return features.measure_features(rec.si(), rec.sampling_rate, rec.quantity)
    except features.SpectrumError as exc:
        code = {"sampling_rate": "fs_below_band"}.get(exc.code, exc.code)
        raise InvalidContentError(f"{prepared.filename}: {exc}", code=code) from None


def bench_lines(meta: ResolvedMetadata) -> BenchLines:
    """Where a run's deterministic lines are looked for: its stated speed [m/s], the gear's tyre radius R [m],
    and the bench's rim radius [m] and mains frequency [Hz] as the metadata resolved them (run, else the
    gear's ``[bench]``, else the setting)."""
    return BenchLines(speed=float(meta.speed), wheel_radius=float(meta.gear.params["R"]),
                      rim_radius=meta.rim_radius, mains_frequency=meta.mains_frequency)


def compute_channel_features(prepared: PreparedRun) -> list[ChannelFeatures]:
    """Features of every channel (``calibration.features.measure_channels``: drop-outs, drift and lines out
    of each record, then main features on lateral and torsion, bending on lateral, BENCH.md 5, 9.3 and 11),
    in the order of ``prepared.channels``.

    Raises
    ------
    InvalidContentError
        The analysis refused a channel (``code`` from :class:`calibration.features.SpectrumError`).
    InvalidMetadataError
        The channels disagree, or a tacho record has no pulses (``field`` naming the channel).
    """
    recs = [ChannelRecord(c.spec.role, c.spec.position, c.record.si(), c.record.sampling_rate, c.record.quantity,
                          c.spec.record, None if getattr(c, "reference", None) is None else c.reference.si())
            for c in prepared.channels]
    try:
        return measure_channels(recs, bench=bench_lines(prepared.meta))
    except features.SpectrumError as exc:
        code = {"sampling_rate": "fs_below_band"}.get(exc.code, exc.code)
        raise InvalidContentError(f"{prepared.filename}: {exc}", code=code) from None
    except ChannelError as exc:
        code = "tacho" if exc.field.endswith(".reference") else "channels"
        raise InvalidMetadataError(f"{prepared.filename}: {exc}", code=code, field=exc.field) from None

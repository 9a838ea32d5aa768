"""Preparation of a bench record, touching no database: size limit, metadata, sha256 of the bytes, reader,
sample checks, then the run's identity and (separately, as it is the slow step) its features.

A run's identity is the sha256 of the file's bytes plus the sha256 of the canonical JSON of
:data:`IDENTITY_FIELDS` (:func:`metadata_hash`); :mod:`service.ingest.persistence` stores it.
"""

from __future__ import annotations

import hashlib
import json
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from calibration import spectrum
from calibration.gear import Gear
from service.ingest.errors import InvalidContentError, InvalidMetadataError
from service.ingest.readers import read_record
from service.ingest.record import Record
from service.ingest.validate import (
    ResolvedMetadata,
    RunMetadata,
    check_envelope,
    check_file_size,
    check_samples,
    ingest_flags,
    validate_metadata,
)
from service.settings import Settings, get_settings

#: Fields whose values make a run's identity (with the file's sha256). Descriptive fields -- start time,
#: operator, notes, label, file name -- are not among them: re-ingesting with other notes returns the
#: existing run unchanged (rows are never edited in place).
IDENTITY_FIELDS = ("gear_sha256", "strut_outer_length", "speed", "load", "p_L", "p_R", "z_m", "record_number",
                   "sampling_rate", "quantity", "unit")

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
    return hashlib.sha256(canonical_json({k: identity[k] for k in IDENTITY_FIELDS}).encode()).hexdigest()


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
        The run's condition (see :class:`~service.ingest.validate.RunMetadata`).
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
    meta = validate_metadata(meta_in, gear=gear)
    check_envelope(meta_in, meta)
    sha = file_sha256(p, (lambda f: report_progress(progress, "hash", 0.1 * f)) if progress else None)
    report_progress(progress, "read", 0.1)
    record = read_record(p, record=meta_in.record, node=meta_in.node, direction=meta_in.direction,
                         fs=meta_in.sampling_rate, unit=meta_in.unit)
    report_progress(progress, "validate", 0.4)
    if meta_in.quantity is not None and meta_in.quantity != record.quantity:
        raise InvalidMetadataError(f"{p.name}: quantity {meta_in.quantity!r} expected, the record holds "
                                   f"{record.quantity} [{record.unit}]", code="quantity", field="quantity")
    check_samples(record.samples, record.sampling_rate)
    identity = {
        "gear_sha256": meta.gear.sha256, "strut_outer_length": meta.strut_outer_length, "speed": meta.speed,
        "load": meta.load, "p_L": meta.p_L, "p_R": meta.p_R, "z_m": meta.z_m, "record_number": record.number,
        "sampling_rate": float(record.sampling_rate), "quantity": record.quantity, "unit": record.unit,
    }
    return PreparedRun(path=p, filename=Path(filename or p.name).name, size=size, sha256=sha, record=record,
                       meta=meta, identity=identity, metadata_sha256=metadata_hash(identity),
                       flags=tuple(ingest_flags(record.samples, record.sampling_rate)))


def compute_features(prepared: PreparedRun) -> spectrum.Features:
    """Features of the prepared record on velocity (``calibration.spectrum.measure_features``).

    Raises
    ------
    InvalidContentError
        The analysis refused the record (``code`` from :class:`calibration.spectrum.SpectrumError`).
    """
    rec = prepared.record
    try:
        return spectrum.measure_features(rec.si(), rec.sampling_rate, rec.quantity)
    except spectrum.SpectrumError as exc:
        code = {"sampling_rate": "fs_below_band"}.get(exc.code, exc.code)
        raise InvalidContentError(f"{prepared.filename}: {exc}", code=code) from None

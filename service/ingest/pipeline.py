"""Ingestion of a bench record: parse, validate, compute features, store -- atomic and idempotent.

    >>> from service.db import make_engine
    >>> from service.ingest import ingest, RunMetadata
    >>> engine = make_engine()                                        # doctest: +SKIP
    >>> meta = RunMetadata(gear="bench-uav", strut_outer_length=0.17, speed=5.0)
    >>> result = ingest(engine, "H1-V05.uff", meta)                   # doctest: +SKIP
    >>> result.run_id, result.created                                 # doctest: +SKIP
    (1, True)

Order of work: size limit, metadata, sha256 of the bytes, reader, sample checks; then -- unless the run
already exists -- the features (``calibration.spectrum.measure_features``, on velocity); last one write
transaction inserts the gear (if new), the run, its raw samples and its features. Nothing is written
before every check has passed, and any failure inside the transaction rolls all of it back.

Idempotency: a run's identity is the sha256 of the file's bytes plus the sha256 of the canonical JSON of
:data:`IDENTITY_FIELDS`; the pair is a unique constraint of ``runs``. Concurrent uploads of the same run
both compute, one insert wins, and the other gets an IntegrityError, rolls back and returns the winner
(``created=False``). On SQLite the write transaction begins ``IMMEDIATE`` (see :mod:`service.db`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import Engine, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session, selectinload

from calibration import spectrum
from calibration.gear import Gear
from service import tables
from service.db import writer
from service.ingest.errors import IngestError, InvalidContentError, InvalidMetadataError
from service.ingest.readers import Record, read_record
from service.ingest.validate import (
    ResolvedMetadata,
    RunMetadata,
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
class IngestResult:
    """Outcome of :func:`ingest`.

    Attributes
    ----------
    run_id : int
        The run's id.
    created : bool
        True when this call stored the run; False when the same bytes and metadata were stored before.
    summary : dict
        :func:`run_summary` of the run (condition, record facts, features, flags).
    """

    run_id: int
    created: bool
    summary: dict[str, Any] = field(default_factory=dict)

    @property
    def existing(self) -> bool:
        """True when the run was already stored."""
        return not self.created

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        return {"run_id": self.run_id, "created": self.created, **self.summary}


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


# --------------------------------------------------------------------------------------------- helpers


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


def _coerce_metadata(metadata: RunMetadata | Mapping[str, Any]) -> RunMetadata:
    if isinstance(metadata, RunMetadata):
        return metadata
    if isinstance(metadata, Mapping):
        return RunMetadata.from_mapping(metadata)
    raise TypeError(f"metadata must be RunMetadata or a mapping, not {type(metadata).__name__}")


def _stage(progress: ProgressCallback | None, stage: str, fraction: float) -> None:
    if progress is not None:
        progress(stage, min(max(fraction, 0.0), 1.0))


def _finite_or_none(x: float) -> float | None:
    return float(x) if x is not None and math.isfinite(x) else None


# --------------------------------------------------------------------------------------------- prepare


def prepare(path: str | Path, metadata: RunMetadata | Mapping[str, Any], *, settings: Settings | None = None,
            filename: str | None = None, progress: ProgressCallback | None = None) -> PreparedRun:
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

    Raises
    ------
    IngestError
        Any failed check (see :mod:`service.ingest.validate`).
    """
    settings = settings or get_settings()
    p = Path(path)
    meta_in = _coerce_metadata(metadata)
    _stage(progress, "hash", 0.0)
    size = check_file_size(p, settings.max_upload_bytes)
    meta = validate_metadata(meta_in)
    sha = file_sha256(p, (lambda f: _stage(progress, "hash", 0.1 * f)) if progress else None)
    _stage(progress, "read", 0.1)
    record = read_record(p, record=meta_in.record, node=meta_in.node, direction=meta_in.direction,
                         fs=meta_in.sampling_rate, unit=meta_in.unit)
    _stage(progress, "validate", 0.4)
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


# --------------------------------------------------------------------------------------------- storage


def find_run(session: Session, source_sha256: str, metadata_sha256: str) -> tables.Run | None:
    """The run with this identity, or None."""
    return session.scalars(select(tables.Run).where(tables.Run.source_sha256 == source_sha256,
                                                    tables.Run.metadata_sha256 == metadata_sha256)).one_or_none()


def get_or_create_gear(session: Session, gear: Gear) -> tables.Gear:
    """The gears row of ``gear``'s exact file content, inserted if new (safe under concurrency)."""
    row = session.scalars(select(tables.Gear).where(tables.Gear.sha256 == gear.sha256)).one_or_none()
    if row is not None:
        return row
    try:
        with session.begin_nested():
            row = tables.Gear(name=gear.name, content=gear.text, sha256=gear.sha256)
            session.add(row)
    except IntegrityError:
        row = session.scalars(select(tables.Gear).where(tables.Gear.sha256 == gear.sha256)).one()
    return row


def _insert_run(session: Session, prepared: PreparedRun, gear_row: tables.Gear) -> tables.Run:
    rec, meta = prepared.record, prepared.meta
    metadata_json = {
        "identity": prepared.identity,
        "defaults": list(meta.defaults),
        "gear": {"name": meta.gear.name, "sha256": meta.gear.sha256},
        "record": {"format": rec.format, "number": rec.number, "n_records": rec.n_records, "node": rec.node,
                   "direction": rec.direction, "time_offset": rec.time_offset, "dtype": rec.dtype,
                   **{k: v for k, v in rec.details.items()}},
        "ingest_flags": list(prepared.flags),
    }
    run = tables.Run(
        gear_id=gear_row.id, label=meta.label, strut_outer_length=meta.strut_outer_length, speed=meta.speed,
        load=meta.load, p_L=meta.p_L, p_R=meta.p_R, z_m=meta.z_m, quantity=rec.quantity, unit=rec.unit,
        si_scale=rec.si_scale, sampling_rate=float(rec.sampling_rate), n_samples=rec.n_samples,
        duration=rec.duration, start_time=meta.start_time or rec.start_time, operator=meta.operator,
        notes=meta.notes, source_filename=prepared.filename, source_format=rec.format,
        source_sha256=prepared.sha256, source_size=prepared.size, record_number=rec.number,
        record_node=rec.node, record_direction=rec.direction, metadata_sha256=prepared.metadata_sha256,
        metadata_json=json.loads(canonical_json(metadata_json)),
    )
    session.add(run)
    session.flush()  # the unique constraint fires here for a concurrent duplicate
    return run


def _insert_samples(session: Session, run: tables.Run, record: Record) -> tables.RawSamples:
    data = np.ascontiguousarray(record.samples)
    dtype = data.dtype.newbyteorder("<") if data.dtype.byteorder not in ("<", "|") else data.dtype
    if dtype != data.dtype:
        data = data.astype(dtype)
    raw = data.tobytes()
    row = tables.RawSamples(run_id=run.id, dtype=data.dtype.str, byte_order="little", n_samples=int(data.size),
                            sha256=hashlib.sha256(raw).hexdigest(), data=raw)
    session.add(row)
    return row


def _insert_features(session: Session, run: tables.Run, feats: spectrum.Features,
                     extra_flags: tuple[str, ...]) -> tables.Features:
    params = json.loads(canonical_json(spectrum.ANALYSIS_PARAMS))
    flags = list(feats.flags) + [f for f in extra_flags if f not in feats.flags]
    row = tables.Features(
        run_id=run.id, algorithm_version=feats.algorithm_version, params=params, params_sha256=params_hash(params),
        frequency_hz=float(feats.frequency_hz), frequency_std=_finite_or_none(feats.frequency_std),
        amplitude=float(feats.amplitude), amplitude_std=_finite_or_none(feats.amplitude_std),
        zeta=_finite_or_none(feats.zeta), zeta_std=_finite_or_none(feats.zeta_std), resolved=bool(feats.resolved),
        flags=flags, n_segments=int(feats.n_segments), psd_n=int(feats.psd.size),
        psd_freq=np.ascontiguousarray(feats.psd_freq, dtype="<f8").tobytes(),
        psd=np.ascontiguousarray(feats.psd, dtype="<f8").tobytes(),
    )
    session.add(row)
    return row


def _store(session: Session, prepared: PreparedRun, feats: spectrum.Features) -> tables.Run:
    gear_row = get_or_create_gear(session, prepared.meta.gear)
    run = _insert_run(session, prepared, gear_row)
    _insert_samples(session, run, prepared.record)
    _insert_features(session, run, feats, prepared.flags)
    session.flush()
    return run


@contextmanager
def _transaction(session: Session) -> Iterator[None]:
    """A transaction of its own, or a SAVEPOINT inside the caller's open transaction."""
    if session.in_transaction():
        with session.begin_nested():
            yield
    else:
        with session.begin():
            yield


def _lookup(session: Session, prepared: PreparedRun) -> tables.Run | None:
    if session.in_transaction():
        return find_run(session, prepared.sha256, prepared.metadata_sha256)
    with session.begin():
        return find_run(session, prepared.sha256, prepared.metadata_sha256)


def _summary_in(session: Session, run_id: int) -> dict[str, Any]:
    if session.in_transaction():
        return run_summary(load_run(session, run_id))
    with session.begin():
        return run_summary(load_run(session, run_id))


def ingest(target: Engine | Session, path: str | Path, metadata: RunMetadata | Mapping[str, Any], *,
           settings: Settings | None = None, filename: str | None = None,
           progress: ProgressCallback | None = None) -> IngestResult:
    """Ingest one record: validate, compute features, store the run, samples and features in one transaction.

    Parameters
    ----------
    target : Engine or Session
        An engine (a session and its transaction are made here and committed), or a session: without an
        open transaction one is begun and committed; inside the caller's transaction a SAVEPOINT is used and
        the commit is left to the caller. For concurrent writers on SQLite, bind such a session to
        :func:`service.db.writer` (``BEGIN IMMEDIATE``); an engine given here is wrapped so already.
    path : str or Path
        The record file.
    metadata : RunMetadata or mapping
        The run's condition and record selection.
    settings : Settings, optional
        Size limit; default from the environment.
    filename : str, optional
        The name to store (an upload's original file name).
    progress : callable, optional
        ``progress(stage, fraction)``, see :data:`ProgressCallback`.

    Returns
    -------
    IngestResult
        ``created=False`` with the stored run when the same bytes and metadata were ingested before.

    Raises
    ------
    IngestError
        Refused file or metadata; the database is unchanged.
    """
    prepared = prepare(path, metadata, settings=settings, filename=filename, progress=progress)
    if isinstance(target, Session):
        return _ingest_session(target, prepared, progress)
    with Session(writer(target), expire_on_commit=False) as session:
        return _ingest_session(session, prepared, progress)


def _ingest_session(session: Session, prepared: PreparedRun, progress: ProgressCallback | None) -> IngestResult:
    existing = _lookup(session, prepared)
    if existing is not None:
        _stage(progress, "done", 1.0)
        return IngestResult(existing.id, False, _summary_in(session, existing.id))
    _stage(progress, "features", 0.5)
    feats = compute_features(prepared)
    _stage(progress, "store", 0.85)
    try:
        with _transaction(session):
            # Re-check inside the write transaction (another upload may have finished meanwhile).
            again = find_run(session, prepared.sha256, prepared.metadata_sha256)
            if again is not None:
                run_id, created = again.id, False
            else:
                run_id, created = _store(session, prepared, feats).id, True
    except IntegrityError:
        # A concurrent ingestion of the same run won the unique constraint; ours was rolled back.
        winner = _lookup(session, prepared)
        if winner is None:
            raise
        run_id, created = winner.id, False
    _stage(progress, "done", 1.0)
    return IngestResult(run_id, created, _summary_in(session, run_id))


# --------------------------------------------------------------------------------------------- reading


def load_run(session: Session, run_id: int) -> tables.Run:
    """A run with its gear and features loaded (not its samples)."""
    run = session.scalars(select(tables.Run).where(tables.Run.id == run_id)
                          .options(selectinload(tables.Run.features), selectinload(tables.Run.gear))).one_or_none()
    if run is None:
        raise LookupError(f"run {run_id} not found")
    return run


def load_samples(session: Session, run_id: int) -> tuple[np.ndarray, tables.Run]:
    """(samples as stored [the run's unit], run); the samples' sha256 is checked."""
    run = load_run(session, run_id)
    raw = session.get(tables.RawSamples, run_id)
    if raw is None:
        raise LookupError(f"run {run_id} has no raw samples")
    if hashlib.sha256(raw.data).hexdigest() != raw.sha256:
        raise ValueError(f"raw samples of run {run_id} fail their sha256 check")
    return raw.array(), run


def current_features(run: tables.Run) -> tables.Features | None:
    """The run's features of the current algorithm version, else its newest features row."""
    rows = list(run.features)
    for row in reversed(rows):
        if row.algorithm_version == spectrum.ALGORITHM_VERSION:
            return row
    return rows[-1] if rows else None


def run_summary(run: tables.Run) -> dict[str, Any]:
    """JSON-serialisable description of a run: condition, record, features, flags."""
    feats = current_features(run)
    return {
        "run_id": run.id, "label": run.label, "gear": run.gear.name if run.gear else None,
        "strut_outer_length": run.strut_outer_length, "speed": run.speed, "load": run.load, "p_L": run.p_L,
        "p_R": run.p_R, "z_m": run.z_m, "quantity": run.quantity, "unit": run.unit, "si_scale": run.si_scale,
        "sampling_rate": run.sampling_rate, "n_samples": run.n_samples, "duration": run.duration,
        "start_time": run.start_time.isoformat() if run.start_time else None, "operator": run.operator,
        "notes": run.notes, "source_filename": run.source_filename, "source_format": run.source_format,
        "source_sha256": run.source_sha256, "record_number": run.record_number,
        "defaults": list((run.metadata_json or {}).get("defaults", [])),
        "features": feats.summary() if feats is not None else None,
        "flags": list(feats.flags) if feats is not None else [],
    }


def list_runs(session: Session) -> list[dict[str, Any]]:
    """Summaries of every run, by id."""
    runs = session.scalars(select(tables.Run).order_by(tables.Run.id)
                           .options(selectinload(tables.Run.features), selectinload(tables.Run.gear))).all()
    return [run_summary(r) for r in runs]


# --------------------------------------------------------------------------------------------- manifest


@dataclass(frozen=True)
class ManifestOutcome:
    """One manifest entry's result: ``result`` or ``error``."""

    label: str
    file: str
    result: IngestResult | None = None
    error: IngestError | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-serialisable form."""
        out: dict[str, Any] = {"label": self.label, "file": self.file}
        if self.result is not None:
            out.update(self.result.to_dict())
        if self.error is not None:
            out["error"] = self.error.to_dict()
        return out


MANIFEST_NAME = "manifest.json"
_MANIFEST_RUN_KEYS = {"strut_outer_length", "speed", "load", "p_L", "p_R", "z_m", "node", "direction", "unit",
                      "quantity"}


def read_manifest(directory: str | Path) -> dict[str, Any]:
    """The parsed ``manifest.json`` of a bench-data directory.

    Raises
    ------
    InvalidContentError
        Missing or malformed manifest (``code="manifest"``).
    """
    path = Path(directory) / MANIFEST_NAME
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InvalidContentError(f"{path}: no manifest.json in {directory}", code="manifest") from None
    except json.JSONDecodeError as exc:
        raise InvalidContentError(f"{path}: not valid JSON: {exc}", code="manifest") from None
    if not isinstance(data, dict) or not isinstance(data.get("runs"), list) or "gear" not in data:
        raise InvalidContentError(f"{path}: expected an object with 'gear' and a list 'runs'", code="manifest")
    return data


def manifest_entries(directory: str | Path) -> list[tuple[Path, RunMetadata, str | None, dict[str, Any]]]:
    """(file, metadata, expected sha256 or None, raw entry) of every run of a manifest."""
    root = Path(directory)
    manifest = read_manifest(root)
    out = []
    for i, entry in enumerate(manifest["runs"]):
        if not isinstance(entry, dict) or "file" not in entry:
            raise InvalidContentError(f"{root / MANIFEST_NAME}: run {i + 1} has no 'file'", code="manifest")
        label = str(entry.get("id") or Path(entry["file"]).stem)
        notes = None
        if manifest.get("synthetic"):
            seed = entry.get("seed")
            notes = (f"synthetic bench run {label} from {root.name}/{MANIFEST_NAME}"
                     + (f" (seed {seed})" if seed is not None else ""))
        fields = {k: entry[k] for k in _MANIFEST_RUN_KEYS if entry.get(k) is not None}
        meta = RunMetadata(gear=str(manifest["gear"]), sampling_rate=entry.get("fs"), label=label, notes=notes,
                           operator=entry.get("operator"), **fields)
        out.append((root / entry["file"], meta, entry.get("sha256"), entry))
    return out


def ingest_manifest(target: Engine | Session, directory: str | Path, *, settings: Settings | None = None,
                    progress: Callable[[str, int, int, str, float], None] | None = None,
                    stop_on_error: bool = False) -> list[ManifestOutcome]:
    """Ingest every run of ``directory/manifest.json`` (one transaction per run).

    Each entry's file is checked against its ``sha256``, its ``quantity`` against the record's, and its
    ``fs`` is passed as the sampling rate (more precise than a UFF header). A failing entry is reported
    in its outcome and the others proceed (unless ``stop_on_error``).

    Parameters
    ----------
    progress : callable, optional
        ``progress(label, index, total, stage, fraction)`` with a 0-based index.
    """
    entries = manifest_entries(directory)
    outcomes: list[ManifestOutcome] = []
    for i, (path, meta, sha, _entry) in enumerate(entries):
        label = meta.label or path.name
        cb = (lambda stage, frac, _l=label, _i=i: progress(_l, _i, len(entries), stage, frac)) if progress else None
        try:
            if not path.is_file():
                raise InvalidContentError(f"{path}: listed in the manifest but missing", code="missing_file")
            if sha and file_sha256(path) != str(sha).lower():
                raise InvalidContentError(f"{path.name}: sha256 differs from the manifest's: the file changed",
                                          code="checksum")
            result = ingest(target, path, meta, settings=settings, progress=cb)
            outcomes.append(ManifestOutcome(label, str(path), result=result))
        except IngestError as exc:
            if stop_on_error:
                raise
            outcomes.append(ManifestOutcome(label, str(path), error=exc))
    return outcomes

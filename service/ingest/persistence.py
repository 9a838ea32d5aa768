"""Persistence of a prepared run: one write transaction inserts the gear (if new), the run, its raw samples
and its features -- atomic and idempotent.

    >>> from service.db import make_engine
    >>> from service.ingest import ingest, RunMetadata
    >>> engine = make_engine()                                        # doctest: +SKIP
    >>> meta = RunMetadata(gear="bench-uav", strut_outer_length=0.17, speed=5.0)
    >>> result = ingest(engine, "H1-V05.uff", meta)                   # doctest: +SKIP
    >>> result.run_id, result.created                                 # doctest: +SKIP
    (1, True)

Order of work: :func:`~service.ingest.preparation.prepare` (every check); then -- unless the run already
exists -- the features (``calibration.features.measure_features``, on velocity); last the write transaction.
Nothing is written before every check has passed, and any failure inside the transaction rolls all of it back.

Idempotency: the pair (sha256 of the bytes, sha256 of the identity fields,
:data:`~service.ingest.preparation.IDENTITY_FIELDS`) is a unique constraint of ``runs``. Concurrent uploads
of the same run both compute, one insert wins, and the other gets an IntegrityError, rolls back and returns
the winner (``created=False``). On SQLite the write transaction begins ``IMMEDIATE`` (see :mod:`service.db`).
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Iterator, Mapping
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
from sqlalchemy import Engine, select
from sqlalchemy.exc import IntegrityError
from sqlalchemy.orm import Session

from calibration import features
from calibration.features import FEATURE_SLOTS, ChannelFeatures, feature_correlation
from calibration.gear import Gear
from service import tables
from service.common import finite_or_none
from service.db import writer
from service.ingest.errors import InvalidMetadataError
from service.ingest.metadata import RunMetadata
from service.ingest.preparation import (
    PreparedRun,
    ProgressCallback,
    canonical_json,
    coerce_metadata,
    compute_channel_features,
    params_hash,
    prepare,
    report_progress,
)
from service.ingest.queries import load_run, run_summary
from service.ingest.record import Record
from service.settings import Settings

T = TypeVar("T")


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


def find_run(session: Session, source_sha256: str, metadata_sha256: str) -> tables.Run | None:
    """The run with this identity, or None."""
    return session.scalars(select(tables.Run).where(tables.Run.source_sha256 == source_sha256,
                                                    tables.Run.metadata_sha256 == metadata_sha256)).one_or_none()


def get_or_create_gear(session: Session, gear: Gear) -> tables.Gear:
    """The registry row of ``gear``'s exact file content (:func:`service.gears.register`): the existing version
    when the content is registered, else the next version of its name (a gear file given by path on the
    command line; source ``bundled`` for an unregistered bundled file, else ``ingest``). Safe under
    concurrency."""
    from calibration.gear import GEAR_DIR
    from service import gears

    row = session.scalars(select(tables.Gear).where(tables.Gear.sha256 == gear.sha256)).one_or_none()
    if row is not None:
        return row
    bundled = GEAR_DIR / f"{gear.name}.toml"
    source = "bundled" if bundled.is_file() and bundled.read_text(encoding="utf-8") == gear.text else "ingest"
    try:
        row, _created = gears.register(session, gear.text or "", source=source, name=gear.name,
                                       max_bytes=math.inf)  # type: ignore[arg-type]
    except gears.GearRegistryError as exc:
        raise InvalidMetadataError(f"gear {gear.name!r}: {exc}", code="unknown_gear", field="gear") from None
    return row


def registry_gear(target: Engine | Session, name: str) -> Gear | None:
    """The gear a run's ``gear`` names, through the registry (:func:`service.gears.find_version`: the latest version
    of a registered name); None when the name is not registered (then a bundled file of that name, or a
    path on the command line, is read by :func:`~service.ingest.metadata.validate_metadata` and registered
    with the run)."""
    from service import gears
    from service.db import session_scope

    if not gears.NAME.fullmatch(name):
        return None
    try:
        if isinstance(target, Session):
            opened = not target.in_transaction()
            try:
                return gears.load(gears.find_version(target, name))
            finally:
                if opened:  # leave a session without a transaction as it was (the ingestion commits its own)
                    target.rollback()
        with session_scope(target) as session:
            return gears.load(gears.find_version(session, name))
    except gears.GearNotFoundError:
        return None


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
        "bench": {"rim_radius": meta.rim_radius, "mains_frequency": meta.mains_frequency,
                  "sources": dict(meta.bench_sources)},
    }
    if "channels" in prepared.identity:
        metadata_json["channels"] = {"rule": prepared.channel_rule, "mapping": prepared.identity["channels"]}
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


def _sample_bytes(record: Record) -> tuple[np.ndarray, bytes]:
    """The samples as a little-endian contiguous array and its bytes (stored exactly as read)."""
    data = np.ascontiguousarray(record.samples)
    dtype = data.dtype.newbyteorder("<") if data.dtype.byteorder not in ("<", "|") else data.dtype
    if dtype != data.dtype:
        data = data.astype(dtype)
    return data, data.tobytes()


def _insert_samples(session: Session, run: tables.Run, record: Record) -> tables.RawSamples:
    data, raw = _sample_bytes(record)
    row = tables.RawSamples(run_id=run.id, dtype=data.dtype.str, byte_order="little", n_samples=int(data.size),
                            sha256=hashlib.sha256(raw).hexdigest(), data=raw)
    session.add(row)
    return row


def _insert_features(session: Session, run: tables.Run, feats: features.Features,
                     extra_flags: tuple[str, ...]) -> tables.Features:
    params = json.loads(canonical_json(features.ANALYSIS_PARAMS))
    flags = list(feats.flags) + [f for f in extra_flags if f not in feats.flags]
    row = tables.Features(
        run_id=run.id, algorithm_version=feats.algorithm_version, params=params, params_sha256=params_hash(params),
        frequency_hz=float(feats.frequency_hz), frequency_std=finite_or_none(feats.frequency_std),
        amplitude=float(feats.amplitude), amplitude_std=finite_or_none(feats.amplitude_std),
        zeta=finite_or_none(feats.zeta), zeta_std=finite_or_none(feats.zeta_std), resolved=bool(feats.resolved),
        flags=flags, n_segments=int(feats.n_segments), psd_n=int(feats.psd.size),
        psd_freq=np.ascontiguousarray(feats.psd_freq, dtype="<f8").tobytes(),
        psd=np.ascontiguousarray(feats.psd, dtype="<f8").tobytes(),
    )
    session.add(row)
    return row


def _main_dict(feats: features.Features, features_id: int | None = None) -> dict[str, Any]:
    out = {"algorithm_version": feats.algorithm_version, "frequency_hz": finite_or_none(feats.frequency_hz),
           "frequency_std": finite_or_none(feats.frequency_std), "amplitude": finite_or_none(feats.amplitude),
           "amplitude_std": finite_or_none(feats.amplitude_std), "zeta": finite_or_none(feats.zeta),
           "zeta_std": finite_or_none(feats.zeta_std), "resolved": bool(feats.resolved), "flags": list(feats.flags),
           "n_segments": int(feats.n_segments)}
    return out if features_id is None else {"features_id": features_id, **out}


def channel_features_json(cf: ChannelFeatures, features_id: int | None = None) -> dict[str, Any]:
    """The ``run_channels.features`` JSON of a channel's measured features (see :class:`service.tables.RunChannel`)."""
    main = None if cf.main is None else _main_dict(cf.main, features_id)
    bending = None if cf.bending is None else cf.bending.to_dict()
    conditioning = None if cf.conditioning is None else cf.conditioning.to_dict()
    flags = list(main["flags"] if main else [])
    flags += [f for f in (bending["flags"] if bending else []) if f not in flags]
    flags += [f for f in (conditioning["flags"] if conditioning else []) if f not in flags]
    return {"main": main, "bending": bending, "conditioning": conditioning, "flags": flags}


def _insert_channels(session: Session, run: tables.Run, prepared: PreparedRun, feats: list[ChannelFeatures],
                     primary_features: tables.Features) -> None:
    primary = prepared.primary_index
    for i, (ch, cf) in enumerate(zip(prepared.channels, feats, strict=True)):
        data, raw = _sample_bytes(ch.record)
        is_primary = i == primary
        session.add(tables.RunChannel(
            run_id=run.id, number=i + 1, role=ch.spec.role, position=ch.spec.position, primary=is_primary,
            record_number=ch.record.number, record_node=ch.record.node, record_direction=ch.record.direction,
            quantity=ch.record.quantity, unit=ch.record.unit, si_scale=ch.record.si_scale,
            n_samples=int(data.size), dtype=data.dtype.str, sha256=hashlib.sha256(raw).hexdigest(),
            data=None if is_primary else raw,
            features=json.loads(canonical_json(channel_features_json(cf, primary_features.id if is_primary
                                                                     else None)))))


def correlation_json(feats: list[ChannelFeatures]) -> dict[str, Any] | None:
    """The ``runs.feature_correlation`` JSON of a run's channels (:func:`calibration.features.feature_correlation`):
    slots ``"<channel number>:<feature>"`` and the matrix (null where unknown); None if no slot has one."""
    R = feature_correlation(feats)
    if not np.isfinite(R).any():
        return None
    slots = [f"{i + 1}:{slot}" for i in range(len(feats)) for slot in FEATURE_SLOTS]
    return {"slots": slots, "matrix": [[finite_or_none(v) for v in row] for row in R]}


def _store(session: Session, prepared: PreparedRun, feats: list[ChannelFeatures]) -> tables.Run:
    gear_row = get_or_create_gear(session, prepared.meta.gear)
    run = _insert_run(session, prepared, gear_row)
    run.feature_correlation = correlation_json(feats)
    _insert_samples(session, run, prepared.record)
    main = feats[prepared.primary_index].main
    assert main is not None  # the primary channel is lateral: it has main features
    row = _insert_features(session, run, main, prepared.flags)
    session.flush()
    _insert_channels(session, run, prepared, feats, row)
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


def _read(session: Session, query: Callable[[], T]) -> T:
    """``query()`` inside the caller's open transaction, else in a transaction of its own."""
    if session.in_transaction():
        return query()
    with session.begin():
        return query()


def _lookup(session: Session, prepared: PreparedRun) -> tables.Run | None:
    return _read(session, lambda: find_run(session, prepared.sha256, prepared.metadata_sha256))


def _summary_in(session: Session, run_id: int) -> dict[str, Any]:
    return _read(session, lambda: run_summary(load_run(session, run_id)))


def ingest(target: Engine | Session, path: str | Path, metadata: RunMetadata | Mapping[str, Any], *,
           settings: Settings | None = None, filename: str | None = None,
           progress: ProgressCallback | None = None) -> IngestResult:
    """Ingest one run: validate, compute every channel's features, store the run, its channels, samples and
    features in one transaction (a multi-channel file is one run, :mod:`service.ingest.channels`).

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
    meta_in = coerce_metadata(metadata)
    prepared = prepare(path, meta_in, settings=settings, filename=filename, progress=progress,
                       gear=registry_gear(target, meta_in.gear))
    if isinstance(target, Session):
        return _ingest_session(target, prepared, progress)
    with Session(writer(target), expire_on_commit=False) as session:
        return _ingest_session(session, prepared, progress)


def compute_features(prepared: PreparedRun) -> list[ChannelFeatures]:
    """Features of every channel of a prepared run, the slow step before the write transaction
    (:func:`~service.ingest.preparation.compute_channel_features`)."""
    return compute_channel_features(prepared)


def _ingest_session(session: Session, prepared: PreparedRun, progress: ProgressCallback | None) -> IngestResult:
    existing = _lookup(session, prepared)
    if existing is not None:
        report_progress(progress, "done", 1.0)
        return IngestResult(existing.id, False, _summary_in(session, existing.id))
    report_progress(progress, "features", 0.5)
    feats = compute_features(prepared)
    report_progress(progress, "store", 0.85)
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
    report_progress(progress, "done", 1.0)
    return IngestResult(run_id, created, _summary_in(session, run_id))

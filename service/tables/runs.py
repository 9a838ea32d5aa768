"""Tables of the measured data: gears (``gears``), runs (``runs``), their raw samples (``raw_samples``),
channels (``run_channels``) and spectral features (``features``).

A gear file is stored verbatim and versioned; a run, its samples, channels and features are written once, in
one transaction (:mod:`service.ingest.persistence`), and never edited.
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import numpy as np
from sqlalchemy import (
    BigInteger,
    Boolean,
    CheckConstraint,
    Double,
    ForeignKey,
    Index,
    Integer,
    LargeBinary,
    String,
    Text,
    UniqueConstraint,
    event,
)
from sqlalchemy.orm import Mapped, mapped_column, relationship

from service.common import UTCDateTime, finite_or_none, utcnow
from service.tables.base import Base, JSONType


class Gear(Base):
    """A gear parameter file, stored verbatim and immutably; addressed by ``(name, version)``.

    Its identity is the sha256 of the content: the same file again is the same row. New content under an
    existing name is the next version (1, 2, ... per name; :mod:`service.gears` registers them), so a run or
    a calibration always points at the exact file it used. Rows are never updated (an ORM update raises);
    a version that no run and no calibration uses may be deleted.
    """

    __tablename__ = "gears"
    __table_args__ = (
        UniqueConstraint("name", "version", name="uq_gears_name_version"),
        CheckConstraint("version >= 1", name="version_positive"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    #: Gear name (``[gear] name`` or file stem, e.g. ``bench-uav``); not unique across versions.
    name: Mapped[str] = mapped_column(String(200), index=True)
    #: Version of the name: 1, 2, ... in order of registration (default: one above the name's highest).
    version: Mapped[int] = mapped_column(Integer, default=lambda ctx: _next_gear_version(ctx))
    #: The TOML file's exact text.
    content: Mapped[str] = mapped_column(Text)
    #: sha256 of the UTF-8 content [hex]; unique.
    sha256: Mapped[str] = mapped_column(String(64), unique=True)
    #: Who registered it: ``bundled``, ``cli``, ``api:key <id>``, ``ingest`` (None: before versions existed).
    source: Mapped[str | None] = mapped_column(String(200))
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    runs: Mapped[list[Run]] = relationship(back_populates="gear")


def _next_gear_version(context: Any) -> int:
    """Column default of ``gears.version``: one above the highest stored version of the row's name."""
    from sqlalchemy import func, select

    name = context.get_current_parameters()["name"]
    table = Gear.__table__
    top = context.connection.execute(select(func.max(table.c.version)).where(table.c.name == name)).scalar()
    return int(top or 0) + 1


@event.listens_for(Gear, "before_update")
def _gear_rows_are_immutable(_mapper: Any, _connection: Any, target: Gear) -> None:
    raise ValueError(f"gear {target.name!r} version {target.version} is immutable: register new content as a "
                     "new version instead of editing it")


class Run(Base):
    """One bench record and its test condition.

    Identity: ``(source_sha256, metadata_sha256)`` is unique -- the same bytes with the same metadata are
    the same run, and the database refuses a second insert even from concurrent uploads. The metadata
    hash covers the fields that change what the record means (:data:`service.ingest.preparation.IDENTITY_FIELDS`:
    gear hash, strut length, speed, load, pressures, z_m, selected record, sampling rate, quantity, unit);
    descriptive fields (start time, operator, notes, label, file name) do not make a new run.
    """

    __tablename__ = "runs"
    __table_args__ = (
        UniqueConstraint("source_sha256", "metadata_sha256", name="uq_runs_source_metadata"),
        CheckConstraint("strut_outer_length > 0", name="strut_outer_length_positive"),
        CheckConstraint("speed > 0", name="speed_positive"),
        CheckConstraint("sampling_rate > 0", name="sampling_rate_positive"),
        CheckConstraint("z_m > 0", name="z_m_positive"),
        CheckConstraint("load > 0", name="load_positive"),
        CheckConstraint("p_l > 0 AND p_r > 0", name="pressures_positive"),
        CheckConstraint("si_scale > 0", name="si_scale_positive"),
        CheckConstraint("quantity IN ('velocity', 'displacement', 'acceleration')", name="quantity_known"),
        Index("ix_runs_condition", "gear_id", "strut_outer_length", "speed"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    gear_id: Mapped[int] = mapped_column(ForeignKey("gears.id", ondelete="RESTRICT"))
    #: Optional short label, e.g. the bundled dataset's ``H1-V05``.
    label: Mapped[str | None] = mapped_column(String(200))
    #: Strut outer-cylinder free length L1 [m].
    strut_outer_length: Mapped[float] = mapped_column(Double)
    #: Flywheel surface speed V [m/s].
    speed: Mapped[float] = mapped_column(Double)
    #: Total vertical load on both wheels F_z [N].
    load: Mapped[float] = mapped_column(Double)
    #: Left / right tyre pressure over rated pressure [-].
    p_L: Mapped[float] = mapped_column("p_l", Double)
    p_R: Mapped[float] = mapped_column("p_r", Double)
    #: Vibrometer spot distance below the clamp z_m [m].
    z_m: Mapped[float] = mapped_column(Double)
    #: ``velocity``, ``displacement`` or ``acceleration``.
    quantity: Mapped[str] = mapped_column(String(20))
    #: The unit label as the file (or the user) gave it, e.g. ``mm/s``, ``µm``, ``g``.
    unit: Mapped[str] = mapped_column(String(40))
    #: Factor from the stored samples to SI (m/s, m or m/s^2) [SI unit / file unit].
    si_scale: Mapped[float] = mapped_column(Double)
    #: Sampling rate fs [Hz] (the given value when it is more precise than the file header's).
    sampling_rate: Mapped[float] = mapped_column(Double)
    #: Number of samples [-] and record length n / fs [s].
    n_samples: Mapped[int] = mapped_column(Integer)
    duration: Mapped[float] = mapped_column(Double)
    #: Start of the record, timezone-aware (naive inputs are taken as UTC), if known.
    start_time: Mapped[datetime | None] = mapped_column(UTCDateTime())
    operator: Mapped[str | None] = mapped_column(String(200))
    notes: Mapped[str | None] = mapped_column(Text)
    #: File name as uploaded (no directories) and its format: ``uff58``, ``uff58b``, ``csv``, ``txt``.
    source_filename: Mapped[str] = mapped_column(String(500))
    source_format: Mapped[str] = mapped_column(String(20))
    #: sha256 of the file's bytes [hex] and its size [bytes].
    source_sha256: Mapped[str] = mapped_column(String(64), index=True)
    source_size: Mapped[int] = mapped_column(BigInteger)
    #: 1-based number of the selected record among the file's records (1 for CSV).
    record_number: Mapped[int] = mapped_column(Integer)
    #: UFF response node and direction of the selected record (None for CSV).
    record_node: Mapped[int | None] = mapped_column(Integer)
    record_direction: Mapped[int | None] = mapped_column(Integer)
    #: sha256 of the canonical JSON of the identity fields [hex] (see the class docstring).
    metadata_sha256: Mapped[str] = mapped_column(String(64))
    #: Everything resolved at ingestion: identity fields, which values were defaults, header details.
    metadata_json: Mapped[dict[str, Any]] = mapped_column("metadata", JSONType)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)
    #: Exclusion (:mod:`service.exclusions`): when, by whom (API key name or ``cli``) and why the run
    #: was excluded from new calibrations; all NULL while the run is included. The run itself, its features and
    #: the calibrations that used it are never changed. ``exclusion_log`` lists every exclude / include event.
    excluded_at: Mapped[datetime | None] = mapped_column(UTCDateTime())
    excluded_by: Mapped[str | None] = mapped_column(String(200))
    exclusion_reason: Mapped[str | None] = mapped_column(Text)
    exclusion_log: Mapped[list[dict[str, Any]] | None] = mapped_column(JSONType)
    #: Correlation of the run's features from their joint jackknife replicates (migration 0008,
    #: :func:`calibration.features.feature_correlation`): ``{"slots": ["1:frequency", ...], "matrix": [[...]]}``
    #: (channel number : feature slot; null where unknown). NULL for runs stored before it: independent.
    feature_correlation: Mapped[dict[str, Any] | None] = mapped_column(JSONType)

    gear: Mapped[Gear] = relationship(back_populates="runs")
    samples: Mapped[RawSamples] = relationship(back_populates="run", cascade="all, delete-orphan",
                                               passive_deletes=True)
    features: Mapped[list[Features]] = relationship(back_populates="run", cascade="all, delete-orphan",
                                                    passive_deletes=True, order_by="Features.id")
    channels: Mapped[list[RunChannel]] = relationship(back_populates="run", cascade="all, delete-orphan",
                                                      passive_deletes=True, order_by="RunChannel.number")


class RawSamples(Base):
    """The record's samples, lossless: one row per run, one binary column.

    ``data`` holds the ``n_samples`` values exactly as the file gave them, as a contiguous array of
    ``dtype`` (a numpy dtype string with its byte order: ``<f8`` little-endian float64, ``<f4`` for a
    single-precision 58b file); ``byte_order`` repeats it in words. Decode with :meth:`array`.

    Why one ``bytea``/``BLOB`` and not one row per sample: we measured a 180 s x 25 kHz float32
    record (4.5 M samples) inserting in ~0.1 s as one bytea against 1.4-5 s as 4.5 M rows; here
    ``benchmarks/bench_ingest.py`` inserts the same record as float64 (36 MB) in one row in 0.17-0.19 s on
    SQLite and ~0.5 s on PostgreSQL. Every consumer (features, the samples download, re-analysis) reads the
    whole record and none queries single samples, so rows would buy nothing but 10-50x the insert time and
    several times the storage (a row header, a run id and an index entry per 4- or 8-byte sample). The
    bytes are exactly the samples as read (no compression: float noise barely compresses, and a bytea is
    what the samples download streams back).
    """

    __tablename__ = "raw_samples"
    __table_args__ = (CheckConstraint("n_samples > 0", name="n_samples_positive"),)

    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), primary_key=True)
    #: numpy dtype string with explicit byte order, e.g. ``<f8``.
    dtype: Mapped[str] = mapped_column(String(10))
    #: ``little`` or ``big``.
    byte_order: Mapped[str] = mapped_column(String(10))
    #: Number of samples [-].
    n_samples: Mapped[int] = mapped_column(Integer)
    #: sha256 of ``data`` [hex], to check integrity on read.
    sha256: Mapped[str] = mapped_column(String(64))
    data: Mapped[bytes] = mapped_column(LargeBinary)

    run: Mapped[Run] = relationship(back_populates="samples")

    def array(self) -> np.ndarray:
        """The samples as a numpy array of :attr:`dtype` [the run's unit]."""
        out = np.frombuffer(self.data, dtype=np.dtype(self.dtype))
        if out.size != self.n_samples:
            raise ValueError(f"raw samples of run {self.run_id}: {out.size} values stored, {self.n_samples} expected")
        return out


class RunChannel(Base):
    """One channel of a run: a lateral spot (z_m phi' at ``position`` = z_m below the clamp), a
    torsion spot (r theta' at ``position`` = r from the steering axis) or ``other`` (stored, not fitted).

    Every run has at least one channel, and exactly one *primary* channel (``primary``): its first lateral
    channel. The run's own columns (``runs.z_m``, ``quantity``, ``unit``, ``si_scale``, ``record_*``) describe
    the primary channel, and its samples and main features stay where a single-channel run keeps them --
    ``raw_samples`` and ``features`` -- because calibrations (``calibration_runs.features_id``), the samples
    download and re-analysis refer to those rows by id. So for the primary channel ``data`` is NULL (the
    samples are ``run.samples``; ``sha256`` repeats their hash); every other channel holds its samples here,
    exactly as the file gave them (``dtype``, little-endian, in ``unit``; ``si_scale`` to SI).

    ``features`` (JSON) holds this channel's features as computed by :func:`calibration.features.measure_channels`
    (one definition): ``main`` (f_d, A_d, zeta_d with their std, BENCH.md 5; lateral and torsion channels),
    ``bending`` (f_b, A_b, zeta_b, BENCH.md 9.3; lateral only, ``available: false`` with the ``reason``
    when fs is too low), and ``flags`` (``bending_unavailable``, the main-feature flags, ...). Runs stored
    before channels existed were given one lateral channel by migration 0007 with ``bending`` not computed
    (``reason: "not computed (run stored before channels, migration 0007)"``).
    """

    __tablename__ = "run_channels"
    __table_args__ = (
        UniqueConstraint("run_id", "number", name="uq_run_channels_run_number"),
        CheckConstraint("role IN ('lateral', 'torsion', 'other')", name="role_known"),
        CheckConstraint("quantity IN ('velocity', 'displacement', 'acceleration')", name="quantity_known"),
        CheckConstraint("si_scale > 0", name="si_scale_positive"),
        CheckConstraint("n_samples > 0", name="n_samples_positive"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    #: 1-based channel number within the run (file order of the mapped records).
    number: Mapped[int] = mapped_column(Integer)
    #: ``lateral``, ``torsion`` or ``other``.
    role: Mapped[str] = mapped_column(String(20))
    #: z_m below the clamp (lateral) or r from the steering axis (torsion) [m]; may be NULL for ``other``.
    position: Mapped[float | None] = mapped_column(Double)
    #: True for the run's primary channel (samples in ``raw_samples``, main features in ``features``).
    primary: Mapped[bool] = mapped_column(Boolean)
    #: 1-based record number in the file (dataset 58 count, or value column of a CSV), UFF node and direction.
    record_number: Mapped[int] = mapped_column(Integer)
    record_node: Mapped[int | None] = mapped_column(Integer)
    record_direction: Mapped[int | None] = mapped_column(Integer)
    quantity: Mapped[str] = mapped_column(String(20))
    unit: Mapped[str] = mapped_column(String(40))
    #: Factor from the stored samples to SI [SI unit / file unit].
    si_scale: Mapped[float] = mapped_column(Double)
    n_samples: Mapped[int] = mapped_column(Integer)
    #: numpy dtype string of the samples, e.g. ``<f8``; sha256 of their bytes [hex].
    dtype: Mapped[str] = mapped_column(String(10))
    sha256: Mapped[str] = mapped_column(String(64))
    #: The samples (NULL for the primary channel: they are the run's ``raw_samples``).
    data: Mapped[bytes | None] = mapped_column(LargeBinary)
    #: ``{"main": {...} | None, "bending": {...} | None, "flags": [...], "algorithm": {...}}`` (see above).
    features: Mapped[dict[str, Any]] = mapped_column(JSONType)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    run: Mapped[Run] = relationship(back_populates="channels")

    def array(self) -> np.ndarray:
        """The channel's samples as stored [``unit``] (the primary channel's come from ``run.samples``)."""
        if self.data is None:
            return self.run.samples.array()
        out = np.frombuffer(self.data, dtype=np.dtype(self.dtype))
        if out.size != self.n_samples:
            raise ValueError(f"channel {self.number} of run {self.run_id}: {out.size} values stored, "
                             f"{self.n_samples} expected")
        return out

    def summary(self) -> dict[str, Any]:
        """JSON-ready description of the channel and its features (no samples)."""
        return {"number": self.number, "role": self.role, "position": self.position, "primary": bool(self.primary),
                "record": self.record_number, "node": self.record_node, "direction": self.record_direction,
                "quantity": self.quantity, "unit": self.unit, "n_samples": self.n_samples,
                "sha256": self.sha256, "features": dict(self.features or {})}


class Features(Base):
    """Spectral features of a run (BENCH.md section 5), computed on velocity by ``calibration.features``.

    One row per (run, algorithm version, parameters): a new feature algorithm adds rows, it never edits
    old ones. ``zeta`` and ``zeta_std`` are NULL when the peak is unresolved (a tone; BENCH.md 5.2 step 3);
    every uncertainty is NULL for an ``edge`` record (no valid peak: it must not enter a calibration). The
    reduced PSD for plotting (the analysis bins 0.1-60 Hz) is stored as two little-endian float64 arrays.
    """

    __tablename__ = "features"
    __table_args__ = (
        UniqueConstraint("run_id", "algorithm_version", "params_sha256", name="uq_features_run_algorithm"),
    )

    id: Mapped[int] = mapped_column(Integer, primary_key=True)
    run_id: Mapped[int] = mapped_column(ForeignKey("runs.id", ondelete="CASCADE"), index=True)
    #: ``calibration.features.ALGORITHM_VERSION`` and ``ANALYSIS_PARAMS`` used.
    algorithm_version: Mapped[str] = mapped_column(String(50))
    params: Mapped[dict[str, Any]] = mapped_column(JSONType)
    params_sha256: Mapped[str] = mapped_column(String(64))
    #: Dominant frequency f_d and its standard uncertainty [Hz] (NULL uncertainty: none, e.g. ``edge``).
    frequency_hz: Mapped[float] = mapped_column(Double)
    frequency_std: Mapped[float | None] = mapped_column(Double)
    #: Band-RMS velocity amplitude A_d and its standard uncertainty [m/s] (NULL uncertainty as above).
    amplitude: Mapped[float] = mapped_column(Double)
    amplitude_std: Mapped[float | None] = mapped_column(Double)
    #: Peak damping feature zeta_d and its standard uncertainty [-]; NULL when unresolved.
    zeta: Mapped[float | None] = mapped_column(Double)
    zeta_std: Mapped[float | None] = mapped_column(Double)
    resolved: Mapped[bool] = mapped_column(Boolean)
    #: Quality flags, e.g. ``["clipping", "non_stationary"]``.
    flags: Mapped[list[str]] = mapped_column(JSONType)
    #: Number of Welch segments averaged [-].
    n_segments: Mapped[int] = mapped_column(Integer)
    #: Reduced PSD: frequencies [Hz] and velocity PSD [(m/s)^2/Hz], ``<f8`` arrays of ``psd_n`` values.
    psd_n: Mapped[int] = mapped_column(Integer)
    psd_freq: Mapped[bytes] = mapped_column(LargeBinary)
    psd: Mapped[bytes] = mapped_column(LargeBinary)
    created_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    run: Mapped[Run] = relationship(back_populates="features")

    def psd_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(frequencies [Hz], PSD [(m/s)^2/Hz]) as float64 arrays."""
        return np.frombuffer(self.psd_freq, dtype="<f8"), np.frombuffer(self.psd, dtype="<f8")

    def summary(self) -> dict[str, Any]:
        """The scalar features as a JSON-serialisable dict (NaN for an unresolved zeta becomes None)."""
        return {
            "algorithm_version": self.algorithm_version,
            "frequency_hz": finite_or_none(self.frequency_hz), "frequency_std": finite_or_none(self.frequency_std),
            "amplitude": finite_or_none(self.amplitude), "amplitude_std": finite_or_none(self.amplitude_std),
            "zeta": finite_or_none(self.zeta), "zeta_std": finite_or_none(self.zeta_std),
            "resolved": bool(self.resolved), "flags": list(self.flags or []), "n_segments": int(self.n_segments),
        }

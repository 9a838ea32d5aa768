"""Use cases of the stored bench runs: list and filter them, read one, its channels, spectra and samples, and the
gear and records of an upload.

The REST API (:mod:`service.api.runs`, :mod:`service.api.samples`) and the dashboard (:mod:`service.web`) are
adapters of these functions: they parse the request, make one call here and shape the answer. Nothing here knows
HTTP: a missing run or channel is a :class:`~service.errors.NotFoundError` (:class:`RunNotFoundError`,
:class:`ChannelNotFoundError`), which the API maps to its status in one table and the dashboard shows as its
"not found" page.

Units: SI throughout (m, m/s, N, Hz, s); samples in the unit they were stored in (``si_scale`` converts them).
"""

from __future__ import annotations

import re
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from sqlalchemy import Engine, String, cast, func, select
from sqlalchemy.orm import Session, aliased, defer, selectinload

from calibration import features
from service import gears, tables
from service.db import session_scope
from service.errors import NotFoundError
from service.ingest import InvalidMetadataError
from service.ingest.queries import RunNotFoundError, current_features, load_run, run_summary

__all__ = ["SORTS", "STRUT_LENGTH_TOL", "ChannelNotFoundError", "ChannelSpectrum", "RunFilter",
           "RunNotFoundError", "RunSpectrum", "Samples", "channel_samples", "channel_spectrum", "export_runs",
           "inspect_file", "list_runs", "resolve_gear_name", "run_channel", "run_detail", "run_samples",
           "run_spectrum", "tested_lengths"]

#: Default tolerance of the ``strut_outer_length`` filter [m].
STRUT_LENGTH_TOL = 5e-4

#: Sort keys of a run listing: name -> column (``fd``, ``ad``: f_d and A_d of the features of the current
#: algorithm, BENCH.md section 5; runs without them last).
SORTS = {"id": tables.Run.id, "label": tables.Run.label, "strut_outer_length": tables.Run.strut_outer_length,
         "speed": tables.Run.speed, "load": tables.Run.load, "fd": tables.Features.frequency_hz,
         "ad": tables.Features.amplitude}
#: Sort keys that need the features row.
_FEATURE_SORTS = ("fd", "ad")


class ChannelNotFoundError(NotFoundError):
    """The run has no channel of that number (``field`` ``number``)."""


# ------------------------------------------------------------------------------------------- listing


@dataclass(frozen=True)
class RunFilter:
    """Which runs, in which order, which page: the one filter of every run listing (SI units; bounds inclusive).

    Attributes
    ----------
    gear : str, optional
        Gear name.
    strut_outer_length, strut_outer_length_tol : float, optional
        Strut outer length L1 within ± the tolerance [m].
    strut_outer_length_min, strut_outer_length_max : float, optional
        Bounds of L1 [m].
    speed_min, speed_max : float, optional
        Bounds of the speed V [m/s].
    flag : str, optional
        A quality flag of the current features: ``none`` (no flag), ``any`` (some flag), else that flag.
    sort : str
        A key of :data:`SORTS`; ties by id.
    descending : bool
        Largest first (runs without the sorted value last either way).
    limit, offset : int
        Page size and runs skipped [-].
    """

    gear: str | None = None
    strut_outer_length: float | None = None
    strut_outer_length_tol: float = STRUT_LENGTH_TOL
    strut_outer_length_min: float | None = None
    strut_outer_length_max: float | None = None
    speed_min: float | None = None
    speed_max: float | None = None
    flag: str | None = None
    sort: str = "id"
    descending: bool = False
    limit: int = 100
    offset: int = 0

    def __post_init__(self) -> None:
        if self.sort not in SORTS:
            raise ValueError(f"sort {self.sort!r}: expected one of {', '.join(SORTS)}")

    @property
    def needs_features(self) -> bool:
        """True when the filter or the order reads the features row."""
        return self.flag is not None or self.sort in _FEATURE_SORTS

    def conditions(self) -> list[Any]:
        """The SQL conditions of the filter (on ``runs``, and ``features`` for the flag)."""
        R, F = tables.Run, tables.Features
        conds: list[Any] = []
        if self.gear is not None:
            conds.append(R.gear_id.in_(select(tables.Gear.id).where(tables.Gear.name == self.gear)))
        if self.strut_outer_length is not None:
            length, tol = self.strut_outer_length, self.strut_outer_length_tol
            conds += [R.strut_outer_length >= length - tol, R.strut_outer_length <= length + tol]
        for col, lo, hi in ((R.strut_outer_length, self.strut_outer_length_min, self.strut_outer_length_max),
                            (R.speed, self.speed_min, self.speed_max)):
            if lo is not None:
                conds.append(col >= lo)
            if hi is not None:
                conds.append(col <= hi)
        flags_text = cast(F.flags, String)
        if self.flag == "none":
            conds.append(func.coalesce(flags_text, "[]").in_(["[]", ""]))
        elif self.flag == "any":
            conds.append(flags_text.like('%"%'))
        elif self.flag:
            conds.append(flags_text.like(f'%"{self.flag}"%'))
        return conds

    def joined(self, what: Any) -> Any:
        """``select(what)`` of runs, joined when needed to their current features row: the one
        :func:`~service.ingest.queries.current_features` shows (the newest row of the current algorithm
        version, else the newest row), so a run with several rows is listed once."""
        query = select(what)
        if self.needs_features:
            R, F = tables.Run, tables.Features
            other = aliased(F)
            newest = select(func.max(other.id)).where(other.run_id == R.id)
            current = newest.where(other.algorithm_version == features.ALGORITHM_VERSION)
            query = query.select_from(R).outerjoin(
                F, F.id == func.coalesce(current.scalar_subquery(), newest.scalar_subquery()))
        return query


def _run_options() -> tuple[Any, ...]:
    R = tables.Run
    return selectinload(R.features), selectinload(R.gear), selectinload(R.channels)


def list_runs(session: Session, f: RunFilter) -> dict[str, Any]:
    """One page of the runs matching ``f``, in its order: ``{"total", "limit", "offset", "items"}`` with the
    :func:`~service.ingest.queries.run_summary` of each run and the number matching."""
    R = tables.Run
    conds = f.conditions()
    ids_query = f.joined(R.id).where(*conds)
    total = session.scalar(select(func.count()).select_from(ids_query.subquery())) or 0
    col = SORTS[f.sort]
    order = [col.desc().nulls_last() if f.descending else col.asc().nulls_last(),
             R.id.desc() if f.descending else R.id]
    ids = list(session.scalars(ids_query.order_by(*order).limit(f.limit).offset(f.offset)))
    rows = session.scalars(select(R).where(R.id.in_(ids)).options(*_run_options())).all()
    by_id = {r.id: r for r in rows}
    return {"total": total, "limit": f.limit, "offset": f.offset,
            "items": [run_summary(by_id[i]) for i in ids if i in by_id]}


def export_runs(engine: Engine, f: RunFilter, *, limit: int | None = None, chunk: int = 100
                ) -> Iterator[dict[str, Any]]:
    """The summaries of the runs matching ``f`` by id, from ``f.offset``, at most ``limit`` (None: all), read
    ``chunk`` runs per query (keyset on the id, a session per chunk, samples and PSD bytes not loaded): a streamed
    export holds one chunk, whatever the row count. ``f.sort`` and ``f.limit`` are not used."""
    R = tables.Run
    query = f.joined(R).options(selectinload(R.features).defer(tables.Features.psd_freq)
                                .defer(tables.Features.psd), selectinload(R.gear),
                                selectinload(R.channels).options(defer(tables.RunChannel.data)))
    conds = f.conditions()
    last, left, skip = None, limit, f.offset
    while left is None or left > 0:
        n = chunk if left is None else min(chunk, left)
        with session_scope(engine) as session:
            page = query.where(*conds, *(() if last is None else (R.id > last,))).order_by(R.id).limit(n)
            runs = session.scalars(page.offset(skip) if skip else page).all()
            summaries = [run_summary(r) for r in runs]
        skip = 0
        if not summaries:
            return
        yield from summaries
        last = summaries[-1]["run_id"]
        if left is not None:
            left -= len(summaries)
        if len(summaries) < n:
            return


def tested_lengths(session: Session) -> dict[str, list[float]]:
    """Per gear name, the strut outer lengths L1 its runs were measured at, sorted [m] (rounded to 1 µm)."""
    rows = session.execute(select(tables.Gear.name, tables.Run.strut_outer_length).join(tables.Run.gear)
                           .distinct()).all()
    out: dict[str, set[float]] = {}
    for name, length in rows:
        out.setdefault(name, set()).add(round(float(length), 6))
    return {k: sorted(v) for k, v in out.items()}


# ------------------------------------------------------------------------------------------- one run


def run_detail(session: Session, run_id: int) -> dict[str, Any]:
    """The :func:`~service.ingest.queries.run_summary` of run ``run_id``; :class:`RunNotFoundError` if none."""
    return run_summary(load_run(session, run_id))


def run_channel(run: tables.Run, number: int) -> tables.RunChannel:
    """The run's channel ``number``; :class:`ChannelNotFoundError` naming how many channels the run has."""
    ch = next((c for c in run.channels if c.number == number), None)
    if ch is None:
        raise ChannelNotFoundError(f"run {run.id} has no channel {number} (it has {len(run.channels)})",
                                   field="number")
    return ch


def _psd(freq: np.ndarray, psd: np.ndarray) -> dict[str, list[float]]:
    return {"frequency": [float(x) for x in freq], "psd": [float(x) for x in psd]}


@dataclass(frozen=True)
class RunSpectrum:
    """A run's reduced velocity PSD of the analysis band (frequency [Hz], PSD [(m/s)²/Hz]) and its features."""

    run: tables.Run
    frequency: np.ndarray
    psd: np.ndarray
    features: dict[str, Any]

    def body(self) -> dict[str, Any]:
        """The JSON of the spectrum: the run's id, gear and condition, the features, the PSD."""
        run = self.run
        return {"run_id": run.id, "gear": run.gear.name if run.gear else None,
                "strut_outer_length": run.strut_outer_length, "speed": run.speed, "features": self.features,
                "psd": _psd(self.frequency, self.psd)}

    def png(self) -> bytes:
        """The PSD with the dominant peak marked, f_d ± u and A_d ± u in the legend (PNG bytes)."""
        from service.plots.spectrum import spectrum_png, spectrum_title

        s = self.features
        return spectrum_png(self.frequency, self.psd, frequency_hz=s["frequency_hz"],
                            frequency_std=s["frequency_std"], amplitude=s["amplitude"],
                            amplitude_std=s["amplitude_std"], zeta=s["zeta"], zeta_std=s["zeta_std"],
                            flags=s["flags"], **spectrum_title(self.run))


def run_spectrum(session: Session, run_id: int) -> RunSpectrum:
    """The stored spectrum of run ``run_id`` (its current features); :class:`~service.errors.NotFoundError` for no
    run (:class:`RunNotFoundError`) or no features."""
    run = load_run(session, run_id)
    feats = current_features(run)
    if feats is None:
        raise NotFoundError(f"run {run_id} has no features", field="run_id")
    freq, psd = feats.psd_arrays()
    return RunSpectrum(run, freq, psd, feats.summary())


@dataclass(frozen=True)
class ChannelSpectrum:
    """A channel's Welch PSD of the main band (frequency [Hz], PSD [(m/s)²/Hz]) and, for a lateral channel with a
    bending peak, of the bending band, with its stored features (``channel``: its summary)."""

    run: tables.Run
    channel: tables.RunChannel
    frequency: np.ndarray
    psd: np.ndarray
    bending_frequency: np.ndarray | None
    bending_psd: np.ndarray | None
    summary: dict[str, Any]

    def body(self) -> dict[str, Any]:
        """The JSON of the spectrum: the run's id, the channel's summary, the main and bending PSDs."""
        bending = (None if self.bending_frequency is None or self.bending_psd is None
                   else _psd(self.bending_frequency, self.bending_psd))
        return {"run_id": self.run.id, "channel": self.summary, "psd": _psd(self.frequency, self.psd),
                "bending_psd": bending}

    def png(self) -> bytes:
        """The PSD with the dominant peak f_d, the bending peak f_b and the lines taken out marked (PNG bytes)."""
        from service.plots.spectrum import spectrum_png, spectrum_title

        feats = self.summary["features"]
        main = feats.get("main") or {}
        freq, psd = self.frequency, self.psd
        if self.bending_frequency is not None and self.bending_psd is not None:
            freq, psd = np.concatenate([freq, self.bending_frequency]), np.concatenate([psd, self.bending_psd])
        return spectrum_png(freq, psd, frequency_hz=main.get("frequency_hz"), frequency_std=main.get("frequency_std"),
                            amplitude=main.get("amplitude"), amplitude_std=main.get("amplitude_std"),
                            zeta=main.get("zeta"), zeta_std=main.get("zeta_std"), flags=feats.get("flags", []),
                            bending=(self.channel.features or {}).get("bending") or None,
                            lines=(feats.get("conditioning") or {}).get("lines") or [],
                            **spectrum_title(self.run, self.channel))


def channel_spectrum(session: Session, run_id: int, number: int) -> ChannelSpectrum:
    """Channel ``number`` of run ``run_id`` as recorded: its velocity PSD computed from its stored samples by the
    feature analysis' own Welch estimate (:func:`calibration.features.welch_psd`; the bending band by
    :func:`calibration.features.bending.bending_segments`, averaged, when its bending peak is available)."""
    from calibration.features import bending

    run = load_run(session, run_id)
    ch = run_channel(run, number)
    x = np.asarray(ch.array(), dtype=np.float64) * ch.si_scale
    fs = run.sampling_rate
    f_main, p_main = features.welch_psd(x, fs, ch.quantity)
    bend = (ch.features or {}).get("bending") or None
    f_b = p_b = None
    if bend and bend.get("available"):
        f_b, segs = bending.bending_segments(x, fs, ch.quantity)
        f_b, p_b = np.asarray(f_b, dtype=float), np.asarray(segs.mean(axis=0), dtype=float)
    return ChannelSpectrum(run, ch, f_main, p_main, f_b, p_b, ch.summary())


# ------------------------------------------------------------------------------------------- samples


@dataclass(frozen=True)
class Samples:
    """Samples exactly as stored [``unit``], sampled at ``fs`` [Hz], of a ``quantity``; ``stem`` names the file."""

    samples: np.ndarray
    fs: float
    quantity: str
    unit: str
    stem: str


def _no_samples(run_id: int) -> NotFoundError:
    return NotFoundError(f"run {run_id} has no stored samples", field="run_id")


def run_samples(session: Session, run_id: int) -> Samples:
    """The run's samples (its primary channel's); :class:`~service.errors.NotFoundError` for no run or none
    stored."""
    run = load_run(session, run_id)
    raw = session.get(tables.RawSamples, run_id)
    if raw is None:
        raise _no_samples(run_id)
    return Samples(raw.array(), run.sampling_rate, run.quantity, run.unit, f"run-{run.id}-samples")


def channel_samples(session: Session, run_id: int, number: int) -> Samples:
    """Channel ``number``'s samples (the primary channel's are the run's); not found for no run, no such channel
    or no samples stored."""
    run = load_run(session, run_id)
    ch = run_channel(run, number)
    # the primary channel's samples are the run's raw_samples; any other channel holds its own
    if ch.data is None and (not ch.primary or run.samples is None):
        raise _no_samples(run_id)
    return Samples(ch.array(), run.sampling_rate, ch.quantity, ch.unit, f"run-{run.id}-channel-{ch.number}-samples")


# ------------------------------------------------------------------------------------------- uploads


def resolve_gear_name(engine: Engine, name: str) -> str:
    """``name`` if it names a registered gear (or a bundled one, registered on first use:
    :func:`service.gears.resolve_gear`); :class:`~service.ingest.InvalidMetadataError` (``unknown_gear``, field
    ``gear``) for anything else, paths included. The run is stored against the gear's latest version."""
    if not re.fullmatch(gears.NAME_PATTERN, name):
        raise InvalidMetadataError(f"gear {name[:200]!r}: expected a gear name (letters, digits, '_', '.', '-')",
                                   code="unknown_gear", field="gear")
    try:
        gears.resolve_gear(engine, name)
    except gears.GearNotFoundError as exc:
        raise InvalidMetadataError(str(exc), code="unknown_gear", field="gear") from None
    return name


def inspect_file(path: str | Path, filename: str, z_m: float | None) -> dict[str, Any]:
    """The records of a record file as an upload would see them (nothing stored): per record its listing, whether
    it can be a vibration channel, its point's reference record and, where the file's geometry is in the clamp
    frame, the role and position the geometry rule gives it (``z_m`` [m]: the lateral spot below the clamp)."""
    from service.ingest.channels import GEOMETRY_RULE, geometry_mapping, read_geometry_info, reference_record_number
    from service.ingest.record import detect_format
    from service.ingest.uff import list_records

    if detect_format(path) != "uff":
        return {"filename": filename, "format": "text", "n_records": 0, "records": [], "points": [],
                "geometry": "none", "rule": None}
    infos = list_records(path)
    geometry = read_geometry_info(path)
    frame = "none" if not geometry.points else ("scanning_head" if geometry.head_frame else "clamp")
    responses = [i for i in infos if i.kind == "response"]
    suggested: dict[int, Any] = {}
    if frame == "clamp" and responses:
        specs = geometry_mapping([i.node for i in responses], geometry.points, z_m if z_m is not None else 0.0,
                                 [i.number for i in responses])
        suggested = {s.record: s for s in specs or ()}
    records = []
    for i in infos:
        spec = suggested.get(i.number)
        xyz = geometry.points.get(i.node)
        records.append({**i.to_dict(), "vibration": i.kind == "response",
                        "reference_record": reference_record_number(infos, i.number) if i.kind == "response" else None,
                        "role": spec.role if spec else None, "position": spec.position if spec else None,
                        "coordinates": list(xyz) if xyz is not None else None})
    return {"filename": filename, "format": "uff", "n_records": len(infos), "records": records,
            "points": sorted({i.node for i in responses}), "geometry": frame,
            "rule": GEOMETRY_RULE if suggested else None}

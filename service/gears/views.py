"""What the registry shows, read from the stored rows: the list of gear names (:func:`list_gears`,
:func:`count_gears`, :func:`gear_names`), the dashboard forms' envelopes and defaults (:func:`form_views`), and
everything about one gear (:func:`show`: versions, content, envelope, derived quantities)."""

from __future__ import annotations

import functools
import tomllib
from collections.abc import Mapping
from dataclasses import asdict, dataclass
from datetime import datetime
from typing import Any

from sqlalchemy import func, select
from sqlalchemy.orm import Session

from calibration.gear import envelope
from service import tables
from service.gears import describe
from service.gears.registry import find_version, usage, versions
from service.gears.validation import load


@dataclass(frozen=True)
class GearSummary:
    """One registered gear name: its latest version and how many versions are stored."""

    name: str
    latest_version: int
    n_versions: int
    sha256: str
    description: str
    created_at: datetime | None

    def as_dict(self) -> dict[str, Any]:
        """JSON shape: the fields in their order, ``created_at`` as ISO 8601."""
        return {**asdict(self), "created_at": self.created_at.isoformat() if self.created_at else None}


def _description(row: tables.Gear) -> str:
    return _description_of(row.sha256, row.content)


@functools.lru_cache(maxsize=4096)
def _description_of(sha256: str, content: str) -> str:
    """The ``[gear] description`` of a stored content, parsed once per content and process (it never changes)."""
    try:
        meta = tomllib.loads(content).get("gear", {})
        return str(meta.get("description", "")) if isinstance(meta, Mapping) else ""
    except tomllib.TOMLDecodeError:  # pragma: no cover - stored rows were validated
        return ""


def _latest_rows(session: Session) -> Any:
    """The query of each name's latest version, by name."""
    g = tables.Gear
    latest = select(g.name, func.max(g.version).label("v")).group_by(g.name).subquery()
    return select(g).join(latest, (g.name == latest.c.name) & (g.version == latest.c.v)).order_by(g.name)


def count_gears(session: Session) -> int:
    """Registered gear names [-]."""
    return int(session.scalar(select(func.count(func.distinct(tables.Gear.name)))) or 0)


def gear_names(session: Session) -> list[str]:
    """Every registered gear name, sorted (one query; nothing parsed)."""
    return list(session.scalars(select(tables.Gear.name).distinct().order_by(tables.Gear.name)))


def list_gears(session: Session, *, limit: int | None = None, offset: int = 0) -> list[GearSummary]:
    """The registered gear names with their latest version, by name: all of them, or the page ``limit`` names
    from ``offset``. Nothing is derived from the gear files (their description is read from the TOML)."""
    g = tables.Gear
    query = _latest_rows(session)
    if limit is not None:
        query = query.limit(limit).offset(offset)
    elif offset:
        query = query.offset(offset)
    rows = session.scalars(query).all()
    names = [r.name for r in rows]
    counts = dict(session.execute(select(g.name, func.count()).where(g.name.in_(names)).group_by(g.name))
                  .tuples().all()) if names else {}
    return [GearSummary(r.name, r.version, int(counts.get(r.name, 1)), r.sha256, _description(r), r.created_at)
            for r in rows]


@functools.lru_cache(maxsize=4096)
def _form_view(sha256: str, name: str, version: int, content: str) -> dict[str, Any]:
    row = tables.Gear(name=name, version=version, sha256=sha256, content=content)
    gear = load(row)
    values = {**{k: gear.params.get(k) for k in ("load", "p_L", "p_R", "L1")},
              **{k: gear.bench.get(k) for k in ("z_m", "rim_radius", "mains_frequency")}}
    return {"envelope": envelope(gear).as_dict(),
            "defaults": {k: float(v) for k, v in values.items() if isinstance(v, int | float)}}


def form_views(session: Session) -> dict[str, dict[str, Any]]:
    """For the dashboard's forms, each gear's latest version: its envelope (:func:`calibration.gear.envelope`,
    as a dict) and its default condition and bench values (``defaults``: load, p_L, p_R, L1, z_m, rim_radius,
    mains_frequency, the ones the file states). Parsed once per content and process (a version's content never
    changes); no model is evaluated."""
    out = {}
    for row in session.scalars(_latest_rows(session)):
        view = _form_view(row.sha256, row.name, row.version, row.content)
        out[row.name] = {"envelope": view["envelope"], "defaults": dict(view["defaults"])}
    return out


def version_info(session: Session, row: tables.Gear) -> dict[str, Any]:
    """One version: number, hash, when, by whom, and what uses it."""
    used = usage(session, row)
    return {"version": row.version, "sha256": row.sha256, "source": row.source,
            "created_at": row.created_at.isoformat() if row.created_at else None,
            "runs": len(used.runs), "calibrations": len(used.calibrations)}


def show(session: Session, name: str, version: int | None = None) -> dict[str, Any]:
    """Everything about a gear: every version, and for the latest (or ``version``) the content, the
    envelope (:func:`calibration.gear.envelope`) and the :func:`derived` quantities.

    Raises
    ------
    GearNotFoundError
        Unknown name or version.
    """
    row = find_version(session, name, version)
    gear = load(row)
    return {
        "name": row.name,
        "version": row.version,
        "latest_version": max(r.version for r in versions(session, name)),
        "sha256": row.sha256,
        "description": gear.description,
        "variant": gear.variant,
        "source": row.source,
        "created_at": row.created_at.isoformat() if row.created_at else None,
        "content": row.content,
        "versions": [version_info(session, r) for r in versions(session, name)],
        "envelope": envelope(gear).as_dict(),
        "derived": describe.derived(gear),
    }


"""The dashboard's run pages: the runs table (server-side paging, sorting and filters: :func:`service.runs.list_runs`),
one run with its channels, and the upload form."""

from __future__ import annotations

import json
import math
from typing import Any
from urllib.parse import urlencode

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from calibration import features
from calibration.features import bending
from service import gears as gear_registry
from service import runs as run_cases
from service.api.deps import Id32, SessionDep, SettingsDep
from service.ingest.uff import DIRECTION_LABELS
from service.runs import SORTS, RunFilter, RunNotFoundError
from service.web.render import PageError, PageUploader, PageUser, render

router = APIRouter()

#: Runs per page of the runs table.
PAGE_SIZE = 25
#: Quality flags offered by the runs filter.
KNOWN_FLAGS = features.FLAGS
#: The runs table's filters, as its query parameters name them (SI units: m, m/s).
FILTERS = ("gear", "strut_outer_length_min", "strut_outer_length_max", "speed_min", "speed_max", "flag")


def _float(value: str | None) -> float | None:
    try:
        out = float(value) if value not in (None, "") else None
    except ValueError:
        return None
    return out if out is None or math.isfinite(out) else None


@router.get("/runs")
def runs_page(request: Request, user: PageUser, session: SessionDep, gear: str | None = None,
              strut_outer_length_min: str | None = None, strut_outer_length_max: str | None = None,
              speed_min: str | None = None, speed_max: str | None = None, flag: str | None = None, sort: str = "id",
              order: str = "desc", page: int = Query(1, ge=1, le=10**6)) -> Response:
    """The runs table: server-side paging, sorting (a key of :data:`service.runs.SORTS`) and filters (a number
    that does not read is no bound)."""
    sort = sort if sort in SORTS else "id"
    listing = run_cases.list_runs(session, RunFilter(
        gear=gear or None, strut_outer_length_min=_float(strut_outer_length_min),
        strut_outer_length_max=_float(strut_outer_length_max), speed_min=_float(speed_min),
        speed_max=_float(speed_max), flag=flag or None, sort=sort, descending=order != "asc", limit=PAGE_SIZE,
        offset=(page - 1) * PAGE_SIZE))
    total = listing["total"]
    pages = max(1, math.ceil(total / PAGE_SIZE))
    given = dict(zip(FILTERS, (gear, strut_outer_length_min, strut_outer_length_max, speed_min, speed_max, flag),
                     strict=True))
    kept = {k: v for k, v in given.items() if v}

    def link(**change: Any) -> str:
        return "/runs?" + urlencode({**kept, "sort": sort, "order": order, "page": page, **change})

    gears = gear_registry.gear_names(session)
    return render(request, "runs.html", user, active="runs", items=listing["items"], total=total, page=page,
                  pages=pages, sort=sort, order=order, link=link, f=kept, gears=gears, known_flags=KNOWN_FLAGS)


#: What a channel's ``position`` is, by role: (symbol, meaning) (``tables.RunChannel.position``).
POSITION_MEANING = {"lateral": ("z_m", "below the clamp"), "torsion": ("r", "from the steering axis")}


def main_half_band(fd: float | None) -> float | None:
    """Half width B of the main feature band f_d ± B where A_d is integrated [Hz] (BENCH.md section 5.2)."""
    return max(features.AMPLITUDE_BAND_MIN, features.AMPLITUDE_BAND_REL * fd) if fd is not None else None


def bending_half_band(fb: float | None) -> float | None:
    """Half width of the bending feature band f_b ± 0.02 f_b where A_b is integrated [Hz] (BENCH.md 9.3)."""
    return bending.BENDING_AMPLITUDE_REL * fb if fb is not None else None


def channel_view(ch: dict[str, Any]) -> dict[str, Any]:
    """A channel of ``run_summary`` for the run page: its features split into main and bending, what its
    position means, its UFF direction in words, and the half widths of its feature bands."""
    feats = ch.get("features") or {}
    main, bend = feats.get("main") or None, feats.get("bending") or None
    symbol, meaning = POSITION_MEANING.get(ch["role"], (None, None))
    direction = ch.get("direction")
    return {**ch, "main": main, "bending": bend, "flags": list(feats.get("flags") or []),
            "position_symbol": symbol, "position_meaning": meaning,
            "direction_label": None if direction is None else DIRECTION_LABELS.get(direction, str(direction)),
            "main_half_band": main_half_band((main or {}).get("frequency_hz")),
            "bending_half_band": bending_half_band((bend or {}).get("frequency_hz")
                                                   if bend and bend.get("available") else None)}


@router.get("/runs/{run_id}")
def run_page(request: Request, run_id: Id32, user: PageUser, session: SessionDep) -> Response:
    """One run: metadata, provenance, features, its channels (a table when there are several) and the
    interactive spectrum of each channel -- main band with f_d and its feature band, bending band with f_b
    for a lateral channel -- drawn in the browser from ``GET /api/v1/runs/{id}/channels/{n}/spectrum``."""
    try:
        summary = run_cases.run_detail(session, run_id)
    except RunNotFoundError:
        raise PageError(404, f"Run {run_id} not found.") from None
    channels = [channel_view(c) for c in summary["channels"]]
    primary = next((c for c in channels if c["primary"]), channels[0] if channels else None)
    return render(request, "run.html", user, active="runs", run=summary, channels=channels, primary=primary,
                  main_band=features.PEAK_BAND, bending_band=bending.BENDING_BAND,
                  band_min=features.AMPLITUDE_BAND_MIN, band_rel=features.AMPLITUDE_BAND_REL,
                  bending_rel=bending.BENDING_AMPLITUDE_REL)


@router.get("/upload")
def upload_page(request: Request, user: PageUploader, session: SessionDep, settings: SettingsDep) -> Response:
    """Drag-and-drop upload with the metadata form; defaults from the chosen gear's file."""
    defaults = {name: view["defaults"] for name, view in gear_registry.form_views(session).items()}
    return render(request, "upload.html", user, active="upload", gears=sorted(defaults),
                  gear_defaults=json.dumps(defaults), mains_default=settings.mains_frequency)

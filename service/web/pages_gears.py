"""The dashboard's gear pages: the registered gears, a page of names at a time, and one gear version."""

from __future__ import annotations

import math

from fastapi import APIRouter, Query, Request
from fastapi.responses import Response

from service import gears as gear_registry
from service.api.deps import SessionDep, id_query
from service.web.render import PageError, PageUser, render

router = APIRouter()

#: Gear names per page of the dashboard's gear list.
GEARS_PER_PAGE = 100


@router.get("/gears")
def gears_page(request: Request, user: PageUser, session: SessionDep,
               page: int = Query(1, ge=1, le=100_000, description="page of the list")) -> Response:
    """Registered gears, :data:`GEARS_PER_PAGE` names a page; uploaders register a file (validation errors shown)."""
    total = gear_registry.count_gears(session)
    pages = max(1, math.ceil(total / GEARS_PER_PAGE))
    page = min(page, pages)
    items = gear_registry.list_gears(session, limit=GEARS_PER_PAGE, offset=(page - 1) * GEARS_PER_PAGE)
    return render(request, "gears.html", user, active="gears", items=[g.as_dict() for g in items], page=page,
                  pages=pages, total=total)


@router.get("/gears/{name}")
def gear_page(request: Request, name: str, user: PageUser, session: SessionDep,
              version: int | None = id_query("gear version")) -> Response:
    """A gear version: versions, envelope, nominal stiffness over L1 and the nominal modes."""
    try:
        shown = gear_registry.show(session, name, version)
    except gear_registry.GearNotFoundError as exc:  # the only refusal of show: an unknown name or version
        raise PageError(404, str(exc)) from None
    return render(request, "gear.html", user, active="gears", gear=shown)

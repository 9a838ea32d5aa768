"""The dashboard's pages of the calibrated model: the calibrations (list and one), the prediction form and the
stability map (their forms filled from :func:`service.forms.condition_forms`; the browser asks the REST API)."""

from __future__ import annotations

import json

from fastapi import APIRouter, Request
from fastapi.responses import Response

from service import calibration_queries
from service import gears as gear_registry
from service.api.deps import Id32, SessionDep
from service.calibration_queries import CalibrationNotFoundError
from service.forms import condition_forms
from service.web.render import PageError, PageUser, render

router = APIRouter()

#: Calibrations shown by the list page, newest first.
CALIBRATIONS_SHOWN = 200


@router.get("/calibrations")
def calibrations_page(request: Request, user: PageUser, session: SessionDep) -> Response:
    """Calibrations, newest first; admins can start a recalibration (a job polled live)."""
    page = calibration_queries.list_page(session, limit=CALIBRATIONS_SHOWN)
    gears = gear_registry.gear_names(session)
    return render(request, "calibrations.html", user, active="calibrations", items=page["items"],
                  total=page["total"], gears=gears)


@router.get("/calibrations/{calibration_id}")
def calibration_page(request: Request, calibration_id: Id32, user: PageUser, session: SessionDep) -> Response:
    """A calibration: coefficients ± SE, correlation heat map, identifiability, residuals, warnings."""
    try:
        cal = calibration_queries.detail(session, calibration_id)
    except CalibrationNotFoundError:
        raise PageError(404, f"Calibration {calibration_id} not found.") from None
    return render(request, "calibration.html", user, active="calibrations", cal=cal,
                  corr=json.dumps(cal.get("correlation") or {}, allow_nan=False, default=str),
                  residuals=json.dumps(cal.get("residuals") or [], default=str))


@router.get("/predictions")
def predictions_page(request: Request, user: PageUser, session: SessionDep) -> Response:
    """The prediction form and the critical speed against strut length (computed by the API's prediction)."""
    forms = condition_forms(session)
    return render(request, "predictions.html", user, active="predictions",
                  gears=json.dumps(forms["gears"]), tested=json.dumps(forms["tested"]))


@router.get("/map")
def map_page(request: Request, user: PageUser, session: SessionDep) -> Response:
    """The stability map (the API's ``/stability-map`` JSON drawn with Plotly)."""
    forms = condition_forms(session)
    return render(request, "map.html", user, active="map", gears=json.dumps(forms["gears"]),
                  tested=json.dumps(forms["tested"]))

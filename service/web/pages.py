"""The dashboard's routes: sign-in and sign-out, the pages, the static files (module :mod:`service.web`).

Every page needs a signed-in session (:mod:`service.web.session`); a page or form above the session's role
answers 403. The pages read through the same functions as the REST routes (``run_summary``,
``calibrations.detail``, ``job_summary``, ``schedule_summary``, ``gears.show``); the interactive parts call
the REST API itself from the browser with the session cookie and the CSRF header.
"""

from __future__ import annotations

import json
import math
import secrets
from datetime import datetime
from importlib import resources
from pathlib import Path
from typing import Any
from urllib.parse import urlencode

from fastapi import APIRouter, Depends, Form, Query, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, HTMLResponse, RedirectResponse, Response
from fastapi.templating import Jinja2Templates
from sqlalchemy import Engine, String, and_, cast, func, select
from sqlalchemy.orm import Session, selectinload

from calibration import features
from calibration.features import bending
from service import gears as gear_registry
from service import tables
from service.api import calibrations as cal_api
from service.api import jobs as jobs_api
from service.api import schedules as sched_api
from service.api.deps import Principal, get_engine, get_session, get_settings_dep, id_path, id_query, no_nul_query
from service.api.errors import ApiError
from service.api.jobs import job_summary
from service.auth import has_role, verify_key
from service.common import utcnow
from service.ingest.queries import run_summary
from service.ingest.uff import DIRECTION_LABELS
from service.jobs.schedules import cron_next, schedule_summary
from service.settings import Settings
from service.web.session import COOKIE, WebSession, csrf_ok, current_session, signer_of

HERE = Path(__file__).resolve().parent
templates = Jinja2Templates(directory=str(HERE / "templates"))
router = APIRouter(include_in_schema=False, dependencies=[Depends(no_nul_query)])  # NUL: 422, not a 500

#: Cookie of the sign-in form's double-submit CSRF token (before there is a session).
LOGIN_CSRF = "shimmylab_login_csrf"
#: Runs per page of the runs table.
PAGE_SIZE = 25
#: Sortable columns of the runs table: name -> SQL expression (features of the current algorithm).
SORTS = {"id": tables.Run.id, "label": tables.Run.label, "strut": tables.Run.strut_outer_length,
         "speed": tables.Run.speed, "load": tables.Run.load, "fd": tables.Features.frequency_hz,
         "ad": tables.Features.amplitude}
#: Quality flags offered by the runs filter.
KNOWN_FLAGS = features.FLAGS
NAV = (("runs", "/runs", "Runs", "reader"), ("upload", "/upload", "Upload", "uploader"),
       ("calibrations", "/calibrations", "Calibrations", "reader"), ("predictions", "/predictions", "Predictions",
                                                                      "reader"),
       ("map", "/map", "Stability map", "reader"), ("jobs", "/jobs", "Jobs & schedules", "reader"),
       ("gears", "/gears", "Gears", "reader"))


class SignInRequiredError(Exception):
    """Raised by :func:`web_user` without a session: the handler redirects to the sign-in page."""

    def __init__(self, next_url: str) -> None:
        super().__init__(next_url)
        self.next_url = next_url


class PageError(Exception):
    """An error of a dashboard page, answered as an HTML page (the API's errors stay JSON)."""

    def __init__(self, status: int, message: str) -> None:
        super().__init__(message)
        self.status = status
        self.message = message


def _fmt(x: Any, digits: int = 4) -> str:
    """A number with ``digits`` significant digits ('–' for None/NaN)."""
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    if isinstance(x, int | float):
        return f"{x:.{digits}g}"
    return str(x)


def _pm(value: Any, std: Any, digits: int = 4) -> str:
    """``value ± std`` (only the value when std is None)."""
    return _fmt(value, digits) if std is None else f"{_fmt(value, digits)} ± {_fmt(std, 2)}"


def _when(t: Any) -> str:
    """A UTC time as ``YYYY-MM-DD HH:MM:SS UTC`` ('–' when absent)."""
    if not t or not isinstance(t, str | datetime):
        return "–"
    if isinstance(t, str):
        try:
            t = datetime.fromisoformat(t)
        except ValueError:
            return t
    return t.strftime("%Y-%m-%d %H:%M:%S UTC")


templates.env.filters.update(fmt=_fmt, when=_when)
templates.env.globals.update(pm=_pm)


def web_user(role: str = "reader"):  # noqa: ANN201 - a dependency factory
    """Dependency: the signed-in :class:`WebSession` of at least ``role`` (redirect to sign-in, else 403)."""

    async def dependency(request: Request) -> WebSession:
        session = await run_in_threadpool(current_session, request)
        if session is None:
            target = request.url.path + (f"?{request.url.query}" if request.url.query else "")
            raise SignInRequiredError(target)
        if not has_role(session.key.role, role):
            raise PageError(403, f"Your key has role {session.key.role}; this page needs role {role} or above.")
        return session

    return dependency


def render(request: Request, template: str, session: WebSession | None, *, status: int = 200,
           **ctx: Any) -> HTMLResponse:
    """A page: the template with the session, its role's navigation and the CSRF token."""
    role = session.key.role if session else None
    nav = [(k, href, text) for k, href, text, need in NAV if role and has_role(role, need)]
    response = templates.TemplateResponse(request, template, {
        "session": session, "role": role, "csrf": session.csrf if session else "", "nav": nav,
        "can_upload": bool(role and has_role(role, "uploader")), "is_admin": role == "admin", **ctx},
        status_code=status)
    response.headers["Cache-Control"] = "no-store"
    return response


def _check_form_csrf(session: WebSession, token: str | None) -> None:
    if not csrf_ok(session, token):
        raise PageError(403, "The form's CSRF token is missing or wrong: reload the page and try again.")


# ------------------------------------------------------------------------------------------- static


@router.get("/static/plotly.min.js")
def plotly_js() -> Response:
    """Plotly.js, the file bundled with the installed ``plotly`` Python package (no CDN)."""
    path = resources.files("plotly") / "package_data" / "plotly.min.js"
    return FileResponse(str(path), media_type="text/javascript", headers={"Cache-Control": "public, max-age=86400"})


#: The package's static files and their media types.
STATIC = {"app.js": "text/javascript", "style.css": "text/css", "favicon.svg": "image/svg+xml"}


@router.get("/static/{name}")
def static_file(name: str) -> Response:
    """``app.js``, ``style.css`` and ``favicon.svg`` of the package."""
    if name not in STATIC:
        raise PageError(404, f"No static file {name!r}.")
    return FileResponse(str(HERE / "static" / name), media_type=STATIC[name], headers={"Cache-Control": "no-cache"})


@router.api_route("/favicon.ico", methods=["GET", "HEAD"], include_in_schema=False)
def favicon() -> Response:
    """The icon at the address browsers ask for by default (the API docs' pages, a bookmark): the SVG."""
    return FileResponse(str(HERE / "static" / "favicon.svg"), media_type="image/svg+xml",
                        headers={"Cache-Control": "public, max-age=86400"})


# ------------------------------------------------------------------------------------------- sign-in


def _safe_next(target: str | None) -> str:
    return target if target and target.startswith("/") and not target.startswith("//") else "/runs"


@router.get("/login")
def login_form(request: Request, next: str | None = None, error: str | None = None) -> Response:
    """The sign-in form (API key), with a double-submit CSRF token."""
    token = request.cookies.get(LOGIN_CSRF) or secrets.token_hex(16)
    response = render(request, "login.html", None, next=_safe_next(next), error=error, login_csrf=token)
    response.set_cookie(LOGIN_CSRF, token, httponly=True, samesite="strict", path="/login")
    return response


@router.post("/login")
def login(request: Request, api_key: str = Form(""), csrf_token: str = Form(""), next: str = Form("/runs"),
          engine: Engine = Depends(get_engine)) -> Response:
    """Check the key; on success set the session cookie (HttpOnly, SameSite=Strict) and go to ``next``."""
    expected = request.cookies.get(LOGIN_CSRF)
    if not expected or not csrf_token or not secrets.compare_digest(expected, csrf_token):
        raise PageError(403, "The sign-in form's CSRF token is missing or wrong: reload the page and try again.")
    info = verify_key(engine, api_key.strip())
    if info is None:
        return render(request, "login.html", None, status=401, next=_safe_next(next), login_csrf=expected,
                      error="That key is unknown or revoked.")
    signer = signer_of(request)
    response = RedirectResponse(_safe_next(next), status_code=303)
    response.set_cookie(COOKIE, signer.make(info), max_age=signer.settings.session_ttl_s, httponly=True,
                        samesite="strict", secure=signer.settings.session_cookie_secure, path="/")
    response.delete_cookie(LOGIN_CSRF, path="/login")
    return response


@router.post("/logout")
def logout(request: Request, csrf_token: str = Form(""), session: WebSession = Depends(web_user())) -> Response:
    """End the session: revoked on the server (a copy of the cookie stops working too) and the cookie cleared;
    needs the CSRF token."""
    _check_form_csrf(session, csrf_token)
    signer_of(request).revoke(request.app.state.engine, session)
    response = RedirectResponse("/login", status_code=303)
    response.delete_cookie(COOKIE, path="/")
    return response


async def page_error(request: Request, exc: Exception) -> Response:
    """The HTML page of a :class:`PageError` (with the navigation when signed in)."""
    assert isinstance(exc, PageError)
    session = await run_in_threadpool(current_session, request)
    return render(request, "error.html", session, status=exc.status, message=exc.message, code=exc.status)


@router.get("/")
def home() -> Response:
    """The runs page."""
    return RedirectResponse("/runs", status_code=303)


# ------------------------------------------------------------------------------------------- runs


def query_runs(session: Session, *, gear: str | None = None, strut_min: float | None = None,
               strut_max: float | None = None, speed_min: float | None = None, speed_max: float | None = None,
               flag: str | None = None, sort: str = "id", desc: bool = False, limit: int = PAGE_SIZE,
               offset: int = 0) -> tuple[int, list[dict[str, Any]]]:
    """One page of runs (``run_summary`` of each) and the number matching: filters [m, m/s], a quality flag
    (``none``: no flag, ``any``: some flag, else that flag), sorted by a column of :data:`SORTS`."""
    R, F = tables.Run, tables.Features
    joined = select(R.id).outerjoin(F, and_(F.run_id == R.id, F.algorithm_version == features.ALGORITHM_VERSION))
    conds = []
    if gear:
        conds.append(R.gear_id.in_(select(tables.Gear.id).where(tables.Gear.name == gear)))
    for col, lo, hi in ((R.strut_outer_length, strut_min, strut_max), (R.speed, speed_min, speed_max)):
        if lo is not None:
            conds.append(col >= lo)
        if hi is not None:
            conds.append(col <= hi)
    flags_text = cast(F.flags, String)
    if flag == "none":
        conds.append(func.coalesce(flags_text, "[]").in_(["[]", ""]))
    elif flag == "any":
        conds.append(flags_text.like('%"%'))
    elif flag:
        conds.append(flags_text.like(f'%"{flag}"%'))
    total = session.scalar(select(func.count()).select_from(joined.where(*conds).subquery())) or 0
    col = SORTS.get(sort, R.id)
    order = [col.desc().nulls_last() if desc else col.asc().nulls_last(), R.id.desc() if desc else R.id]
    ids = list(session.scalars(joined.where(*conds).order_by(*order).limit(limit).offset(offset)))
    rows = session.scalars(select(R).where(R.id.in_(ids)).options(selectinload(R.features), selectinload(R.gear),
                                                                  selectinload(R.channels))).all()
    by_id = {r.id: r for r in rows}
    return total, [run_summary(by_id[i]) for i in ids if i in by_id]


def _float(value: str | None) -> float | None:
    try:
        out = float(value) if value not in (None, "") else None
    except ValueError:
        return None
    return out if out is None or math.isfinite(out) else None


@router.get("/runs")
def runs_page(request: Request, gear: str | None = None, strut_min: str | None = None, strut_max: str | None = None,
              speed_min: str | None = None, speed_max: str | None = None, flag: str | None = None,
              sort: str = "id", order: str = "desc", page: int = Query(1, ge=1, le=10**6),
              user: WebSession = Depends(web_user()), session: Session = Depends(get_session)) -> Response:
    """The runs table: server-side paging, sorting and filters."""
    sort = sort if sort in SORTS else "id"
    desc = order != "asc"
    filters = {"gear": gear or None, "strut_min": _float(strut_min), "strut_max": _float(strut_max),
               "speed_min": _float(speed_min), "speed_max": _float(speed_max), "flag": flag or None}
    total, items = query_runs(session, **filters, sort=sort, desc=desc, limit=PAGE_SIZE,
                              offset=(page - 1) * PAGE_SIZE)
    pages = max(1, math.ceil(total / PAGE_SIZE))
    kept = {k: v for k, v in {"gear": gear, "strut_min": strut_min, "strut_max": strut_max, "speed_min": speed_min,
                              "speed_max": speed_max, "flag": flag}.items() if v}

    def link(**change: Any) -> str:
        return "/runs?" + urlencode({**kept, "sort": sort, "order": order, "page": page, **change})

    gears = gear_registry.gear_names(session)
    return render(request, "runs.html", user, active="runs", items=items, total=total, page=page, pages=pages,
                  sort=sort, order=order, link=link, f=kept, gears=gears, known_flags=KNOWN_FLAGS)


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
def run_page(request: Request, run_id: int = id_path("run id"), user: WebSession = Depends(web_user()),
             session: Session = Depends(get_session)) -> Response:
    """One run: metadata, provenance, features, its channels (a table when there are several) and the
    interactive spectrum of each channel -- main band with f_d and its feature band, bending band with f_b
    for a lateral channel -- drawn in the browser from ``GET /api/v1/runs/{id}/channels/{n}/spectrum``."""
    run = session.scalars(select(tables.Run).where(tables.Run.id == run_id)
                          .options(selectinload(tables.Run.features), selectinload(tables.Run.gear),
                                   selectinload(tables.Run.channels))).one_or_none()
    if run is None:
        raise PageError(404, f"Run {run_id} not found.")
    summary = run_summary(run)
    channels = [channel_view(c) for c in summary["channels"]]
    primary = next((c for c in channels if c["primary"]), channels[0] if channels else None)
    return render(request, "run.html", user, active="runs", run=summary, channels=channels, primary=primary,
                  main_band=features.PEAK_BAND, bending_band=bending.BENDING_BAND,
                  band_min=features.AMPLITUDE_BAND_MIN, band_rel=features.AMPLITUDE_BAND_REL,
                  bending_rel=bending.BENDING_AMPLITUDE_REL)


@router.get("/upload")
def upload_page(request: Request, user: WebSession = Depends(web_user("uploader")),
                session: Session = Depends(get_session), settings: Settings = Depends(get_settings_dep)) -> Response:
    """Drag-and-drop upload with the metadata form; defaults from the chosen gear's file."""
    defaults = {name: view["defaults"] for name, view in gear_registry.form_views(session).items()}
    return render(request, "upload.html", user, active="upload", gears=sorted(defaults),
                  gear_defaults=json.dumps(defaults), mains_default=settings.mains_frequency)


# ------------------------------------------------------------------------------------------- calibrations


@router.get("/calibrations")
def calibrations_page(request: Request, user: WebSession = Depends(web_user()),
                      session: Session = Depends(get_session)) -> Response:
    """Calibrations, newest first; admins can start a recalibration (a job polled live)."""
    page = cal_api.list_calibrations(gear=None, status=None, limit=200, offset=0, _principal=None, session=session)
    gears = gear_registry.gear_names(session)
    return render(request, "calibrations.html", user, active="calibrations", items=page["items"],
                  total=page["total"], gears=gears)


@router.get("/calibrations/{calibration_id}")
def calibration_page(request: Request, calibration_id: int = id_path("calibration id"),
                     user: WebSession = Depends(web_user()), session: Session = Depends(get_session)) -> Response:
    """A calibration: coefficients ± SE, correlation heat map, identifiability, residuals, warnings."""
    row = session.get(tables.Calibration, calibration_id, options=[selectinload(tables.Calibration.runs)])
    if row is None:
        raise PageError(404, f"Calibration {calibration_id} not found.")
    cal = cal_api.detail(session, row)
    return render(request, "calibration.html", user, active="calibrations", cal=cal,
                  corr=json.dumps(cal.get("correlation") or {}, allow_nan=False, default=str),
                  residuals=json.dumps(cal.get("residuals") or [], default=str))


# ------------------------------------------------------------------------------------------- predictions, map


def _tested_lengths(session: Session) -> dict[str, list[float]]:
    rows = session.execute(select(tables.Gear.name, tables.Run.strut_outer_length).join(tables.Run.gear)
                           .distinct()).all()
    out: dict[str, set[float]] = {}
    for name, length in rows:
        out.setdefault(name, set()).add(round(float(length), 6))
    return {k: sorted(v) for k, v in out.items()}


def _envelopes(session: Session) -> dict[str, dict[str, Any]]:
    """Each gear's envelope, nominal load and L1 for the prediction and map forms (parsed once per gear content
    and process: :func:`service.gears.form_views`; nothing derived from the model)."""
    out = {}
    for name, view in gear_registry.form_views(session).items():
        d = view["defaults"]
        out[name] = {"envelope": view["envelope"], "load": float(d.get("load", 0) or 0),
                     "L1": float(d.get("L1", 0) or 0)}
    return out


@router.get("/predictions")
def predictions_page(request: Request, user: WebSession = Depends(web_user()),
                     session: Session = Depends(get_session)) -> Response:
    """The prediction form and the critical speed against strut length (computed by the API's prediction)."""
    return render(request, "predictions.html", user, active="predictions",
                  gears=json.dumps(_envelopes(session)), tested=json.dumps(_tested_lengths(session)))


@router.get("/map")
def map_page(request: Request, user: WebSession = Depends(web_user()),
             session: Session = Depends(get_session)) -> Response:
    """The stability map (the API's ``/stability-map`` JSON drawn with Plotly)."""
    return render(request, "map.html", user, active="map", gears=json.dumps(_envelopes(session)),
                  tested=json.dumps(_tested_lengths(session)))


# ------------------------------------------------------------------------------------------- jobs, schedules


def _schedules(session: Session, gears: list[str]) -> list[dict[str, Any]]:
    now = utcnow()
    rows = {s.gear_name: s for s in session.scalars(select(tables.Schedule))}
    out = []
    for name in gears:
        row = rows.get(name)
        item = schedule_summary(row, now) if row is not None else {"gear": name, "cron": "", "enabled": False,
                                                                   "next_run_at": None}
        item["next_runs"] = next_runs(item["cron"], now) if item.get("cron") and item.get("enabled") else []
        out.append(item)
    return out


def next_runs(cron: str, now: datetime, n: int = 3) -> list[datetime]:
    """The next ``n`` fire times of a cron expression after ``now`` (UTC)."""
    times, t = [], now
    for _ in range(n):
        t = cron_next(cron, t)
        times.append(t)
    return times


def _principal(user: WebSession) -> Principal:
    return Principal(key_id=user.key.id, name=user.key.name, role=user.key.role)


@router.get("/jobs")
def jobs_page(request: Request, user: WebSession = Depends(web_user()), session: Session = Depends(get_session),
              saved: str | None = None, error: str | None = None, error_gear: str | None = None,
              cancelled: int | None = id_query("the job just cancelled"), cancel_error: str | None = None,
              error_job: int | None = id_query("the job a cancel failed for")) -> Response:
    """Job history (live status of the unfinished ones), a Cancel button on the active jobs the user may cancel
    (admin: any; uploader: its key's own), and the recalibration schedules."""
    rows = session.scalars(select(tables.Job).order_by(tables.Job.id.desc()).limit(100)).all()
    gears = gear_registry.gear_names(session)
    who = _principal(user)
    jobs = [{**job_summary(j, show_worker=user.key.role == "admin"),
             "can_cancel": j.status in ("queued", "running") and has_role(user.key.role, "uploader")
             and jobs_api.may_cancel(j, who)} for j in rows]
    return render(request, "jobs.html", user, active="jobs", jobs=jobs,
                  schedules=_schedules(session, gears), saved=saved, error=error, error_gear=error_gear,
                  cancelled=cancelled, cancel_error=cancel_error, error_job=error_job)


@router.post("/jobs/{job_id}/cancel")
async def cancel_job_form(job_id: int = id_path("job id"), csrf_token: str = Form(""),
                          user: WebSession = Depends(web_user("uploader")),
                          engine: Engine = Depends(get_engine)) -> Response:
    """Cancel a job from its row's button (CSRF token): the same function as ``POST /api/v1/jobs/{id}/cancel``."""
    _check_form_csrf(user, csrf_token)
    try:
        await run_in_threadpool(jobs_api.cancel, engine, job_id, _principal(user))
    except ApiError as exc:
        return RedirectResponse("/jobs?" + urlencode({"cancel_error": exc.message, "error_job": job_id}),
                                status_code=303)
    return RedirectResponse("/jobs?" + urlencode({"cancelled": job_id}), status_code=303)


@router.post("/jobs/schedules/{gear}")
async def save_schedule(gear: str, cron: str = Form(""), enabled: str | None = Form(None),
                        csrf_token: str = Form(""), user: WebSession = Depends(web_user("admin")),
                        engine: Engine = Depends(get_engine)) -> Response:
    """Set a gear's schedule from the form (admin, CSRF token): the same function as ``PUT /schedules/{gear}``."""
    _check_form_csrf(user, csrf_token)
    try:
        body = sched_api.ScheduleIn(cron=cron.strip() or "-", enabled=enabled is not None)
        await run_in_threadpool(sched_api._put, engine, gear, body)
    except ApiError as exc:
        return RedirectResponse("/jobs?" + urlencode({"error": exc.message, "error_gear": gear}), status_code=303)
    except ValueError as exc:  # pydantic's ValidationError
        return RedirectResponse("/jobs?" + urlencode({"error": str(exc).splitlines()[-1], "error_gear": gear}),
                                status_code=303)
    return RedirectResponse("/jobs?" + urlencode({"saved": gear}), status_code=303)


# ------------------------------------------------------------------------------------------- gears


#: Gear names per page of the dashboard's gear list.
GEARS_PER_PAGE = 100


@router.get("/gears")
def gears_page(request: Request, user: WebSession = Depends(web_user()), session: Session = Depends(get_session),
               page: int = Query(1, ge=1, le=100_000, description="page of the list")) -> Response:
    """Registered gears, :data:`GEARS_PER_PAGE` names a page; uploaders register a file (validation errors shown)."""
    total = gear_registry.count_gears(session)
    pages = max(1, math.ceil(total / GEARS_PER_PAGE))
    page = min(page, pages)
    items = gear_registry.list_gears(session, limit=GEARS_PER_PAGE, offset=(page - 1) * GEARS_PER_PAGE)
    return render(request, "gears.html", user, active="gears", items=[g.as_dict() for g in items], page=page,
                  pages=pages, total=total)


@router.get("/gears/{name}")
def gear_page(request: Request, name: str, version: int | None = id_query("gear version"),
              user: WebSession = Depends(web_user()), session: Session = Depends(get_session)) -> Response:
    """A gear version: versions, envelope, nominal stiffness over L1 and the nominal modes."""
    try:
        shown = gear_registry.show(session, name, version)
    except gear_registry.GearRegistryError as exc:
        raise PageError(exc.status, str(exc)) from None
    return render(request, "gear.html", user, active="gears", gear=shown)

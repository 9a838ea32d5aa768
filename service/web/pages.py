"""The dashboard's routes: sign-in and sign-out, the static files, and the pages by area (module
:mod:`service.web`): runs (:mod:`~service.web.pages_runs`), calibrations, predictions and the map
(:mod:`~service.web.pages_calibrations`), jobs and schedules (:mod:`~service.web.pages_jobs`), gears
(:mod:`~service.web.pages_gears`).

Every page needs a signed-in session (:mod:`service.web.session`); a page or form above the session's role
answers 403. The pages read through the same use cases as the REST routes (:mod:`service.runs`,
:mod:`service.calibration_queries`, :mod:`service.jobs.requests`, :mod:`service.jobs.schedules`,
:mod:`service.gears`); the interactive parts call the REST API itself from the browser with the session cookie and
the CSRF header.
"""

from __future__ import annotations

import secrets
from importlib import resources

from fastapi import APIRouter, Depends, Form, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import FileResponse, RedirectResponse, Response

from service.api.deps import EngineDep, no_nul_query
from service.auth import verify_key
from service.web import pages_calibrations, pages_gears, pages_jobs, pages_runs
from service.web.render import (
    HERE,
    NAV,
    PageError,
    PageUser,
    SignInRequiredError,
    check_form_csrf,
    render,
    templates,
    web_user,
)
from service.web.session import COOKIE, current_session, signer_of

__all__ = ["HERE", "NAV", "PageError", "SignInRequiredError", "page_error", "render", "router", "templates",
           "web_user"]

router = APIRouter(include_in_schema=False, dependencies=[Depends(no_nul_query)])  # NUL: 422, not a 500

#: Cookie of the sign-in form's double-submit CSRF token (before there is a session).
LOGIN_CSRF = "shimmylab_login_csrf"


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
def login(request: Request, engine: EngineDep, api_key: str = Form(""), csrf_token: str = Form(""),
          next: str = Form("/runs")) -> Response:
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
def logout(request: Request, session: PageUser, csrf_token: str = Form("")) -> Response:
    """End the session: revoked on the server (a copy of the cookie stops working too) and the cookie cleared;
    needs the CSRF token."""
    check_form_csrf(session, csrf_token)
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


# ------------------------------------------------------------------------------------------- the pages, by area

for _area in (pages_runs, pages_calibrations, pages_jobs, pages_gears):
    router.include_router(_area.router)

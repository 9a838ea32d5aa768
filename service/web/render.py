"""What every dashboard page shares: the templates and their filters, the navigation, the signed-in user
dependency (:func:`web_user`, and its aliases :data:`PageUser`, :data:`PageUploader`, :data:`PageAdmin`),
:func:`render`, the CSRF check of a form, and the two exceptions the app turns into a redirect to the
sign-in page (:class:`SignInRequiredError`) or an HTML error page (:class:`PageError`)."""

from __future__ import annotations

import math
from datetime import datetime
from pathlib import Path
from typing import Annotated, Any

from fastapi import Depends, Request
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import HTMLResponse
from fastapi.templating import Jinja2Templates

from service.auth import has_role
from service.web.session import WebSession, csrf_ok, current_session

HERE = Path(__file__).resolve().parent
templates = Jinja2Templates(directory=str(HERE / "templates"))

#: The navigation: (key, path, text, the role it needs).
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


#: The signed-in dashboard user, of role reader or above (:func:`web_user`).
PageUser = Annotated[WebSession, Depends(web_user())]
#: The signed-in dashboard user, of role uploader or above.
PageUploader = Annotated[WebSession, Depends(web_user("uploader"))]
#: The signed-in dashboard user, of role admin.
PageAdmin = Annotated[WebSession, Depends(web_user("admin"))]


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


def check_form_csrf(session: WebSession, token: str | None) -> None:
    """403 (:class:`PageError`) unless ``token`` is the session's CSRF token."""
    if not csrf_ok(session, token):
        raise PageError(403, "The form's CSRF token is missing or wrong: reload the page and try again.")

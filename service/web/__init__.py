"""The lab dashboard: server-rendered pages at ``/`` next to the REST API under ``/api/v1``.

Technology: Jinja2 templates rendered by FastAPI, one small hand-written JavaScript file
(``static/app.js``: ``fetch`` + DOM, ``XMLHttpRequest`` for the upload's progress events) and Plotly.js for the
interactive plots, served from the file bundled with the installed ``plotly`` Python package
(``plotly/package_data/plotly.min.js``). Every asset comes from the app itself: no CDN (labs are often
offline) and no node build step. htmx was not used: the few live parts (upload progress, job polling,
prediction curves) need JSON from the API anyway, and a 200-line script is easier to audit than a
dependency.

The pages read through the same functions as the REST routes; the browser writes through the REST API
itself (``POST /api/v1/runs``, ``/calibrations``, ``/gears``, ``/predictions``) with the session cookie and
the ``X-CSRF-Token`` header standing in for the API key (:func:`service.web.session.session_key_info`), so
validation, roles and errors are the API's own.

    from service.web import install
    install(app)          # in service.app.create_app
"""

from __future__ import annotations

from fastapi import FastAPI, Request
from fastapi.responses import RedirectResponse, Response

from service.web.pages import PageError, SignInRequiredError, page_error, router

__all__ = ["install", "router"]


def install(app: FastAPI) -> None:
    """Mount the dashboard at ``/`` and redirect requests without a session to the sign-in page."""

    async def to_login(request: Request, exc: Exception) -> Response:
        from urllib.parse import urlencode

        assert isinstance(exc, SignInRequiredError)
        return RedirectResponse("/login?" + urlencode({"next": exc.next_url}), status_code=303)

    app.add_exception_handler(SignInRequiredError, to_login)
    app.add_exception_handler(PageError, page_error)
    app.include_router(router)

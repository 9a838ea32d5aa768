"""Sign-out revokes the dashboard session on the server: a copy of the cookie taken before sign-out opens no page
and gets no CSRF token afterwards -- in the same app, and in a new app on the same database with the same
secret (another process, or after a restart) -- on SQLite and PostgreSQL."""

from __future__ import annotations

import re

from fastapi.testclient import TestClient

from service.app import create_app
from service.web.session import COOKIE, SessionSigner, WebSettings
from tests.web.test_session import csrf_of, sign_in


def test_a_copied_cookie_stops_working_after_sign_out(make_app, engine, keys):
    secret = WebSettings(session_secret="x" * 64)
    app = make_app()
    app.state.session_signer = SessionSigner(secret)
    with TestClient(app, base_url="http://testserver") as c, TestClient(app, base_url="http://testserver") as thief:
        assert sign_in(c, keys["uploader"]).status_code == 303
        copied = c.cookies.get(COOKIE)
        thief.cookies.set(COOKIE, copied)
        assert thief.get("/upload", follow_redirects=False).status_code == 200      # the copy works before
        r = c.post("/logout", data={"csrf_token": csrf_of(c)}, follow_redirects=False)
        assert r.status_code == 303
        page = thief.get("/upload", follow_redirects=False)
        assert page.status_code in (302, 303, 307) and "/login" in page.headers["location"]
        assert not re.search(r'name="csrf-token" content="[^"]+"', thief.get("/runs").text)
    other = create_app(app.state.settings, engine=engine)  # another process / a restart: same secret, same db
    other.state.session_signer = SessionSigner(secret)
    with TestClient(other, base_url="http://testserver") as later:
        later.cookies.set(COOKIE, copied)
        page = later.get("/upload", follow_redirects=False)
        assert page.status_code in (302, 303, 307), page.status_code

"""Dashboard sessions without a browser (TestClient, SQLite): the cookie's attributes, expiry, forgery and
revocation, CSRF on forms and on the API's cookie alternative to the key, roles on pages and forms, and the
browser tests' CI rule."""

from __future__ import annotations

import re
import time

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import create_key, revoke_key
from service.db import make_engine
from service.gears import register_bundled
from service.migrate import upgrade
from service.settings import Settings
from service.web.session import COOKIE, SessionSigner, WebSettings, signer_of


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    url = f"sqlite:///{tmp_path_factory.mktemp('web') / 'web.db'}"
    upgrade(url)
    engine = make_engine(url)
    register_bundled(engine)
    keys = {role: create_key(engine, role=role) for role in ("reader", "uploader", "admin")}
    app = create_app(Settings(database_url=url, rate_limit_per_minute=0, api_key_cache_s=0.0,
                              read_requires_key=True), engine=engine)
    yield app, engine, keys
    engine.dispose()


def _client(app) -> TestClient:
    return TestClient(app, base_url="http://testserver")


def sign_in(client: TestClient, key: str):
    token = re.search(r'name="csrf_token" value="([^"]+)"', client.get("/login").text).group(1)
    return client.post("/login", data={"api_key": key, "csrf_token": token, "next": "/jobs"}, follow_redirects=False)


def csrf_of(client: TestClient, page: str = "/runs") -> str:
    return re.search(r'<meta name="csrf-token" content="([^"]+)"', client.get(page).text).group(1)


def test_sign_in_sets_a_strict_httponly_cookie_without_the_key(env):
    app, _, keys = env
    with _client(app) as c:
        r = sign_in(c, keys["uploader"].key)
        assert r.status_code == 303 and r.headers["location"] == "/jobs"
        cookie = r.headers["set-cookie"]
        assert cookie.startswith(f"{COOKIE}=") and "HttpOnly" in cookie and "SameSite=strict" in cookie.replace(
            "SameSite=Strict", "SameSite=strict")
        assert f"Max-Age={WebSettings().session_ttl_s}" in cookie and keys["uploader"].key not in cookie
        page = c.get("/runs")
        assert page.status_code == 200 and "uploader" in page.text and 'href="/upload"' in page.text


def test_wrong_key_and_missing_csrf_are_refused(env):
    app, _, _ = env
    with _client(app) as c:
        assert sign_in(c, "shm_not-a-key").status_code == 401
        assert COOKIE not in c.cookies
        assert c.post("/login", data={"api_key": "shm_x"}).status_code == 403  # no CSRF token


def test_pages_without_a_session_redirect_to_sign_in(env):
    app, _, _ = env
    with _client(app) as c:
        r = c.get("/calibrations?x=1", follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == "/login?next=%2Fcalibrations%3Fx%3D1"


def test_expired_forged_and_revoked_sessions_end(env):
    app, engine, _ = env
    key = create_key(engine, role="reader")
    with _client(app) as c:
        sign_in(c, key.key)
        signer: SessionSigner = signer_of(c)
        assert c.get("/runs", follow_redirects=False).status_code == 200
        c.cookies.set(COOKIE, signer.make(key.info, now=time.time() - WebSettings().session_ttl_s - 1))
        assert c.get("/runs", follow_redirects=False).status_code == 303  # expired
        good = signer.make(key.info)
        kid, exp, nonce, mac = good.split(".")
        c.cookies.set(COOKIE, f"{kid}.{int(exp) + 10**6}.{nonce}.{mac}")
        assert c.get("/runs", follow_redirects=False).status_code == 303  # forged expiry
        c.cookies.set(COOKIE, good)
        assert c.get("/runs", follow_redirects=False).status_code == 200
        revoke_key(engine, key.info.id)
        signer.forget(key.info.id)
        assert c.get("/runs", follow_redirects=False).status_code == 303  # revoked key
        assert c.get("/api/v1/runs").status_code == 401  # reads need a key here; the cookie is no longer one


def test_the_api_takes_the_session_with_its_csrf_header_and_enforces_roles(env):
    app, _, keys = env
    with _client(app) as c:
        sign_in(c, keys["reader"].key)
        assert c.get("/api/v1/runs").status_code == 200  # read_requires_key: the session stands in for the key
        r = c.post("/api/v1/calibrations", json={"gear": "bench-uav"})
        assert r.status_code == 403 and r.json()["error"]["code"] == "csrf_failed"
        r = c.post("/api/v1/calibrations", json={"gear": "bench-uav"}, headers={"X-CSRF-Token": csrf_of(c)})
        assert r.status_code == 403 and r.json()["error"]["code"] == "forbidden"  # a reader may not calibrate
        r = c.post("/api/v1/calibrations", json={"gear": "bench-uav"}, headers={"X-CSRF-Token": "0" * 40})
        assert r.json()["error"]["code"] == "csrf_failed"


def test_pages_and_forms_enforce_the_role(env):
    app, _, keys = env
    with _client(app) as c:
        sign_in(c, keys["reader"].key)
        r = c.get("/upload")
        assert r.status_code == 403 and "needs role uploader" in r.text and "<html" in r.text
        assert 'id="recalibrate"' not in c.get("/calibrations").text
        r = c.post("/jobs/schedules/bench-uav", data={"cron": "0 3 * * *", "csrf_token": csrf_of(c)})
        assert r.status_code == 403
    with _client(app) as c:
        sign_in(c, keys["admin"].key)
        assert 'id="recalibrate"' in c.get("/calibrations").text
        assert c.post("/jobs/schedules/bench-uav", data={"cron": "0 3 * * *"}).status_code == 403  # no token
        r = c.post("/jobs/schedules/bench-uav", data={"cron": "0 3 * * *", "enabled": "on",
                                                       "csrf_token": csrf_of(c)}, follow_redirects=False)
        assert r.status_code == 303 and "saved=bench-uav" in r.headers["location"]
        assert c.get("/api/v1/schedules/bench-uav").json()["cron"] == "0 3 * * *"
        assert c.post("/logout", data={"csrf_token": csrf_of(c)}, follow_redirects=False).status_code == 303
        assert c.get("/runs", follow_redirects=False).status_code == 303


def test_plotly_is_served_from_the_installed_package(env):
    app, _, _ = env
    with _client(app) as c:
        r = c.get("/static/plotly.min.js")
        assert r.status_code == 200 and r.headers["content-type"].startswith("text/javascript")
        assert b"plotly" in r.content[:2000].lower() and len(r.content) > 1_000_000


def test_browser_tests_fail_instead_of_skipping_on_ci(monkeypatch, tmp_path):
    from tests.web import conftest

    monkeypatch.setattr(conftest, "CHROMIUM", tmp_path / "no-chromium")
    monkeypatch.setenv("CI", "true")
    with pytest.raises(pytest.fail.Exception, match="cannot run on CI"):
        conftest._require_browser()
    monkeypatch.setenv("CI", "false")
    with pytest.raises(pytest.skip.Exception, match="browser tests skipped"):
        conftest._require_browser()

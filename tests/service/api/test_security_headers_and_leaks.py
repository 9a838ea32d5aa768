"""Headers and leaks: security headers on every response, offline docs, JSON CORS refusals,
no worker host or PID for non-admin readers of /jobs."""

from __future__ import annotations

import re
import socket

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from service import tables
from service.jobs.execute import default_worker_name
from tests.service.api_support import auth

sqlite_only = pytest.mark.parametrize("backend", ["sqlite"])  # headers and docs do not depend on the database


def _assert_security_headers(r) -> None:
    assert r.headers["x-content-type-options"] == "nosniff", r.url
    assert r.headers["x-frame-options"] == "DENY"
    assert r.headers["referrer-policy"] in ("no-referrer", "strict-origin-when-cross-origin")
    csp = r.headers["content-security-policy"]
    assert "frame-ancestors 'none'" in csp and "default-src 'self'" in csp


@sqlite_only
def test_security_headers_on_every_kind_of_response(client, keys):
    for r in (client.get("/health"), client.get("/api/v1/runs"), client.get("/api/v1/runs/999"),
              client.get("/api/v1/runs", params={"limit": 0}), client.post("/api/v1/runs"),
              client.get("/openapi.json"), client.get("/docs"), client.get("/no/such/route")):
        _assert_security_headers(r)


@sqlite_only
def test_the_docs_answer_head_as_they_answer_get(client):
    """A link checker or a load balancer's health probe sends HEAD: it got 405 on /docs and /redoc."""
    for page in ("/docs", "/redoc"):
        head = client.head(page)
        assert head.status_code == 200 and "text/html" in head.headers["content-type"] and not head.content


@sqlite_only
def test_docs_are_served_offline(client):
    for page in ("/docs", "/redoc"):
        r = client.get(page)
        assert r.status_code == 200 and "text/html" in r.headers["content-type"]
        refs = re.findall(r"""(?:src|href)\s*=\s*["']([^"']+)["']""", r.text) + re.findall(r"url:\s*'([^']+)'", r.text)
        assert refs, r.text
        external = [u for u in refs if re.match(r"(?i)^(https?:)?//", u)]
        assert not external, external
        assert not re.search(r"https?://(?!localhost|127\.0\.0\.1)[a-z0-9.-]+\.[a-z]{2,}/[^\s\"']*\.(js|css)", r.text)
        for ref in refs:
            if ref.startswith("/docs-static/"):
                asset = client.get(ref)
                assert asset.status_code == 200 and len(asset.content) > 1000, ref
                _assert_security_headers(asset)
    assert client.get("/docs-static/swagger-ui-bundle.js").status_code == 200
    assert client.get("/docs-static/redoc.standalone.js").status_code == 200


@sqlite_only
def test_disallowed_cors_preflight_is_a_json_error(make_app):
    with TestClient(make_app(cors_origins="http://lab.example")) as client:
        ok = client.options("/api/v1/runs", headers={"Origin": "http://lab.example",
                                                     "Access-Control-Request-Method": "GET"})
        assert ok.status_code == 200 and ok.headers["access-control-allow-origin"] == "http://lab.example"
        r = client.options("/api/v1/runs", headers={"Origin": "http://evil.example",
                                                    "Access-Control-Request-Method": "GET"})
        assert r.status_code == 400
        assert r.headers["content-type"].startswith("application/json")
        err = r.json()["error"]
        assert err["code"] == "cors_refused" and "origin" in err["message"].lower()
        _assert_security_headers(r)


def test_job_worker_host_and_pid_and_the_owner_key_for_admins_only(client, keys, engine):
    worker = default_worker_name("serve")
    with Session(engine) as session:
        job = tables.Job(kind="calibration", gear_name="bench-uav", status="running",
                         request={"gear": "bench-uav", "owner_key": 4321}, progress={"stage": "fit", "worker": worker})
        session.add(job)
        session.commit()
        job_id = job.id
    host = socket.gethostname()
    for headers in ({}, auth(keys["reader"]), auth(keys["uploader"])):
        for r in (client.get(f"/api/v1/jobs/{job_id}", headers=headers), client.get("/api/v1/jobs", headers=headers)):
            assert r.status_code == 200
            assert host not in r.text and worker not in r.text and "4321" not in r.text, r.text
    one = client.get(f"/api/v1/jobs/{job_id}").json()
    assert one["progress"]["worker"] == "serve" and one["request"] == {"gear": "bench-uav"}
    admin = client.get(f"/api/v1/jobs/{job_id}", headers=auth(keys["admin"])).json()
    assert admin["progress"]["worker"] == worker and admin["request"]["owner_key"] == 4321
    health = client.get("/health")
    assert host not in health.text and f":{__import__('os').getpid()}" not in health.text

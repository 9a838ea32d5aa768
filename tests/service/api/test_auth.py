"""API keys and access, on SQLite and PostgreSQL: 401 without / with an unknown or revoked key, 403 for a role
too low, reads open or keyed by the setting, the keys CLI, rate limits."""

from __future__ import annotations

import json
import re

import pytest
from fastapi.testclient import TestClient
from typer.testing import CliRunner

from service.auth import create_key, hash_key, list_keys, revoke_key, verify_key
from service.ratelimit import TokenBucketLimiter
from service.tables import ApiKey
from tests.service.api_support import META, auth

RUNS = "/api/v1/runs"


def _operations(app, methods):
    """(method, path) of the app's OpenAPI operations with these methods, path parameters filled with 1."""
    out = []
    for path, item in app.openapi()["paths"].items():
        for method in item:
            if method.upper() in methods:
                out.append((method.upper(), re.sub(r"\{[^}]+\}", "1", path)))
    return sorted(out)


#: Operations that read although they are not GETs (a batch of predictions), and open ones (liveness).
READ_POSTS = {("POST", "/api/v1/predictions")}
OPEN = ("/health", "/api/v1/health", "/api/v1/ping")


def _writes(app):
    return [op for op in _operations(app, {"POST", "PUT", "PATCH", "DELETE"}) if op not in READ_POSTS]


def _reads(app):
    return [op for op in _operations(app, {"GET", "POST"}) if (op[0] == "GET" or op in READ_POSTS)
            and op[1] not in OPEN]


def _code(response) -> str:
    return response.json()["error"]["code"]


def test_keys_are_stored_hashed(engine):
    created = create_key(engine, role="uploader", name="bench PC")
    assert re.fullmatch(r"shm_[A-Za-z0-9_-]{43}", created.key)
    from sqlalchemy.orm import Session

    with Session(engine) as s:
        row = s.get(ApiKey, created.info.id)
        assert row.key_sha256 == hash_key(created.key) and created.key not in (row.prefix, row.key_sha256, row.name)
        assert created.key.startswith(row.prefix) and len(row.prefix) == 12
    assert verify_key(engine, created.key).role == "uploader"
    assert verify_key(engine, created.key + "x") is None and verify_key(engine, "nope") is None
    revoke_key(engine, created.info.id)
    assert verify_key(engine, created.key) is None
    assert [k.active for k in list_keys(engine)] == [False]
    with pytest.raises(LookupError):
        revoke_key(engine, 9999)
    with pytest.raises(ValueError):
        create_key(engine, role="superuser")


def test_every_write_route_needs_a_key_of_the_right_role(app, client, keys):
    writes = _writes(app)
    assert ("POST", RUNS) in writes
    for method, path in writes:
        r = client.request(method, path)
        assert r.status_code == 401 and _code(r) == "unauthorized", (method, path, r.text)
        assert r.headers["www-authenticate"].startswith("Bearer")
        for bad in ({"X-API-Key": "shm_unknown"}, {"Authorization": "Bearer shm_unknown"}, {"X-API-Key": "x"}):
            r = client.request(method, path, headers=bad)
            assert r.status_code == 401 and _code(r) == "invalid_api_key", (method, path, bad, r.text)
        r = client.request(method, path, headers=auth(keys["reader"]))
        assert r.status_code == 403 and _code(r) == "forbidden", (method, path, r.text)


def test_upload_roles_and_revocation(client, keys, records, engine):
    path = records.uff58b()
    for role, status in (("reader", 403), ("uploader", 201), ("admin", 200)):
        with open(path, "rb") as fh:
            r = client.post(RUNS, files={"file": ("run.uff", fh)}, data=META, headers=auth(keys[role]))
        assert r.status_code == status, (role, r.text)
    uploader = next(k for k in list_keys(engine) if k.role == "uploader")
    revoke_key(engine, uploader.id)
    r = client.post(RUNS, files={"file": ("run.uff", path.read_bytes())}, data=META, headers=auth(keys["uploader"]))
    assert r.status_code == 401 and _code(r) == "invalid_api_key"


def test_reads_are_open_by_default(app, client, keys):
    for method, path in _reads(app):
        r = client.request(method, path)
        assert r.status_code not in (401, 403), (path, r.text)
    # a key that is given is checked even on an open read
    assert client.get(RUNS, headers={"X-API-Key": "shm_bogus"}).status_code == 401
    assert client.get(RUNS, headers=auth(keys["reader"])).status_code == 200


def test_reads_need_a_key_when_the_setting_says_so(make_app, keys):
    app = make_app(read_requires_key=True)
    reads = _reads(app)
    assert ("GET", RUNS) in reads and ("GET", f"{RUNS}/1/samples") in reads
    with TestClient(app) as client:
        for method, path in reads:
            r = client.request(method, path)
            assert r.status_code == 401 and _code(r) == "unauthorized", (path, r.text)
            for role in ("reader", "uploader", "admin"):
                r = client.request(method, path, headers=auth(keys[role]))
                assert r.status_code not in (401, 403), (path, role, r.text)
        assert client.get("/health").status_code in (200, 503)  # health stays open
        assert client.get("/docs").status_code == 200


def test_keys_cli(db_url, make_app, records):
    from service.cli import app as cli

    runner = CliRunner()
    out = runner.invoke(cli, ["keys", "create", "--role", "uploader", "--name", "rig 3", "--url", db_url, "--json"])
    assert out.exit_code == 0, out.output
    created = json.loads(out.stdout.strip().splitlines()[-1])
    assert created["role"] == "uploader" and created["name"] == "rig 3" and created["key"].startswith("shm_")
    human = runner.invoke(cli, ["keys", "create", "--role", "reader", "--url", db_url])
    assert human.exit_code == 0 and re.match(r"shm_\S{43}\n", human.stdout)
    listed = runner.invoke(cli, ["keys", "list", "--url", db_url, "--json"])
    rows = json.loads(listed.stdout)
    assert [r["role"] for r in rows] == ["uploader", "reader"] and all("key" not in r for r in rows)
    assert created["key"] not in listed.stdout
    with TestClient(make_app()) as client:
        r = client.post(RUNS, files={"file": ("run.uff", records.uff58b().read_bytes())}, data=META,
                        headers=auth(created["key"]))
        assert r.status_code == 201, r.text
        revoked = runner.invoke(cli, ["keys", "revoke", str(created["id"]), "--url", db_url])
        assert revoked.exit_code == 0 and "revoked key" in revoked.stdout
        r = client.get(RUNS, headers=auth(created["key"]))
        assert r.status_code == 401
    bad = runner.invoke(cli, ["keys", "create", "--role", "root", "--url", db_url])
    assert bad.exit_code != 0


def test_request_rate_limit(make_app, keys):
    with TestClient(make_app(rate_limit_per_minute=3)) as client:
        codes = [client.get(RUNS).status_code for _ in range(4)]
        assert codes == [200, 200, 200, 429]
        r = client.get(RUNS)
        assert _code(r) == "rate_limited" and int(r.headers["retry-after"]) >= 1
        assert client.get(RUNS, headers=auth(keys["reader"])).status_code == 200  # another client: its own bucket
        assert client.get("/health").status_code in (200, 503)  # not limited


def test_upload_rate_limit(make_app, keys, records):
    content = records.uff58b().read_bytes()
    with TestClient(make_app(upload_rate_limit_per_minute=2)) as client:
        codes = [client.post(RUNS, files={"file": ("run.uff", content)}, data=META,
                             headers=auth(keys["uploader"])).status_code for _ in range(3)]
        assert codes == [201, 200, 429]
        assert client.get(RUNS).status_code == 200


def test_token_bucket_refills():
    now = [0.0]
    bucket = TokenBucketLimiter(60, capacity=2, clock=lambda: now[0])
    assert [bucket.acquire("a") for _ in range(2)] == [0.0, 0.0]
    assert bucket.acquire("a") == pytest.approx(1.0)
    assert bucket.acquire("b") == 0.0
    now[0] = 1.0
    assert bucket.acquire("a") == 0.0 and bucket.acquire("a") > 0
    assert TokenBucketLimiter(0).acquire("a") == 0.0

"""The gear list is paged like the run list, gear writes are rate-limited per API key, and no list -- the API's,
the dashboard's prediction, map and upload forms -- derives anything from the gear files (no modes, no
stiffness curves), on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from calibration.gear import GEAR_DIR
from tests.service.api_support import auth
from tests.web.test_session import sign_in

BENCH = (GEAR_DIR / "bench-uav.toml").read_text()
TOML = {"Content-Type": "application/toml"}


def _named(name: str) -> bytes:
    return BENCH.replace('name = "bench-uav"', f'name = "{name}"', 1).encode()


def _register(c: TestClient, key: str, name: str) -> int:
    return c.post("/api/v1/gears", content=_named(name), headers={**TOML, **auth(key)}).status_code


def test_gear_list_is_paged_by_name(make_app, keys):
    with TestClient(make_app()) as c:
        names = [f"g-{i}" for i in (3, 1, 4, 0, 2)]
        assert [_register(c, keys["uploader"], n) for n in names] == [201] * 5
        first = c.get("/api/v1/gears", params={"limit": 2}).json()
        assert first["total"] == 5 and first["limit"] == 2 and first["offset"] == 0
        assert [g["name"] for g in first["items"]] == ["g-0", "g-1"]
        rest = c.get("/api/v1/gears", params={"limit": 2, "offset": 2}).json()["items"]
        last = c.get("/api/v1/gears", params={"limit": 2, "offset": 4}).json()["items"]
        assert [g["name"] for g in rest + last] == ["g-2", "g-3", "g-4"]
        assert c.get("/api/v1/gears", params={"offset": 5}).json() == {"total": 5, "limit": 100, "offset": 5,
                                                                         "items": []}
        assert c.get("/api/v1/gears").json()["limit"] == 100
        for bad in ({"limit": 0}, {"limit": 1001}, {"offset": -1}, {"offset": 2**31}, {"limit": "x"}):
            r = c.get("/api/v1/gears", params=bad)
            assert r.status_code == 422 and r.json()["error"]["field"] == next(iter(bad)), (bad, r.text)


def test_gear_writes_are_rate_limited_per_key(make_app, keys, engine):
    from service.auth import create_key

    other = create_key(engine, role="uploader", name="other uploader").key
    with TestClient(make_app(gear_rate_limit_per_minute=2)) as c:
        assert [_register(c, keys["uploader"], f"w-{i}") for i in range(2)] == [201, 201]
        r = c.post("/api/v1/gears", content=_named("w-2"), headers={**TOML, **auth(keys["uploader"])})
        assert r.status_code == 429 and r.json()["error"]["code"] == "rate_limited", r.text
        assert int(r.headers["Retry-After"]) >= 1 and "gear_rate_limit_per_minute" in r.json()["error"]["message"]
        assert c.get("/api/v1/gears").json()["total"] == 2  # the refused one is not stored
        assert _register(c, other, "w-3") == 201  # another key has its own bucket
        # deletes are gear writes too (the admin's own bucket)
        assert [c.delete(f"/api/v1/gears/w-{i}/versions/1", headers=auth(keys["admin"])).status_code
                for i in (0, 1, 3)] == [204, 204, 429]


def test_lists_and_forms_derive_nothing_from_the_gears(make_app, keys, monkeypatch):
    app = make_app()
    with TestClient(app, base_url="http://testserver") as c:
        assert [_register(c, keys["uploader"], f"f-{i}") for i in range(3)] == [201] * 3
        detail = c.get("/api/v1/gears/f-1").json()
        assert detail["derived"]["nominal_modes"]["modes"]  # the detail has them

        def refuse(*_a: object, **_k: object) -> None:
            raise AssertionError("a list derived a gear's quantities")

        monkeypatch.setattr("service.gears.describe.derived", refuse)
        monkeypatch.setattr("calibration.stability.modes", refuse)
        r = c.get("/api/v1/gears")
        assert r.status_code == 200 and r.json()["total"] == 3, r.text
        assert "derived" not in r.json()["items"][0]
        assert sign_in(c, keys["uploader"]).status_code == 303
        for page in ("/predictions", "/map", "/upload", "/gears", "/jobs", "/calibrations", "/runs"):
            r = c.get(page)
            assert r.status_code == 200, (page, r.text[:300])
            assert page in ("/jobs", "/calibrations", "/runs") or "f-2" in r.text, page
        # the forms still carry each gear's envelope and nominal values
        r = c.get("/predictions")
        assert '"f-0": {"envelope": {"strut_outer_length"' in r.text and '"L1": 0.17' in r.text


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_changed_version_is_shown_in_the_forms(make_app, keys):
    with TestClient(make_app(), base_url="http://testserver") as c:
        assert _register(c, keys["uploader"], "v-gear") == 201
        changed = _named("v-gear").replace(b"m_low = 1.3 ", b"m_low = 1.31 ", 1).replace(
            b"\nL1 = 0.17", b"\nL1 = 0.16", 1)
        sign_in(c, keys["uploader"])
        assert '"L1": 0.17' in c.get("/map").text
        r = c.post("/api/v1/gears", content=changed, headers={**TOML, **auth(keys["uploader"])})
        assert r.status_code == 201 and r.json()["version"] == 2, r.text
        assert '"L1": 0.16' in c.get("/map").text


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_the_dashboards_gear_list_is_paged(make_app, keys, monkeypatch):
    monkeypatch.setattr("service.web.pages_gears.GEARS_PER_PAGE", 2)
    with TestClient(make_app(), base_url="http://testserver") as c:
        assert [_register(c, keys["uploader"], f"p-{i}") for i in range(3)] == [201] * 3
        sign_in(c, keys["reader"])
        first, second = c.get("/gears").text, c.get("/gears?page=2").text
        assert "page 1 of 2 (3 gears)" in first and 'href="/gears/p-1"' in first and 'href="/gears/p-2"' not in first
        assert 'href="/gears/p-2"' in second and 'href="/gears/p-0"' not in second
        assert "page 2 of 2" in c.get("/gears?page=99").text
        assert c.get("/gears?page=0").status_code == 422

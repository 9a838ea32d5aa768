"""Schema equals validation: PUT /schedules refusals are the documented 422 JSON error, a
strict boolean, every field named as sent, and every timestamp in JSON RFC 3339 with an offset."""

from __future__ import annotations

import json
import re
from datetime import datetime
from typing import Any

import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from service import tables
from service.common import utcnow
from tests.service.api_support import META, auth

SCHEDULE = "/api/v1/schedules/bench-uav"
#: RFC 3339 date-time with a mandatory offset (``Z`` or ``+hh:mm``).
RFC3339 = re.compile(r"^\d{4}-\d{2}-\d{2}T\d{2}:\d{2}:\d{2}(\.\d+)?(Z|[+-]\d{2}:\d{2})$")
TIME_KEY = re.compile(r"(_at|_time|^at|^updated|^created)$")


@pytest.mark.parametrize("backend", ["sqlite"])  # request parsing does not depend on the database
def test_schedule_refusals_are_documented_json_422(client, keys):
    documented = client.get("/openapi.json").json()["paths"]["/api/v1/schedules/{gear}"]["put"]["responses"]
    assert "422" in documented and "400" not in documented
    admin = auth(keys["admin"])
    for content, ctype in ((b"not json", "application/json"), (b"not json", "text/plain"), (b"{", None),
                           (b"\xff\xfe\x00eR\x9b", "application/json"),  # not UTF-8: FastAPI's undocumented 400
                           (b"cron=1", "application/x-www-form-urlencoded")):
        headers = {**admin, **({"content-type": ctype} if ctype else {})}
        r = client.put(SCHEDULE, content=content, headers=headers)
        assert r.status_code == 422 and r.headers["content-type"].startswith("application/json"), (content, r.text)
        assert "error" in r.json()
    for enabled in (0, 1, "yes", "true", None):
        r = client.put(SCHEDULE, json={"cron": "0 3 * * *", "enabled": enabled}, headers=admin)
        assert r.status_code == 422 and r.json()["error"]["field"] == "enabled", (enabled, r.text)
    assert client.put(SCHEDULE, json={"cron": "0 3 * * *", "enabled": False}, headers=admin).status_code == 201


@pytest.mark.parametrize("backend", ["sqlite"])
def test_upload_refusals_name_the_field_sent(client, keys, records):
    for extra, field in (({"unit": "furlongs"}, "unit"), ({"sampling_rate": "1234.5"}, "sampling_rate"),
                         ({"direction": "zz"}, "direction")):
        with records.uff58b().open("rb") as fh:
            r = client.post("/api/v1/runs", files={"file": ("r.uff", fh)}, data={**META, **extra},
                            headers=auth(keys["uploader"]))
        assert r.status_code == 422, r.text
        err = r.json()["error"]
        assert err["field"] == field and "--" not in err["message"], (extra, err)


def _timestamps(doc: Any, path: str = "") -> list[tuple[str, Any]]:
    found = []
    if isinstance(doc, dict):
        for k, v in doc.items():
            if TIME_KEY.search(k) and (v is None or isinstance(v, str)):
                found.append((f"{path}.{k}", v))
            else:
                found += _timestamps(v, f"{path}.{k}")
    elif isinstance(doc, list):
        for i, v in enumerate(doc):
            found += _timestamps(v, f"{path}[{i}]")
    return found


def test_every_timestamp_in_json_is_rfc3339_with_offset(client, keys, records, engine, db_url):
    with records.uff58b().open("rb") as fh:
        run_id = client.post("/api/v1/runs", files={"file": ("r.uff", fh)}, data={**META, "start_time":
                             "2026-01-02T03:04:05"}, headers=auth(keys["uploader"])).json()["run_id"]
    assert client.post(f"/api/v1/runs/{run_id}/exclusion", json={"reason": "x"},
                       headers=auth(keys["uploader"])).status_code == 200
    assert client.put(SCHEDULE, json={"cron": "0 3 * * *"}, headers=auth(keys["admin"])).status_code in (200, 201)
    with Session(engine) as s:
        gear = s.scalars(select(tables.Gear)).first()
        now = utcnow()
        cal = tables.Calibration(gear_id=gear.id, gear_name=gear.name, gear_sha256=gear.sha256, status="failed",
                                 variant="paper", varied=["q"], method="least_squares", posterior=False, seed=0,
                                 feature_algorithm="x", options={}, inputs_sha256="0" * 64, parameters={},
                                 result={}, warnings=[], error="diverged", code_version="t", wall_time=0.0,
                                 trigger="test", started_at=now)
        s.add(cal)
        s.flush()
        s.add(tables.Job(kind="calibration", gear_name=gear.name, status="failed", request={"gear": gear.name},
                         calibration_id=cal.id, progress={"updated_at": now.isoformat()}, started_at=now,
                         finished_at=now))
        s.commit()
        cal_id = cal.id
    docs = {}
    for url in ("/api/v1/runs", f"/api/v1/runs/{run_id}", "/api/v1/calibrations", f"/api/v1/calibrations/{cal_id}",
                "/api/v1/jobs", "/api/v1/schedules", SCHEDULE):
        r = client.get(url, headers=auth(keys["admin"]))
        assert r.status_code == 200, (url, r.text)
        docs[url] = r.json()
    from typer.testing import CliRunner

    from service.cli import app as cli_app

    out = CliRunner().invoke(cli_app, ["keys", "list", "--json", "--url", db_url])
    assert out.exit_code == 0, out.stdout
    docs["shimmylab keys list --json"] = json.loads(out.stdout)
    seen = set()
    for where, doc in docs.items():
        for path, value in _timestamps(doc):
            if value is None:
                continue
            seen.add(path.rsplit(".", 1)[-1])
            assert RFC3339.match(value), (where, path, value)
            assert datetime.fromisoformat(value.replace("Z", "+00:00")).utcoffset() is not None
    for key in ("created_at", "start_time", "at", "updated_at", "started_at", "finished_at"):
        assert key in seen, (key, seen)


@pytest.mark.parametrize("backend", ["sqlite"])
def test_a_repeated_query_parameter_is_refused_on_every_route(client, keys):
    """Every operation's query parameters, from the OpenAPI document: given twice, 422 naming the parameter
    (``GET /calibrations?gear=a&gear=b`` answered 200, found by bench_schemathesis.py)."""
    spec = client.get("/openapi.json").json()
    checked = 0
    for route, ops in spec["paths"].items():
        for method, op in ops.items():
            for p in op.get("parameters", []):
                if p["in"] != "query":
                    continue
                url = re.sub(r"\{(\w+)\}", lambda m: "bench-uav" if m.group(1) in ("gear", "name") else "1", route)
                r = client.request(method.upper(), url, params=[(p["name"], "1"), (p["name"], "2")],
                                   headers=auth(keys["admin"]))
                assert r.status_code == 422 and r.json()["error"]["field"] == p["name"], (method, route, r.text)
                checked += 1
    assert checked >= 20

"""Every ID in a path, query or body is validated to the column range: out-of-range ids
answer 404 or 422, never 500 -- on SQLite and PostgreSQL. The routes and their ID parameters are read from the
app's OpenAPI document, so a new route is swept without an edit here."""

from __future__ import annotations

import re
from typing import Any

from fastapi.testclient import TestClient

from tests.service.api_support import auth

#: 0, -1, 2^31 (one past the 32-bit columns), 2^63 (one past BIGINT / SQLite's integers), 10^30.
BAD_IDS = (0, -1, 2**31, 2**63, 10**30)
#: Valid values of the other (non-ID) parameters a route needs.
SAMPLE = {"gear": "bench-uav", "name": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0}
SAMPLE_BODIES = {
    "CalibrationRequest": {"gear": "bench-uav"},
    "PredictionBatchIn": {"gear": "bench-uav", "conditions": [{"strut_outer_length": 0.14, "speed": 10.0}]},
    "ExclusionIn": {"reason": "sweep"},
    "ScheduleIn": {"cron": "0 3 * * *"},
}


def is_id(name: str) -> bool:
    """An ID parameter or field: ``id``, ``*_id``, ``version``, ``calibration``, ``runs``."""
    return name in ("id", "version", "calibration", "runs") or name.endswith("_id")


def _schema_of(spec: dict[str, Any], op: dict[str, Any]) -> tuple[str | None, dict[str, Any]]:
    content = op.get("requestBody", {}).get("content", {}).get("application/json")
    ref = (content or {}).get("schema", {}).get("$ref")
    if ref is None:
        return None, {}
    name = ref.rsplit("/", 1)[-1]
    return name, spec["components"]["schemas"][name]


def id_probes(spec: dict[str, Any]) -> list[tuple[str, str, str, dict[str, Any]]]:
    """``(method, route, where the ID is, request kwargs)`` for every ID of every operation and every bad value."""
    probes = []
    for route, ops in spec["paths"].items():
        for method, op in ops.items():
            params = op.get("parameters", [])
            path_vals = {p["name"]: SAMPLE.get(p["name"], 1) for p in params if p["in"] == "path"}
            query = {p["name"]: SAMPLE[p["name"]] for p in params
                     if p["in"] == "query" and p.get("required") and p["name"] in SAMPLE}
            body_name, body_schema = _schema_of(spec, op)
            body = SAMPLE_BODIES.get(body_name or "", None)
            for p in params:
                if not is_id(p["name"]) or p["in"] not in ("path", "query"):
                    continue
                for v in BAD_IDS:
                    if p["in"] == "path":
                        url = _url(route, {**path_vals, p["name"]: v})
                        probes.append((method, route, f"path {p['name']}={v}", {"url": url, "params": query,
                                                                               "json": body}))
                    else:
                        probes.append((method, route, f"query {p['name']}={v}", {
                            "url": _url(route, path_vals), "params": {**query, p["name"]: str(v)}, "json": body}))
            for field, prop in body_schema.get("properties", {}).items():
                if not is_id(field):
                    continue
                is_list = prop.get("type") == "array" or any(o.get("type") == "array" for o in prop.get("anyOf", []))
                for v in BAD_IDS:
                    for value in ([v], [str(v)]) if is_list else (v, str(v)):
                        probes.append((method, route, f"body {field}={value!r}", {
                            "url": _url(route, path_vals), "params": query, "json": {**(body or {}), field: value}}))
    return probes


def _url(route: str, values: dict[str, Any]) -> str:
    return re.sub(r"\{(\w+)\}", lambda m: str(values[m.group(1)]), route)


def test_the_sweep_covers_the_known_id_parameters(app):
    where = {(m, r, w.split("=")[0]) for m, r, w, _ in id_probes(app.openapi())}
    for expected in (("get", "/api/v1/runs/{run_id}", "path run_id"), ("get", "/api/v1/jobs/{job_id}", "path job_id"),
                     ("get", "/api/v1/calibrations/{calibration_id}", "path calibration_id"),
                     ("get", "/api/v1/predictions", "query calibration"),
                     ("get", "/api/v1/stability-map", "query calibration"),
                     ("post", "/api/v1/calibrations", "body runs"), ("post", "/api/v1/predictions", "body calibration"),
                     ("post", "/api/v1/runs/{run_id}/exclusion", "path run_id")):
        assert expected in where, expected


def test_out_of_range_ids_answer_404_or_422(app, keys):
    probes = id_probes(app.openapi())
    bad = []
    with TestClient(app, raise_server_exceptions=False) as client:
        for method, route, where, kw in probes:
            json_body = kw["json"] if method in ("post", "put", "patch") else None
            r = client.request(method.upper(), kw["url"], params=kw["params"], json=json_body,
                               headers=auth(keys["admin"]))
            if r.status_code not in (404, 422):
                bad.append(f"{method.upper()} {route} {where}: {r.status_code} {r.text[:200]}")
    assert not bad, "\n".join(bad)

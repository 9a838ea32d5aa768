"""Property-based tests of the REST API from its OpenAPI schema (schemathesis), on SQLite and PostgreSQL.

Every GET operation and ``POST /runs`` (with an admin key) gets a bounded number of generated requests
(:data:`MAX_EXAMPLES` requests that fit the schema and as many that violate it); no response may be a
5xx, and every response must match the schema (status documented, content type and body conforming);
requests that violate the schema must be refused with a 4xx.
"""

from __future__ import annotations

import collections

import hypothesis
import schemathesis
from hypothesis import HealthCheck, Phase, given
from schemathesis.generation.modes import GenerationMode
from schemathesis.specs.openapi import checks as oa_checks
from sqlalchemy.orm import Session

from service import tables
from tests.service.api_support import META, auth

#: Generated requests per operation and generation mode.
MAX_EXAMPLES = 5  # per operation; benchmarks/bench_schemathesis.py runs the long fuzz
CHECKS = [schemathesis.checks.not_a_server_error, oa_checks.status_code_conformance,
          oa_checks.content_type_conformance, oa_checks.response_schema_conformance,
          oa_checks.negative_data_rejection]


def _selected(operation) -> bool:
    return operation.method.upper() == "GET" or (operation.method.upper(), operation.path) == ("POST", "/api/v1/runs")


def test_openapi_is_served_with_docs(client):
    spec = client.get("/openapi.json").json()
    assert spec["info"]["title"] == "shimmylab"
    paths = spec["paths"]
    for path in ("/api/v1/runs", "/api/v1/runs/{run_id}", "/api/v1/runs/{run_id}/spectrum",
                 "/api/v1/runs/{run_id}/samples", "/health", "/api/v1/health"):
        assert path in paths, path
    body = paths["/api/v1/runs"]["post"]["requestBody"]["content"]["multipart/form-data"]["schema"]
    assert {"file", "gear", "strut_outer_length", "speed"} <= set(body["required"])
    assert "[m/s]" in body["properties"]["speed"]["description"]
    assert client.get("/docs").status_code == 200


def _fuzz(operation, mode: GenerationMode, headers: dict[str, str], statuses: collections.Counter) -> str | None:
    @given(case=operation.as_strategy(mode))
    @hypothesis.settings(max_examples=MAX_EXAMPLES, deadline=None, database=None, derandomize=True,
                         phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    def run(case) -> None:
        response = case.call_and_validate(headers=headers, checks=CHECKS)
        statuses[response.status_code] += 1

    try:
        run()
    except hypothesis.errors.Unsatisfiable:  # nothing to negate (an operation without parameters)
        return None
    except Exception as exc:  # collect every operation's failure, report them together
        return f"{operation.method.upper()} {operation.path} ({mode}): {exc}"
    return None


def test_schemathesis_no_server_errors(app, client, keys, records, engine):
    if engine.dialect.name == "postgresql":  # /health is 503 without a recent worker heartbeat
        with Session(engine) as s, s.begin():
            s.merge(tables.Worker(name="schemathesis", seen_at=tables.utcnow()))
    with open(records.uff58b(), "rb") as fh:  # one run, so that some generated ids exist
        assert client.post("/api/v1/runs", files={"file": ("run.uff", fh)}, data=META,
                           headers=auth(keys["uploader"])).status_code == 201
    schema = schemathesis.openapi.from_asgi("/openapi.json", app)
    headers = auth(keys["admin"])
    failures: list[str] = []
    tested: dict[str, collections.Counter] = {}
    for result in schema.get_all_operations():
        operation = result.ok()
        if not _selected(operation):
            continue
        statuses = tested.setdefault(f"{operation.method.upper()} {operation.path}", collections.Counter())
        for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
            failure = _fuzz(operation, mode, headers, statuses)
            if failure:
                failures.append(failure)
    print("\n".join(f"{op}: {dict(c)}" for op, c in tested.items()))
    assert "POST /api/v1/runs" in tested and "GET /api/v1/runs/{run_id}/samples" in tested
    assert not any(code >= 500 for c in tested.values() for code in c)
    assert not failures, "\n\n".join(failures)

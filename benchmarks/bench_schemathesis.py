"""Benchmark: schemathesis against the app on SQLite with at least 2000 generated requests.

    .venv/bin/python benchmarks/bench_schemathesis.py [--examples 60] [--min-cases 2000]

Builds the app (``service.app.create_app``) on a fresh, migrated SQLite file with one uploaded run (so that
some generated ids exist) and an admin key, then runs schemathesis (``from_asgi``, in process) over every GET
operation, ``POST /runs``, ``POST`` / ``DELETE /runs/{run_id}/exclusion`` and ``PUT /schedules/{gear}``: for each,
``--examples`` requests that fit the schema (positive) and as many that violate it (negative), with the checks
of ``tests/service/api/test_schema.py``: no server error (5xx), status code, content type and response body
conforming to the schema, and negative data refused. ``POST /calibrations`` and ``POST /predictions`` are left
out (they start jobs / whole batches of model computations; tests/service/api/test_ids.py and the prediction
tests cover them).

Prints the cases by operation and status, the total, the server errors and the schema-conformance findings,
and exits 1 when there are fewer than ``--min-cases`` cases or any finding.
"""

from __future__ import annotations

import argparse
import collections
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

import hypothesis  # noqa: E402
import schemathesis  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402
from hypothesis import HealthCheck, Phase, given  # noqa: E402
from schemathesis.generation.modes import GenerationMode  # noqa: E402
from schemathesis.specs.openapi import checks as oa_checks  # noqa: E402

from calibration.gear import load_gear  # noqa: E402
from calibration.synth import synth_record  # noqa: E402
from service.app import create_app  # noqa: E402
from service.auth import create_key  # noqa: E402
from service.bench_data import write_uff58b  # noqa: E402
from service.db import make_engine  # noqa: E402
from service.migrate import upgrade  # noqa: E402
from service.settings import Settings  # noqa: E402

CHECKS = [schemathesis.checks.not_a_server_error, oa_checks.status_code_conformance,
          oa_checks.content_type_conformance, oa_checks.response_schema_conformance,
          oa_checks.negative_data_rejection]
EXTRA = {("POST", "/api/v1/runs"), ("POST", "/api/v1/runs/{run_id}/exclusion"),
         ("DELETE", "/api/v1/runs/{run_id}/exclusion"), ("PUT", "/api/v1/schedules/{gear}")}


def selected(method: str, path: str) -> bool:
    """GET operations and :data:`EXTRA`."""
    return method == "GET" or (method, path) in EXTRA


def fuzz(operation, mode: GenerationMode, headers: dict[str, str], examples: int,
         statuses: collections.Counter) -> list[str]:
    """Run one operation in one mode; the findings (failed checks) as text."""
    findings: list[str] = []

    @given(case=operation.as_strategy(mode))
    @hypothesis.settings(max_examples=examples, deadline=None, database=None, derandomize=True,
                         phases=[Phase.explicit, Phase.generate], suppress_health_check=list(HealthCheck))
    def run(case) -> None:
        response = case.call(headers=headers)
        statuses[response.status_code] += 1
        try:
            case.validate_response(response, checks=CHECKS)
        except (Exception, BaseExceptionGroup) as exc:  # noqa: BLE001 - every failed check is a finding; go on
            findings.append(f"{operation.method.upper()} {operation.path} ({mode.value}): {str(exc)[:400]}")

    try:
        run()
    except hypothesis.errors.Unsatisfiable:  # nothing to negate (an operation without parameters)
        pass
    return findings


def main() -> int:
    """Run the benchmark; 0 when there are enough cases and no finding."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--examples", type=int, default=60, help="requests per operation and mode")
    ap.add_argument("--min-cases", type=int, default=2000, help="fewest cases for a valid run")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'schemathesis.db'}"
        upgrade(url)
        engine = make_engine(url)
        settings = Settings(database_url=url, upload_rate_limit_per_minute=0, rate_limit_per_minute=0,
                            expensive_rate_limit_per_minute=0, api_key_cache_s=0.0, max_upload_bytes=2 * 1024 * 1024)
        app = create_app(settings, engine=engine)
        admin = {"X-API-Key": create_key(engine, role="admin", name="schemathesis").key}
        samples, _ = synth_record(load_gear("bench-uav"), 0.14, 10.0, fs=2000.0, duration=35.0, seed=1)
        record = Path(tmp) / "run.uff"
        write_uff58b(record, samples, 2000.0)
        with TestClient(app) as client:  # runs the lifespan (engine state, key cache, job dispatcher)
            with open(record, "rb") as fh:
                r = client.post("/api/v1/runs", files={"file": ("run.uff", fh)},
                                data={"gear": "bench-uav", "strut_outer_length": "0.14", "speed": "10"}, headers=admin)
                assert r.status_code == 201, r.text
            schema = schemathesis.openapi.from_asgi("/openapi.json", app)
            tested: dict[str, collections.Counter] = {}
            findings: list[str] = []
            t0 = time.perf_counter()
            for result in schema.get_all_operations():
                operation = result.ok()
                if not selected(operation.method.upper(), operation.path):
                    continue
                statuses = tested.setdefault(f"{operation.method.upper()} {operation.path}", collections.Counter())
                for mode in (GenerationMode.POSITIVE, GenerationMode.NEGATIVE):
                    findings += fuzz(operation, mode, admin, args.examples, statuses)
            wall = time.perf_counter() - t0
        engine.dispose()
    total = sum(sum(c.values()) for c in tested.values())
    server_errors = sum(n for c in tested.values() for code, n in c.items() if code >= 500)
    for op, c in tested.items():
        print(f"{op}: {sum(c.values())} cases {dict(sorted(c.items()))}")
    print(f"\n{total} cases over {len(tested)} operations in {wall:.0f} s (SQLite); server errors: {server_errors}; "
          f"schema-conformance findings: {len(findings)}")
    for f in findings[:20]:
        print("  -", f)
    return 0 if total >= args.min_cases and not findings and not server_errors else 1


if __name__ == "__main__":
    raise SystemExit(main())

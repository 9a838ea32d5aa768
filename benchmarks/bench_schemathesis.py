"""Benchmark: schemathesis (its own command line, every check) against a live server, at least 5,000 cases.

    .venv/bin/python benchmarks/bench_schemathesis.py [--max-examples 200] [--min-cases 5000] [--backend sqlite]

Builds a fresh, migrated database (SQLite, or a scratch PostgreSQL database with ``--backend postgresql``) with
one uploaded run and one calibration (so that generated ids sometimes exist) and an admin key, serves the app
under uvicorn on a free loopback port (a real HTTP server, in a thread of this process), then runs
``schemathesis run http://.../openapi.json --checks all`` over every operation but ``POST /calibrations`` (each
case starts a fit: the queue bound answers most of them 429, but the fits that start take the machine) with
the admin key, all phases (examples, coverage, fuzzing, stateful), ``--max-examples`` per operation, a fixed
seed. Prints the cases, the responses by status class, the server errors (5xx) and the failed checks by code
(ST2xx: conformance; ST401: an operation that should require a key; ...), and exits 1 when there are fewer than
``--min-cases`` cases, any 5xx or any failed check.

Server settings: the prediction and map computations keep their default time budget (a 503 ``over_budget``
is a server error here; a response may take that budget plus 15 s, ``--max-response-time``); no general, upload
or gear rate limit (the fuzzer would mostly measure 429s); the admin key lifts the expensive-read limit, as
any key does.
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import uvicorn  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402

from calibration.gear import load_gear  # noqa: E402
from calibration.synth import synth_record  # noqa: E402
from service.app import create_app  # noqa: E402
from service.auth import create_key  # noqa: E402
from service.bench_data import write_uff58b  # noqa: E402
from service.db import make_engine  # noqa: E402
from service.migrate import upgrade  # noqa: E402
from service.settings import Settings  # noqa: E402

#: Operations left out, with why.
EXCLUDED = {"POST /api/v1/calibrations": "each accepted case starts a calibration fit (minutes of CPU)"}
SCHEMATHESIS = str(Path(sys.executable).with_name("schemathesis"))


def free_port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def seed_data(engine, settings: Settings, tmp: Path) -> str:
    """One run (bench gear, L1 = 0.14 m) and an admin key; the key."""
    admin = create_key(engine, role="admin", name="schemathesis").key
    samples, _ = synth_record(load_gear("bench-uav"), 0.14, 10.0, fs=2000.0, duration=35.0, seed=1)
    record = tmp / "run.uff"
    write_uff58b(record, samples, 2000.0)
    app = create_app(settings, engine=engine)
    with TestClient(app) as client, open(record, "rb") as fh:
        r = client.post("/api/v1/runs", files={"file": ("run.uff", fh)},
                        data={"gear": "bench-uav", "strut_outer_length": "0.14", "speed": "10"},
                        headers={"X-API-Key": admin})
        assert r.status_code == 201, r.text
    return admin


def serve(settings: Settings, engine) -> tuple[uvicorn.Server, threading.Thread, str]:
    port = free_port()
    config = uvicorn.Config(create_app(settings, engine=engine), host="127.0.0.1", port=port, log_level="error",
                            lifespan="on", proxy_headers=False)
    server = uvicorn.Server(config)
    thread = threading.Thread(target=server.run, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30
    while not server.started:
        if time.monotonic() > deadline or not thread.is_alive():
            raise RuntimeError("uvicorn did not start")
        time.sleep(0.05)
    return server, thread, f"http://127.0.0.1:{port}"


def summarise(ndjson: Path) -> tuple[int, collections.Counter, collections.Counter, list[str]]:
    """(cases, responses by status, failures by code, one line per distinct failure or schemathesis error) from
    the NDJSON events."""
    statuses: collections.Counter = collections.Counter()
    errors: collections.Counter = collections.Counter()
    codes: collections.Counter = collections.Counter()
    seen: dict[tuple[str, str, str], str] = {}
    cases = 0
    for line in ndjson.read_text().splitlines():
        event = json.loads(line)
        (kind, body), = event.items() if len(event) == 1 else (("", {}),)
        if kind == "NonFatalError":  # an error of schemathesis itself (the client), not a response
            value = body.get("value") or {}
            errors[f"{body.get('label')}: {value.get('type')}: {str(value.get('message'))[:120]}"] += 1
        if kind != "ScenarioFinished":
            continue
        recorder = body.get("recorder") or {}
        cases += len(recorder.get("cases") or {})
        for interaction in (recorder.get("interactions") or {}).values():
            response = interaction.get("response") or {}
            if response.get("status_code") is not None:
                statuses[int(response["status_code"])] += 1
        for check_list in (recorder.get("checks") or {}).values():
            for check in check_list:
                if str(check.get("status", "")).lower() != "failure":
                    continue
                failure = check.get("failure_info") or {}
                info = failure.get("failure") or {}
                code = info.get("code") or check.get("name", "?")
                codes[code] += 1
                key = (code, info.get("operation", ""), info.get("title", ""))
                seen.setdefault(key, (info.get("message") or "").splitlines()[0][:160] if info.get("message") else "")
    lines = [f"{c} {op}: {title} -- {msg}" for (c, op, title), msg in sorted(seen.items())]
    lines += [f"schemathesis error (client side, x{n}) {text}" for text, n in sorted(errors.items())]
    return cases, statuses, codes, lines


def main() -> int:
    """Run the benchmark; 0 when there are enough cases, no 5xx and no failed check."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--max-examples", type=int, default=200, help="cases per operation and phase")
    ap.add_argument("--min-cases", type=int, default=5000, help="fewest cases for a valid run")
    ap.add_argument("--backend", choices=("sqlite", "postgresql"), default="sqlite")
    ap.add_argument("--workers", default="2", help="schemathesis workers")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--keep", type=Path, default=None, help="keep the NDJSON report here")
    args = ap.parse_args()
    from _scratch_db import scratch_postgres

    with tempfile.TemporaryDirectory() as tmp_name, \
            scratch_postgres() if args.backend == "postgresql" else contextlib.nullcontext() as pg_url:
        tmp = Path(tmp_name)
        url = pg_url if args.backend == "postgresql" else f"sqlite:///{tmp / 'schemathesis.db'}"
        if url is None:
            return 1
        upgrade(url)
        engine = make_engine(url)
        settings = Settings(database_url=url, upload_rate_limit_per_minute=0, rate_limit_per_minute=0,
                            gear_rate_limit_per_minute=0, api_key_cache_s=5.0, max_upload_bytes=2 * 1024 * 1024)
        admin = seed_data(engine, settings, tmp)
        if args.backend == "postgresql":  # /health answers 503 without a worker heartbeat: one beat per 10 s
            from service.jobs.execute import heartbeat

            beating = threading.Event()

            def beat() -> None:
                while not beating.wait(10):
                    heartbeat(engine, "bench-schemathesis")
            heartbeat(engine, "bench-schemathesis")
            threading.Thread(target=beat, daemon=True).start()
        server, thread, base = serve(settings, engine)
        ndjson = args.keep or tmp / "events.ndjson"
        command = [SCHEMATHESIS, "--config-file", str(ROOT / "benchmarks" / "schemathesis.toml"), "run",
                   f"{base}/openapi.json", "--checks", "all", "-H", f"X-API-Key: {admin}",
                   "--max-examples", str(args.max_examples), "--seed", str(args.seed), "--workers", args.workers,
                   "--report", "ndjson", "--report-ndjson-path", str(ndjson), "--no-shrink",
                   "--suppress-health-check", "all", "--request-timeout", "60", "--output-truncate", "true",
                   "--max-response-time", str(settings.compute_time_budget_s + 15)]
        for op in EXCLUDED:
            method, path = op.split(" ", 1)
            command += ["--exclude-operation-id", _operation_id(base, method, path)]
        t0 = time.perf_counter()
        proc = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "NO_COLOR": "1"}, cwd=tmp)
        wall = time.perf_counter() - t0
        server.should_exit = True
        thread.join(30)
        engine.dispose()
        cases, statuses, codes, lines = summarise(ndjson)
    tail = "\n".join(proc.stdout.strip().splitlines()[-12:])
    print(tail)
    by_class = collections.Counter()
    for status, n in statuses.items():
        by_class[f"{status // 100}xx"] += n
    server_errors = sum(n for s, n in statuses.items() if s >= 500)
    print(f"\n{cases} cases ({sum(statuses.values())} requests) in {wall:.0f} s on {args.backend}; responses "
          f"{dict(sorted(by_class.items()))}; by status {dict(sorted(statuses.items()))}")
    print(f"server errors (5xx): {server_errors}; failed checks by code: {dict(sorted(codes.items())) or 'none'}")
    print("left out: " + "; ".join(f"{k} ({v})" for k, v in EXCLUDED.items()))
    for line in lines[:40]:
        print("  -", line)
    ok = cases >= args.min_cases and not server_errors and not codes
    return 0 if ok else 1


def _operation_id(base: str, method: str, path: str) -> str:
    import httpx

    spec = httpx.get(f"{base}/openapi.json", timeout=30).json()
    return spec["paths"][path][method.lower()]["operationId"]


if __name__ == "__main__":
    raise SystemExit(main())

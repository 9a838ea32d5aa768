"""``shimmylab serve`` and ``shimmylab worker`` as subprocesses: the first-start bootstrap on an empty SQLite
database (12 runs, one calibration, an admin key) and a second start that does nothing new; the exact
commands of ``docker-compose.yml`` against PostgreSQL (``db upgrade``, ``serve --no-bootstrap``, ``worker``)
answering ``/health`` and running a job."""

from __future__ import annotations

import os
import re
import signal
import subprocess
import time

import httpx
import pytest
from sqlalchemy import func, select

from service import tables
from service.db import make_engine, session_scope
from service.migrate import head
from tests.service.jobs_support import (
    FAST_VARY,
    ROOT,
    SHIMMYLAB,
    Proc,
    auth,
    free_port,
    ingest_labels,
    wait_http,
    worker_env,
)


def _counts(url: str) -> dict[str, int]:
    engine = make_engine(url)
    try:
        with session_scope(engine) as s:
            return {name: s.scalar(select(func.count()).select_from(t)) for name, t in (
                ("runs", tables.Run), ("calibrations", tables.Calibration), ("jobs", tables.Job),
                ("admin_keys", select(tables.ApiKey).where(tables.ApiKey.role == "admin").subquery()))}
    finally:
        engine.dispose()


@pytest.mark.slow
def test_serve_bootstraps_an_empty_database_once(tmp_path):
    url = f"sqlite:///{tmp_path / 'var' / 'serve.db'}"
    port = free_port()
    env = {"SHIMMYLAB_DATABASE_URL": url}
    first = Proc(["serve", "--port", str(port)], env, tmp_path, "serve-1")
    try:
        wait_http(f"http://127.0.0.1:{port}/health", first, timeout=120)
        out, err = first.output()
        assert f"API docs: http://127.0.0.1:{port}/docs" in out
        key = re.search(r"first admin API key \(shown once; keep it\): (shm_\S+)", out)
        assert key, out
        assert "ingested 12 runs" in err and re.search(r"calibration 1 succeeded", err), err
        assert "[12/12]" in err and "calibrating" in err
        assert _counts(url) == {"runs": 12, "calibrations": 1, "jobs": 1, "admin_keys": 1}
        base = f"http://127.0.0.1:{port}/api/v1"
        pred = httpx.get(f"{base}/predictions", params={"gear": "bench-uav", "strut_outer_length": 0.125, "speed": 12},
                         timeout=60).json()
        assert pred["calibration_id"] == 1 and pred["predicted"]["frequency_std"] > 0
        r = httpx.put(f"{base}/schedules/bench-uav", json={"cron": "0 3 * * *"}, headers=auth(key.group(1)))
        assert r.status_code == 201, r.text  # the printed key is an admin key
        assert httpx.get(f"http://127.0.0.1:{port}/docs").status_code == 200
        deadline = time.monotonic() + 120
        while "warm-up:" not in first.output()[1] and time.monotonic() < deadline:
            time.sleep(0.5)
        assert re.search(r"warm-up: prediction kernels ready in [\d.]+ s", first.output()[1]), first.output()[1]
    finally:
        assert _stopped(first)
    second = Proc(["serve", "--port", str(port)], env, tmp_path, "serve-2")
    try:
        wait_http(f"http://127.0.0.1:{port}/health", second, timeout=60)
        out, err = second.output()
        assert "first admin API key" not in out and "shimmylab keys list" in out
        assert "nothing ingested" in err and "has calibration 1: none made" in err
        assert _counts(url) == {"runs": 12, "calibrations": 1, "jobs": 1, "admin_keys": 1}
    finally:
        assert _stopped(second)


def test_worker_refuses_sqlite(tmp_path):
    r = subprocess.run([SHIMMYLAB, "worker", "--url", f"sqlite:///{tmp_path / 'w.db'}"], capture_output=True,
                       text=True, timeout=60)
    assert r.returncode == 2 and "in-process" in r.stderr


def _stopped(proc: Proc) -> bool:
    """SIGTERM: uvicorn shuts down gracefully, then re-raises the signal (exit status -SIGTERM)."""
    code = proc.stop()
    return code in (0, -signal.SIGTERM) and "Application shutdown complete" in proc.output()[1]


def _compose() -> dict:
    yaml = pytest.importorskip("yaml")
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def _command(service: dict) -> list[str]:
    cmd = service["command"]
    return cmd if isinstance(cmd, list) else ["sh", "-c", cmd]


def test_compose_file_runs_the_tested_commands():
    """The compose file's commands are the ones the next test runs (keep them in step)."""
    spec = _compose()["services"]
    assert {"db", "api", "worker"} <= set(spec)
    assert "healthcheck" in spec["db"] and "pg_isready" in str(spec["db"]["healthcheck"]["test"])
    api = " ".join(_command(spec["api"]))
    assert "shimmylab db upgrade" in api and "shimmylab serve --no-bootstrap --host 0.0.0.0" in api
    assert _command(spec["worker"])[-1].endswith("shimmylab worker") or "shimmylab worker" in " ".join(
        _command(spec["worker"]))
    for name in ("api", "worker"):
        env = spec[name]["environment"]
        assert "SHIMMYLAB_DATABASE_URL" in env
        assert spec[name]["depends_on"]["db"]["condition"] == "service_healthy"
    assert (ROOT / "Dockerfile").is_file()


@pytest.mark.slow
def test_compose_commands_against_postgresql(pg_server, tmp_path):
    """``shimmylab db upgrade && shimmylab serve --no-bootstrap --host 0.0.0.0`` and ``shimmylab worker``: /health
    ok (database, migrations, worker heartbeat), and a calibration through the HTTP API runs on the worker."""
    url = pg_server.create("compose")  # empty: `db upgrade` migrates it
    port = free_port()
    env = worker_env(url)
    up = subprocess.run([SHIMMYLAB, "db", "upgrade"], env={**os.environ, **env}, capture_output=True, text=True,
                        timeout=120, cwd=tmp_path)
    assert up.returncode == 0 and f"empty -> {head()}" in up.stdout, up.stdout + up.stderr
    api = Proc(["serve", "--no-bootstrap", "--host", "0.0.0.0", "--port", str(port)], env, tmp_path, "api")
    worker = Proc(["worker"], env, tmp_path, "worker")
    engine = make_engine(url)
    try:
        health = wait_http(f"http://127.0.0.1:{port}/health", api, timeout=90).json()
        assert health["jobs"] == "worker" and all(c["ok"] for c in health["checks"].values()), health
        out, _ = api.output()
        key = re.search(r"first admin API key \(shown once; keep it\): (shm_\S+)", out).group(1)
        ingest_labels(engine, ("H1-V05", "H1-V10", "H1-V15", "H3-V10"))
        base = f"http://127.0.0.1:{port}/api/v1"
        r = httpx.post(f"{base}/calibrations", json={"gear": "bench-uav", "vary": list(FAST_VARY)},
                       headers=auth(key), timeout=30)
        assert r.status_code == 202, r.text
        job = wait_job_http(base, r.json()["job_id"], worker, headers=auth(key))  # admin: sees the worker's host
        assert job["status"] == "succeeded" and job["progress"]["worker"].startswith("worker:"), job
        pred = httpx.get(f"{base}/predictions", params={"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10},
                         timeout=60).json()
        assert pred["calibration_id"] == job["calibration_id"]
    finally:
        engine.dispose()
        worker_code, api_ok = worker.stop(), _stopped(api)
        pg_server.release(url)
        assert worker_code == 0 and api_ok, (worker.output()[1][-2000:], api.output()[1][-2000:])


def wait_job_http(base: str, job_id: int, proc: Proc, timeout: float = 90.0, headers: dict | None = None) -> dict:
    end = time.monotonic() + timeout
    body: dict = {}
    while time.monotonic() < end:
        assert proc.alive(), proc.output()[1]
        body = httpx.get(f"{base}/jobs/{job_id}", headers=headers, timeout=10).json()
        if body["status"] in ("succeeded", "failed", "skipped"):
            return body
        time.sleep(0.1)
    raise AssertionError(f"job {job_id}: {body}")


def test_tasks_main_runs_serve():
    assert '"serve"' in (ROOT / "tasks.py").read_text()


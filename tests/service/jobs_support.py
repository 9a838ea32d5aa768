"""Helpers of the job, calibration, prediction and serve tests (imported by the test modules; the fixtures are
in ``tests/service/conftest.py`` and ``api/`` and ``jobs/conftest.py``): bench runs to ingest, fast settings,
waiting for jobs and URLs, ``shimmylab`` subprocesses, a real procrastinate worker in this process until the
queue is empty."""

from __future__ import annotations

import asyncio
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import httpx
from sqlalchemy import Engine, text

from service.bootstrap import BENCH_DIR
from service.ingest import ingest
from service.ingest.manifest import manifest_entries
from service.settings import Settings
from tests.service.api_support import auth as auth  # re-exported: the job tests' key headers
from tests.service.api_support import free_port as free_port  # re-exported: the serve tests' port

#: Bundled bench runs the test databases hold (L1 = 0.17 m and 0.11 m).
RUN_LABELS = ("H1-V05", "H1-V10", "H1-V15", "H1-V20", "H3-V10", "H3-V20")
#: The fit the tests use (2 parameters: fast, well determined).
FAST_VARY = ("k_lambda", "c_theta")
SHIMMYLAB = str(Path(sys.executable).with_name("shimmylab"))
ROOT = Path(__file__).resolve().parents[2]


def ingest_labels(engine: Engine, labels: tuple[str, ...] = RUN_LABELS) -> list[int]:
    """Ingest the bundled runs ``labels``; their run ids."""
    ids = []
    for path, meta, _sha, _entry in manifest_entries(BENCH_DIR):
        if meta.label in labels:
            ids.append(ingest(engine, path, meta).run_id)
    return ids


def clear_all(engine: Engine) -> None:
    """Empty every table, service and procrastinate ones included (PostgreSQL's shared test database)."""
    with engine.begin() as conn:
        conn.execute(text("TRUNCATE gears, runs, raw_samples, features, calibrations, calibration_runs, jobs, "
                          "schedules, workers, api_keys RESTART IDENTITY CASCADE"))
        conn.execute(text("TRUNCATE procrastinate.procrastinate_jobs, procrastinate.procrastinate_workers, "
                          "procrastinate.procrastinate_periodic_defers, procrastinate.procrastinate_events "
                          "RESTART IDENTITY CASCADE"))


def fast_settings(url: str, **overrides: object) -> Settings:
    """Fast settings: progress every 0.1 s, 1 s ticks, short heartbeats, no limits, no key cache."""
    base = {"database_url": url, "job_progress_interval_s": 0.1, "schedule_tick_s": 1, "worker_heartbeat_s": 0.5,
            "worker_stalled_s": 2.0, "job_retry_wait_s": 1, "rate_limit_per_minute": 0,
            "upload_rate_limit_per_minute": 0, "expensive_rate_limit_per_minute": 0, "gear_rate_limit_per_minute": 0,
            "api_key_cache_s": 0.0,
            "latest_calibration_ttl_s": 0.0}
    base.update(overrides)
    return Settings(**base)


@dataclass(frozen=True)
class Calibrated:
    """A database with runs and one succeeded calibration."""

    url: str
    backend: str
    calibration_id: int


def drain_queue(engine: Engine, settings: Settings, timeout: float = 120.0) -> None:
    """Run a real procrastinate worker (in a thread of this process) until the queue has no job left."""
    from service.jobs.queue import QUEUE, build_queue_app

    app = build_queue_app(engine, settings, worker_name="test-drain")
    error: list[BaseException] = []

    async def main() -> None:
        async with app.open_async():
            await app.run_worker_async(queues=[QUEUE], wait=False, install_signal_handlers=False,
                                       listen_notify=False, concurrency=1)

    def target() -> None:
        try:
            asyncio.run(main())
        except BaseException as exc:  # noqa: BLE001
            error.append(exc)

    t = threading.Thread(target=target, daemon=True)
    t.start()
    t.join(timeout)
    assert not t.is_alive(), "the procrastinate worker did not drain the queue in time"
    if error:
        raise error[0]


def wait_job(get: Callable[[str], httpx.Response], job_id: int, timeout: float = 90.0,
             until: tuple[str, ...] = ("succeeded", "failed", "skipped")) -> dict:
    """Poll ``GET /api/v1/jobs/{id}`` until its status is in ``until``; the job body."""
    end = time.monotonic() + timeout
    body: dict = {}
    while time.monotonic() < end:
        r = get(f"/api/v1/jobs/{job_id}")
        assert r.status_code == 200, r.text
        body = r.json()
        if body["status"] in until:
            return body
        time.sleep(0.05)
    raise AssertionError(f"job {job_id} still {body.get('status')} after {timeout} s: {body}")


class Proc:
    """A ``shimmylab`` subprocess; stdout and stderr go to files (read them with :meth:`output`)."""

    def __init__(self, args: list[str], env: dict[str, str], directory: Path, name: str) -> None:
        self.out_path = directory / f"{name}.out"
        self.err_path = directory / f"{name}.err"
        self._out = self.out_path.open("wb")
        self._err = self.err_path.open("wb")
        self.proc = subprocess.Popen([SHIMMYLAB, *args], stdout=self._out, stderr=self._err, cwd=directory,
                                     env={**os.environ, **env})

    def output(self) -> tuple[str, str]:
        """(stdout, stderr) so far."""
        return self.out_path.read_text(errors="replace"), self.err_path.read_text(errors="replace")

    def alive(self) -> bool:
        return self.proc.poll() is None

    def stop(self, sig: int = signal.SIGTERM, timeout: float = 20.0) -> int:
        """Send ``sig`` (default SIGTERM) and wait; kill after ``timeout``. The exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)
        self._out.close()
        self._err.close()
        return int(self.proc.returncode)

    def kill(self) -> None:
        """SIGKILL, no clean-up (a crashed worker)."""
        self.proc.send_signal(signal.SIGKILL)
        self.proc.wait(10)


def wait_http(url: str, proc: Proc, timeout: float = 90.0, status: int = 200) -> httpx.Response:
    """Poll ``url`` until it answers ``status`` (fails early when ``proc`` died)."""
    end = time.monotonic() + timeout
    last: object = None
    while time.monotonic() < end:
        if not proc.alive():
            out, err = proc.output()
            raise AssertionError(f"the process exited ({proc.proc.returncode}) before {url} answered:\n{out}\n{err}")
        try:
            r = httpx.get(url, timeout=2.0)
            if r.status_code == status:
                return r
            last = f"{r.status_code} {r.text[:300]}"
        except httpx.HTTPError as exc:
            last = exc
        time.sleep(0.2)
    out, err = proc.output()
    raise AssertionError(f"{url} did not answer {status} within {timeout} s (last: {last}):\n{out}\n{err}")


def worker_env(url: str) -> dict[str, str]:
    """Environment of a test worker / server subprocess: the database and fast ticks and heartbeats."""
    return {"SHIMMYLAB_DATABASE_URL": url, "SHIMMYLAB_SCHEDULE_TICK_S": "1", "SHIMMYLAB_WORKER_HEARTBEAT_S": "0.5",
            "SHIMMYLAB_WORKER_STALLED_S": "2", "SHIMMYLAB_JOB_PROGRESS_INTERVAL_S": "0.1",
            "SHIMMYLAB_API_KEY_CACHE_S": "0", "PYTHONUNBUFFERED": "1"}

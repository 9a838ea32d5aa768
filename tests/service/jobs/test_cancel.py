"""Bounded and cancellable calibration jobs, on SQLite (in-process runner) and PostgreSQL (a real procrastinate
worker): at most ``max_active_jobs_per_key`` active jobs per API key (429 ``queue_full`` beyond), a cancelled
queued job never runs, a running one stops at its next progress write without writing a calibration, a fit past
``calibration_time_limit_s`` is stopped, the role rules of ``POST /jobs/{id}/cancel``, and the jobs page's Cancel
button."""

from __future__ import annotations

import re
import threading
import time
from concurrent.futures import ThreadPoolExecutor

import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select

from service import tables
from service.app import create_app
from service.auth import create_key
from service.db import session_scope
from service.jobs import InProcessRunner, create_job, get_job
from service.jobs.execute import run_calibration_job
from service.jobs.requests import QueueFullError, cancel_job
from tests.service.jobs_support import FAST_VARY, auth, drain_queue, fast_settings
from tests.web.test_session import sign_in

FAST = {"gear": "bench-uav", "vary": list(FAST_VARY)}
#: Tests of logic above the database (the routes, the limit's clock): one backend is enough.
SQLITE_ONLY = pytest.mark.parametrize("backend", ["sqlite"], indirect=True)


class HeldDispatcher:
    """Records the jobs handed to it and runs none (the queue stays as the test left it)."""

    mode = "held"

    def __init__(self) -> None:
        self.submitted: list[int] = []

    def start(self) -> HeldDispatcher:
        return self

    def stop(self) -> None:
        pass

    def submit(self, job_id: int, gear: str = "") -> None:
        self.submitted.append(job_id)


def _held_client(engine, settings) -> TestClient:
    app = create_app(settings, engine=engine)
    app.state.job_dispatcher = HeldDispatcher()
    return TestClient(app, base_url="http://testserver")


def _n_calibrations(engine) -> int:
    with session_scope(engine) as s:
        return s.scalar(select(func.count()).select_from(tables.Calibration))


def _endless_fit(calls: dict, seconds: float = 20.0):
    """A stand-in for :func:`calibration.fit.calibrate` that reports progress every 10 ms until it is stopped."""
    def fit(*_args, progress=None, **_kwargs):
        calls["started"] = time.monotonic()
        n = 0
        while time.monotonic() - calls["started"] < seconds:
            n += 1
            progress(n, 1.0)
            time.sleep(0.01)
        raise AssertionError("the fit was never stopped")
    return fit


def test_queued_work_is_bounded_per_key(jobs_engine, jobs_url, api_keys):
    settings = fast_settings(jobs_url, max_active_jobs_per_key=2)
    other = create_key(jobs_engine, role="uploader", name="second uploader").key
    with _held_client(jobs_engine, settings) as c:
        up = auth(api_keys["uploader"])
        first = [c.post("/api/v1/calibrations", json=FAST, headers=up) for _ in range(2)]
        assert [r.status_code for r in first] == [202, 202]
        r = c.post("/api/v1/calibrations", json=FAST, headers=up)
        assert r.status_code == 429, r.text
        err = r.json()["error"]
        assert err["code"] == "queue_full" and err["limit"] == 2 and "max_active_jobs_per_key" in err["message"]
        assert r.headers["Retry-After"]
        # other keys have their own bound
        assert c.post("/api/v1/calibrations", json=FAST, headers=auth(other)).status_code == 202
        assert c.post("/api/v1/calibrations", json=FAST, headers=auth(api_keys["admin"])).status_code == 202
        # a cancelled (finished) job frees its place
        job_id = first[0].json()["job_id"]
        assert c.post(f"/api/v1/jobs/{job_id}/cancel", headers=up).status_code == 200
        assert c.post("/api/v1/calibrations", json=FAST, headers=up).status_code == 202
        assert c.post("/api/v1/calibrations", json=FAST, headers=up).status_code == 429
        assert c.get("/api/v1/jobs", params={"status": "queued"}).json()["total"] == 4


def test_the_bound_holds_under_concurrent_requests(jobs_engine, api_keys):
    owner = create_key(jobs_engine, role="uploader", name="burst").info.id

    def create(_: int) -> str:
        try:
            create_job(jobs_engine, FAST, owner=owner, max_active=3)
            return "created"
        except QueueFullError:
            return "full"

    with ThreadPoolExecutor(8) as pool:
        outcomes = list(pool.map(create, range(8)))
    assert outcomes.count("created") == 3 and outcomes.count("full") == 5, outcomes


def test_a_cancelled_queued_job_never_runs(jobs_engine, jobs_url, jobs_settings, api_keys, backend):
    settings = fast_settings(jobs_url)
    if backend == "sqlite":
        client = _held_client(jobs_engine, settings)
    else:  # the real dispatcher defers to procrastinate; nothing runs until a worker drains the queue
        client = TestClient(create_app(settings, engine=jobs_engine))
    with client as c:
        r = c.post("/api/v1/calibrations", json=FAST, headers=auth(api_keys["uploader"]))
        assert r.status_code == 202, r.text
        job_id = r.json()["job_id"]
        r = c.post(f"/api/v1/jobs/{job_id}/cancel", headers=auth(api_keys["uploader"]))
        assert r.status_code == 200, r.text
        body = r.json()
        assert body["status"] == "failed" and body["cancelled"] and "cancelled by key" in body["error"]
        assert body["progress"]["stage"] == "cancelled" and body["finished_at"]
    if backend == "sqlite":
        runner = InProcessRunner(jobs_engine, settings).start()
        try:
            assert runner.wait_idle(10)
            time.sleep(0.3)
        finally:
            runner.stop()
    else:
        drain_queue(jobs_engine, settings)
    job = get_job(jobs_engine, job_id)
    assert job.status == "failed" and job.attempts == 0 and job.started_at is None
    assert job.calibration_id is None and _n_calibrations(jobs_engine) == 0


def test_a_running_job_stops_at_its_next_progress_write(jobs_engine, jobs_settings, monkeypatch):
    calls: dict = {}
    monkeypatch.setattr("service.calibrations.calibrate", _endless_fit(calls))
    job_id = create_job(jobs_engine, FAST)
    outcome: list[str] = []
    thread = threading.Thread(target=lambda: outcome.append(
        run_calibration_job(jobs_engine, job_id, settings=jobs_settings)))
    thread.start()
    deadline = time.monotonic() + 30
    while get_job(jobs_engine, job_id).progress.get("stage") != "fitting":
        assert time.monotonic() < deadline and thread.is_alive()
        time.sleep(0.02)
    cancelled_at = time.monotonic()
    cancel_job(jobs_engine, job_id, by="test")
    thread.join(10)
    assert not thread.is_alive() and outcome == ["failed"]
    assert time.monotonic() - cancelled_at < 2.0  # progress every 0.1 s in the test settings
    job = get_job(jobs_engine, job_id)
    assert job.status == "failed" and job.progress["stage"] == "cancelled"
    assert job.error == "cancelled by test while running"
    assert _n_calibrations(jobs_engine) == 0


@SQLITE_ONLY
def test_a_fit_past_the_wall_time_limit_is_stopped(jobs_engine, jobs_url, monkeypatch):
    calls: dict = {}
    monkeypatch.setattr("service.calibrations.calibrate", _endless_fit(calls))
    settings = fast_settings(jobs_url, calibration_time_limit_s=0.5)
    job_id = create_job(jobs_engine, FAST)
    t0 = time.monotonic()
    assert run_calibration_job(jobs_engine, job_id, settings=settings) == "failed"
    assert time.monotonic() - t0 < 5
    job = get_job(jobs_engine, job_id)
    assert job.progress["stage"] == "timed_out" and "calibration_time_limit_s" in job.error
    assert job.finished_at is not None and _n_calibrations(jobs_engine) == 0


@SQLITE_ONLY
def test_the_limit_stops_the_real_fit(jobs_engine, jobs_url):
    """The stop propagates through the real least-squares fit (no layer swallows it)."""
    settings = fast_settings(jobs_url, calibration_time_limit_s=1e-6)
    job_id = create_job(jobs_engine, FAST)
    assert run_calibration_job(jobs_engine, job_id, settings=settings) == "failed"
    job = get_job(jobs_engine, job_id)
    assert job.progress["stage"] == "timed_out" and job.progress["evaluations"] == 0
    assert _n_calibrations(jobs_engine) == 0


@SQLITE_ONLY
def test_cancel_route_roles(jobs_engine, jobs_url, api_keys):
    settings = fast_settings(jobs_url)
    other = create_key(jobs_engine, role="uploader", name="other uploader").key
    with _held_client(jobs_engine, settings) as c:
        ids = [c.post("/api/v1/calibrations", json=FAST, headers=auth(api_keys["uploader"])).json()["job_id"]
               for _ in range(2)]
        scheduled = create_job(jobs_engine, FAST, kind="recalibration", source="schedule")
        assert c.post(f"/api/v1/jobs/{ids[0]}/cancel").status_code == 401
        r = c.post(f"/api/v1/jobs/{ids[0]}/cancel", headers=auth(api_keys["reader"]))
        assert r.status_code == 403, r.text
        r = c.post(f"/api/v1/jobs/{ids[0]}/cancel", headers=auth(other))
        assert r.status_code == 403 and r.json()["error"]["field"] == "job_id", r.text
        r = c.post(f"/api/v1/jobs/{scheduled}/cancel", headers=auth(api_keys["uploader"]))
        assert r.status_code == 403, r.text
        assert c.post(f"/api/v1/jobs/{scheduled}/cancel", headers=auth(api_keys["admin"])).status_code == 200
        assert c.post(f"/api/v1/jobs/{ids[0]}/cancel", headers=auth(api_keys["admin"])).status_code == 200
        r = c.post(f"/api/v1/jobs/{ids[0]}/cancel", headers=auth(api_keys["uploader"]))
        assert r.status_code == 409 and r.json()["error"]["code"] == "job_finished", r.text
        r = c.post("/api/v1/jobs/99999/cancel", headers=auth(api_keys["admin"]))
        assert r.status_code == 404 and r.json()["error"]["field"] == "job_id"
        assert c.post(f"/api/v1/jobs/{2**31}/cancel", headers=auth(api_keys["admin"])).status_code == 422
        assert c.get(f"/api/v1/jobs/{ids[1]}").json()["cancelled"] is False


@SQLITE_ONLY
def test_jobs_page_cancel_button(jobs_engine, jobs_url, api_keys):
    settings = fast_settings(jobs_url)
    with _held_client(jobs_engine, settings) as c:
        mine = c.post("/api/v1/calibrations", json=FAST, headers=auth(api_keys["uploader"])).json()["job_id"]
        admins = c.post("/api/v1/calibrations", json=FAST, headers=auth(api_keys["admin"])).json()["job_id"]
        assert sign_in(c, api_keys["uploader"]).status_code == 303
        page = c.get("/jobs").text
        assert f'action="/jobs/{mine}/cancel"' in page and f'action="/jobs/{admins}/cancel"' not in page
        token = re.search(r'name="csrf_token" value="([^"]+)"', page).group(1)
        assert c.post(f"/jobs/{mine}/cancel", data={}, follow_redirects=False).status_code == 403  # no CSRF token
        r = c.post(f"/jobs/{mine}/cancel", data={"csrf_token": token}, follow_redirects=False)
        assert r.status_code == 303 and r.headers["location"] == f"/jobs?cancelled={mine}"
        page = c.get(r.headers["location"]).text
        assert f"Job {mine} cancelled." in page and f'action="/jobs/{mine}/cancel"' not in page
        assert get_job(jobs_engine, mine).status == "failed"
        r = c.post(f"/jobs/{admins}/cancel", data={"csrf_token": token}, follow_redirects=True)
        assert r.status_code == 200 and "only its own key or an admin key may cancel it" in r.text
        assert get_job(jobs_engine, admins).status == "queued"


@SQLITE_ONLY
def test_a_reader_sees_no_cancel_button(jobs_engine, jobs_url, api_keys):
    with _held_client(jobs_engine, fast_settings(jobs_url)) as c:
        job_id = c.post("/api/v1/calibrations", json=FAST, headers=auth(api_keys["admin"])).json()["job_id"]
        sign_in(c, api_keys["reader"])
        page = c.get("/jobs").text
        assert f'data-job-id="{job_id}"' in page and "/cancel" not in page

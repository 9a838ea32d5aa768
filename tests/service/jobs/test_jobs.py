"""Durable calibration jobs: the job function, in-process runs (SQLite), schedules, and a real
procrastinate worker on PostgreSQL -- a job end to end, a scheduled recalibration and its "skipped" successor,
and a worker killed during a calibration whose job another worker completes with exactly one calibration."""

from __future__ import annotations

import time
from datetime import UTC, datetime, timedelta

import numpy as np
import pytest
from fastapi.testclient import TestClient
from sqlalchemy import func, select, text

from calibration.fit import CalibrationError
from service import tables
from service.app import create_app
from service.auth import create_key
from service.calibrations import CalibrationRequest, run_calibration
from service.db import make_engine, session_scope
from service.jobs import InProcessRunner, create_job, get_job, submit_job
from service.jobs.execute import run_calibration_job
from service.jobs.queue import (
    QUEUE,
    TASK_CALIBRATE,
    TASK_RECOVER,
    TASK_SCHEDULE_TICK,
    build_queue_app,
    procrastinate_conninfo,
)
from service.jobs.requests import job_trigger, request_of_job
from service.jobs.schedules import cron_previous, schedule_tick, validate_cron
from tests.service.jobs_support import (
    FAST_VARY,
    Proc,
    auth,
    drain_queue,
    fast_settings,
    ingest_labels,
    wait_job,
    worker_env,
)

FAST = {"gear": "bench-uav", "vary": list(FAST_VARY)}
#: Where the job function looks up the fit (monkeypatched to make it fail).
RUN = "service.jobs.execute.run_calibration"


def _calibrations(engine) -> list[tuple[int, str, str]]:
    with session_scope(engine) as s:
        return [tuple(r) for r in s.execute(select(tables.Calibration.id, tables.Calibration.status,
                                                   tables.Calibration.trigger).order_by(tables.Calibration.id))]


# ------------------------------------------------------------------------------------------------ unit


def test_cron_validation():
    assert validate_cron("  0   3 * * *") == "0 3 * * *"
    assert validate_cron("*/10 * * * * *") == "*/10 * * * * *"  # seconds last, as procrastinate
    assert validate_cron("@hourly") == "@hourly"
    for bad, why in (("61 * * * *", "out of range"), ("* * *", "3 fields"), ("", "empty"),
                     ("* * * * * * *", "7 fields"), ("a b c d e", "not acceptable")):
        with pytest.raises(ValueError, match=why):
            validate_cron(bad)
    now = datetime(2026, 5, 1, 12, 30, 15, tzinfo=UTC)
    assert cron_previous("* * * * *", now) == datetime(2026, 5, 1, 12, 30, tzinfo=UTC)
    assert cron_previous("0 3 * * *", now) == datetime(2026, 5, 1, 3, 0, tzinfo=UTC)


def test_conninfo_sets_the_procrastinate_search_path():
    info = procrastinate_conninfo("postgresql+psycopg://lab:s3cr%40t@db.example:5433/shimmy?sslmode=require")
    assert "host=db.example" in info and "port=5433" in info and "dbname=shimmy" in info
    assert "password=s3cr@t" in info and "sslmode=require" in info
    assert "search_path=procrastinate,public" in info


# ------------------------------------------------------------------------------------------------ the job function


def test_job_runs_and_is_idempotent(jobs_engine, jobs_settings):
    job_id = create_job(jobs_engine, FAST)
    assert get_job(jobs_engine, job_id).status == "queued"
    assert run_calibration_job(jobs_engine, job_id, settings=jobs_settings) == "succeeded"
    job = get_job(jobs_engine, job_id)
    assert job.status == "succeeded" and job.attempts == 1 and job.finished_at is not None
    assert job.progress["stage"] == "done" and job.progress["evaluations"] > 0
    cals = _calibrations(jobs_engine)
    assert cals == [(job.calibration_id, "succeeded", f"api/job/{job_id}")]
    # a retry of a finished job does nothing
    assert run_calibration_job(jobs_engine, job_id, settings=jobs_settings) == "succeeded"
    assert _calibrations(jobs_engine) == cals and get_job(jobs_engine, job_id).attempts == 1


def test_payloads_stored_before_the_request_model_still_load(jobs_engine):
    """The exact shape the old ``request_to_json`` wrote (``start``/``bounds`` null) reads as the same request."""
    old = {"gear": "bench-uav", "runs": [2, 1], "vary": ["k_lambda", "c_theta"], "variant": "physical",
           "method": "leastsq", "global_start": True, "posterior": False, "posterior_steps": 300, "seed": 7,
           "use_zeta": False, "start": None, "bounds": None, "source": "schedule"}
    with session_scope(jobs_engine, write=True) as s:
        job = tables.Job(kind="recalibration", gear_name="bench-uav", status="queued", request=old, attempts=0)
        s.add(job)
        s.flush()
        job_id = job.id
    req, trigger = request_of_job(get_job(jobs_engine, job_id))
    assert trigger == f"schedule/job/{job_id}"
    assert req == CalibrationRequest(gear="bench-uav", runs=[1, 2], vary=["k_lambda", "c_theta"], variant="physical",
                                     method="leastsq", global_start=True, seed=7, use_zeta=False)
    new = create_job(jobs_engine, req, source="schedule")
    stored = {k: v for k, v in old.items() if k not in ("start", "bounds")} | {"runs": [1, 2]}
    assert get_job(jobs_engine, new).request == stored


def test_job_that_died_after_its_calibration_is_finished_not_refitted(jobs_engine, jobs_settings):
    job_id = create_job(jobs_engine, FAST)
    with session_scope(jobs_engine, write=True) as s:  # an attempt that died after writing the calibration
        job = s.get(tables.Job, job_id)
        job.status, job.attempts, job.progress = "running", 1, {"worker": "dead-worker"}
    cid = run_calibration(jobs_engine, CalibrationRequest(gear="bench-uav", vary=FAST_VARY),
                          trigger=job_trigger(job_id, "api"))
    assert run_calibration_job(jobs_engine, job_id, settings=jobs_settings) == "succeeded"
    job = get_job(jobs_engine, job_id)
    assert job.calibration_id == cid and job.attempts == 1
    assert len(_calibrations(jobs_engine)) == 1


def _fail_the_first_run(monkeypatch, message: str) -> None:
    """The job's first calibration run raises ConnectionError(``message``), a transient error; the later ones run."""
    calls = {"n": 0}
    real = run_calibration

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 1:
            raise ConnectionError(message)
        return real(*args, **kwargs)

    monkeypatch.setattr(RUN, flaky)


def test_data_errors_fail_at_once_transient_errors_retry(jobs_engine, jobs_settings, monkeypatch):
    bad = create_job(jobs_engine, {"gear": "bench-uav", "runs": [1], "vary": list(FAST_VARY)})
    assert run_calibration_job(jobs_engine, bad, settings=jobs_settings) == "failed"
    job = get_job(jobs_engine, bad)
    assert "cannot determine" in job.error and job.calibration_id is not None  # a failed calibration row

    _fail_the_first_run(monkeypatch, "database went away")
    job_id = create_job(jobs_engine, FAST)
    with pytest.raises(ConnectionError):
        run_calibration_job(jobs_engine, job_id, settings=jobs_settings, final_attempt=False)
    job = get_job(jobs_engine, job_id)
    assert job.status == "queued" and "database went away" in job.error and "retrying" in job.error
    assert run_calibration_job(jobs_engine, job_id, settings=jobs_settings) == "succeeded"
    job = get_job(jobs_engine, job_id)
    assert job.attempts == 2 and job.error is None

    def broken(*args, **kwargs):
        raise ConnectionError("still down")

    monkeypatch.setattr(RUN, broken)
    last = create_job(jobs_engine, FAST)
    with pytest.raises(ConnectionError):
        run_calibration_job(jobs_engine, last, settings=jobs_settings, final_attempt=True)
    job = get_job(jobs_engine, last)
    assert job.status == "failed" and "gave up" in job.error and job.calibration_id is None

    def shimmy(*args, **kwargs):
        raise CalibrationError("no usable runs")

    monkeypatch.setattr(RUN, shimmy)
    data = create_job(jobs_engine, FAST)
    assert run_calibration_job(jobs_engine, data, settings=jobs_settings, final_attempt=False) == "failed"


def _diverging(calls: dict, exc: Exception):
    """A stand-in for :func:`calibration.fit.calibrate` that counts its calls and raises ``exc``."""
    def fit(*args, **kwargs):
        calls["n"] = calls.get("n", 0) + 1
        raise exc
    return fit


@pytest.mark.parametrize("error", [FloatingPointError("the limit-cycle simulation diverged"),
                                   np.linalg.LinAlgError("Singular matrix")])
def test_a_fit_that_fails_on_its_data_fails_at_once_with_a_failed_calibration(jobs_engine, jobs_settings,
                                                                              monkeypatch, error):
    """A data error of the science layer is not transient: no retry, a failed row saying why."""
    calls: dict = {}
    monkeypatch.setattr("service.calibrations.calibrate", _diverging(calls, error))
    job_id = create_job(jobs_engine, FAST)
    assert run_calibration_job(jobs_engine, job_id, settings=jobs_settings, final_attempt=False) == "failed"
    job = get_job(jobs_engine, job_id)
    assert job.status == "failed" and job.attempts == 1 and calls["n"] == 1
    assert type(error).__name__ in job.error and str(error) in job.error
    assert _calibrations(jobs_engine) == [(job.calibration_id, "failed", f"api/job/{job_id}")]


def test_a_bug_fails_the_job_at_once_and_surfaces(jobs_engine, jobs_settings, monkeypatch):
    """Only infrastructure errors are retried: a programming error fails the job and propagates."""
    calls: dict = {}
    monkeypatch.setattr("service.calibrations.calibrate", _diverging(calls, TypeError("bad argument")))
    job_id = create_job(jobs_engine, FAST)
    with pytest.raises(TypeError):
        run_calibration_job(jobs_engine, job_id, settings=jobs_settings, final_attempt=False)
    job = get_job(jobs_engine, job_id)
    assert job.status == "failed" and "internal error: TypeError" in job.error and calls["n"] == 1


def test_data_errors_are_not_retried_by_either_backend(jobs_client, jobs_engine, jobs_settings, api_keys,
                                                       monkeypatch):
    """Through the API and the backend's runner (in-process on SQLite, a procrastinate worker on PostgreSQL)."""
    calls: dict = {}
    monkeypatch.setattr("service.calibrations.calibrate", _diverging(calls, FloatingPointError("diverged")))
    r = jobs_client.post("/api/v1/calibrations", json=FAST, headers=auth(api_keys["uploader"]))
    assert r.status_code == 202, r.text
    job_id = r.json()["job_id"]
    if jobs_engine.dialect.name == "postgresql":
        drain_queue(jobs_engine, jobs_settings)
        with jobs_engine.connect() as conn:
            assert conn.execute(text("SELECT status FROM procrastinate.procrastinate_jobs WHERE id = :i"),
                                {"i": get_job(jobs_engine, job_id).queue_job_id}).scalar_one() == "succeeded"
    job = wait_job(jobs_client.get, job_id)
    assert job["status"] == "failed" and job["attempts"] == 1 and calls["n"] == 1
    cal = jobs_client.get(f"/api/v1/calibrations/{job['calibration_id']}").json()
    assert cal["status"] == "failed" and cal["error"] == "FloatingPointError: diverged"


def test_schedule_skips_unchanged_inputs_after_a_failure(jobs_engine, jobs_settings, monkeypatch):
    """A recalibration whose inputs have not changed since a failed one records 'skipped'
    without fitting; a new run changes the inputs and it fits again."""
    calls: dict = {}
    monkeypatch.setattr("service.calibrations.calibrate", _diverging(calls, FloatingPointError("diverged")))
    with session_scope(jobs_engine, write=True) as s:
        s.add(tables.Schedule(gear_name="bench-uav", cron="0 * * * *", enabled=True,
                              request={"vary": list(FAST_VARY)}, updated_at=datetime(2026, 1, 1, tzinfo=UTC)))

    def tick(hour: int) -> str:
        (job_id,) = schedule_tick(jobs_engine, None, datetime(2026, 1, 1, hour, 0, 5, tzinfo=UTC))
        return run_calibration_job(jobs_engine, job_id, settings=jobs_settings, final_attempt=False)

    assert tick(1) == "failed" and calls["n"] == 1
    assert tick(2) == "skipped" and calls["n"] == 1
    failed = _calibrations(jobs_engine)[0][0]
    job = get_job(jobs_engine, _latest_job(jobs_engine))
    why = f"inputs unchanged since calibration {failed} failed: FloatingPointError: diverged"
    assert job.status == "skipped" and why in job.progress["message"]
    ingest_labels(jobs_engine, ("H2-V10",))
    assert tick(3) == "failed" and calls["n"] == 2


def _latest_job(engine) -> int:
    with session_scope(engine) as s:
        return s.scalar(select(func.max(tables.Job.id)))


@pytest.mark.parametrize("backend", ["sqlite"])
def test_in_process_runner_resumes_a_killed_job_first_once_its_lease_expires(jobs_engine, jobs_url, monkeypatch):
    """Serve was killed mid-fit and restarted at once (its heartbeat is still fresh), with
    another job queued. The killed job is resumed as soon as its lease (heartbeat + worker_stalled_s) expires,
    before the younger job -- not after the queue has emptied."""
    settings = fast_settings(jobs_url, worker_stalled_s=2.0, worker_heartbeat_s=0.25, schedule_tick_s=1)
    started: dict[str, float] = {}

    def fake(engine, req, progress=None, *, trigger="cli", skip_if_unchanged=False):
        started[trigger] = time.monotonic()
        time.sleep(3.5 if trigger == f"api/job/{younger}" else 0)
        raise CalibrationError("stop here")

    monkeypatch.setattr(RUN, fake)
    killed = create_job(jobs_engine, FAST)
    with session_scope(jobs_engine, write=True) as s:
        job = s.get(tables.Job, killed)
        job.status, job.attempts, job.progress = "running", 1, {"worker": "serve:lab:1"}
        s.add(tables.Worker(name="serve:lab:1", seen_at=tables.utcnow()))
    younger = create_job(jobs_engine, FAST)
    t0 = time.monotonic()
    runner = InProcessRunner(jobs_engine, settings).start()
    try:
        assert runner.wait_idle(30)
    finally:
        runner.stop()
    assert started[f"api/job/{killed}"] - t0 < settings.worker_stalled_s + 1.0
    assert started[f"api/job/{killed}"] < started[f"api/job/{younger}"]
    job = get_job(jobs_engine, killed)
    assert job.attempts == 2 and job.progress["recovered_from"] == "serve:lab:1"


@pytest.mark.parametrize("backend", ["sqlite"])
def test_in_process_runner_end_to_end_with_retry(jobs_engine, jobs_url, monkeypatch):
    settings = fast_settings(jobs_url, job_retries=1)
    _fail_the_first_run(monkeypatch, "transient")
    runner = InProcessRunner(jobs_engine, settings).start()
    try:
        job_id = submit_job(jobs_engine, runner, FAST)
        assert runner.wait_idle(60)
    finally:
        runner.stop()
    job = get_job(jobs_engine, job_id)
    assert job.status == "succeeded" and job.attempts == 2 and job.progress["worker"] == runner.name
    assert len(_calibrations(jobs_engine)) == 1


@pytest.mark.parametrize("backend", ["sqlite"])
def test_in_process_runner_recovers_interrupted_jobs(jobs_engine, jobs_settings):
    queued = create_job(jobs_engine, FAST)
    running = create_job(jobs_engine, FAST)
    with session_scope(jobs_engine, write=True) as s:  # a serve process that died mid-fit
        job = s.get(tables.Job, running)
        job.status, job.attempts, job.progress = "running", 1, {"worker": "serve:gone:1"}
    runner = InProcessRunner(jobs_engine, jobs_settings).start()
    try:
        assert runner.wait_idle(90)
    finally:
        runner.stop()
    a, b = get_job(jobs_engine, queued), get_job(jobs_engine, running)
    assert a.status == "succeeded" and b.status in ("succeeded", "skipped")
    assert b.attempts == 2 and b.progress["recovered_from"] == "serve:gone:1"


# ------------------------------------------------------------------------------------------------ schedules


@pytest.mark.parametrize("backend", ["sqlite"])
def test_schedule_defers_a_recalibration_then_skips_without_new_runs(jobs_client, jobs_app, jobs_engine, api_keys):
    """PUT a cron; ticks at due times defer recalibration jobs that the in-process runner runs: the first fits
    (the gear had no calibration), the second finds no new runs and records 'skipped'."""
    r = jobs_client.put("/api/v1/schedules/bench-uav", headers=auth(api_keys["admin"]),
                        json={"cron": "* * * * *", "request": {"vary": list(FAST_VARY)}})
    assert r.status_code == 201, r.text
    runner: InProcessRunner = jobs_app.state.job_dispatcher
    now = datetime.now(UTC)
    assert runner.tick(now) == []  # not due before its next minute
    first = runner.tick(now + timedelta(seconds=61))
    assert len(first) == 1
    assert runner.tick(now + timedelta(seconds=62)) == []  # same minute: not again (and one is active)
    body = wait_job(jobs_client.get, first[0])
    assert body["kind"] == "recalibration" and body["status"] == "succeeded"
    assert body["request"]["source"] == "schedule"
    sched = jobs_client.get("/api/v1/schedules").json()[0]
    assert sched["last_enqueued_at"] is not None and sched["next_run_at"] is not None
    second = runner.tick(now + timedelta(seconds=125))
    assert len(second) == 1
    body = wait_job(jobs_client.get, second[0])
    assert body["status"] == "skipped" and "no new runs" in body["message"]
    cal = jobs_client.get(f"/api/v1/calibrations/{body['calibration_id']}").json()
    assert cal["status"] == "skipped"
    # disabled: never due
    r = jobs_client.put("/api/v1/schedules/bench-uav", headers=auth(api_keys["admin"]),
                        json={"cron": "* * * * *", "enabled": False})
    assert r.status_code == 200 and r.json()["next_run_at"] is None
    assert runner.tick(now + timedelta(seconds=300)) == []


def test_schedule_tick_without_dispatcher_records_jobs(jobs_engine):
    with session_scope(jobs_engine, write=True) as s:
        s.add(tables.Schedule(gear_name="bench-uav", cron="0 * * * *", enabled=True, request={"vary": ["c_theta"]},
                              updated_at=datetime(2026, 1, 1, tzinfo=UTC)))
    new = schedule_tick(jobs_engine, None, datetime(2026, 1, 1, 3, 0, 5, tzinfo=UTC))
    assert len(new) == 1
    assert schedule_tick(jobs_engine, None, datetime(2026, 1, 1, 3, 30, tzinfo=UTC)) == []  # one active already
    job = get_job(jobs_engine, new[0])
    assert job.kind == "recalibration" and job.request["vary"] == ["c_theta"] and job.request["runs"] is None


# ------------------------------------------------------------------------------------------------ PostgreSQL worker


@pytest.mark.slow
def test_real_worker_runs_jobs_and_schedules(fresh_pg, tmp_path):
    """``shimmylab worker`` (subprocess) runs a job deferred through the API, then the schedule's recalibration
    (new runs: fitted) and the next one (no new runs: skipped)."""
    engine = make_engine(fresh_pg)
    worker = None
    try:
        ingest_labels(engine, ("H1-V05", "H1-V10", "H1-V15", "H3-V10"))
        key = create_key(engine, role="admin").key
        worker = Proc(["worker"], worker_env(fresh_pg), tmp_path, "worker")
        app = create_app(fast_settings(fresh_pg), engine=engine)
        with TestClient(app) as client:
            r = client.post("/api/v1/calibrations", json=FAST, headers=auth(key))
            assert r.status_code == 202, r.text
            job = wait_job(client.get, r.json()["job_id"])
            assert job["status"] == "succeeded" and job["queue_job_id"] is not None
            assert job["progress"]["worker"] == "worker"  # host and PID for admins only
            admin_view = client.get(f"/api/v1/jobs/{job['id']}", headers=auth(key)).json()
            assert admin_view["progress"]["worker"].startswith("worker:")
            ingest_labels(engine, ("H3-V20",))  # a new run: the scheduled recalibration has work to do
            r = client.put("/api/v1/schedules/bench-uav", headers=auth(key),
                           json={"cron": "* * * * * *", "request": {"vary": list(FAST_VARY)}})
            assert r.status_code == 201, r.text
            end = time.monotonic() + 90
            done: list[dict] = []
            while time.monotonic() < end:
                page = client.get("/api/v1/jobs?kind=recalibration").json()["items"]
                done = sorted((j for j in page if j["status"] in ("succeeded", "skipped", "failed")),
                              key=lambda j: j["id"])
                if len(done) >= 2:
                    break
                time.sleep(0.2)
            client.put("/api/v1/schedules/bench-uav", headers=auth(key), json={"cron": "* * * * *", "enabled": False})
            assert [j["status"] for j in done[:2]] == ["succeeded", "skipped"], done
            assert all(j["queue_job_id"] for j in done[:2])
            health = client.get("/health").json()
            assert health["checks"]["worker"]["ok"], health
    finally:
        if worker is not None:
            code = worker.stop()
            out, err = worker.output()
            assert code == 0, err
        engine.dispose()


@pytest.mark.slow
def test_killed_worker_job_completes_on_another_worker(fresh_pg, tmp_path):
    """SIGKILL a worker mid-calibration: no calibration row exists; a new worker finds the stalled job (no
    heartbeat for 2 s), retries it, and the job ends succeeded with exactly one calibration."""
    engine = make_engine(fresh_pg)
    procs: list[Proc] = []
    try:
        ingest_labels(engine, ("H1-V05", "H1-V10", "H1-V15", "H1-V20", "H2-V05", "H2-V10", "H2-V15", "H2-V20",
                               "H3-V05", "H3-V10", "H3-V15", "H3-V20"))
        key = create_key(engine, role="uploader").key
        first = Proc(["worker", "--name", "worker-a"], worker_env(fresh_pg), tmp_path, "worker-a")
        procs.append(first)
        app = create_app(fast_settings(fresh_pg), engine=engine)
        with TestClient(app) as client:
            r = client.post("/api/v1/calibrations", json={"gear": "bench-uav"}, headers=auth(key))  # 12 runs, 3 par.
            assert r.status_code == 202, r.text
            job_id = r.json()["job_id"]
            end = time.monotonic() + 60
            while time.monotonic() < end:
                job = client.get(f"/api/v1/jobs/{job_id}").json()
                if job["status"] == "running" and job["progress"].get("evaluations", 0) >= 1:
                    break
                time.sleep(0.02)
            assert job["status"] == "running", job
            first.kill()
            assert client.get(f"/api/v1/jobs/{job_id}").json()["status"] == "running"
            with engine.connect() as conn:
                assert conn.execute(select(func.count()).select_from(tables.Calibration)).scalar_one() == 0
                assert conn.execute(text("SELECT status FROM procrastinate.procrastinate_jobs WHERE id = :i"),
                                    {"i": job["queue_job_id"]}).scalar_one() == "doing"
            second = Proc(["worker", "--name", "worker-b"], worker_env(fresh_pg), tmp_path, "worker-b")
            procs.append(second)
            job = wait_job(client.get, job_id, timeout=120)
            assert job["status"] == "succeeded", job
            assert job["attempts"] == 2 and job["progress"]["worker"] == "worker-b"
            assert job["progress"]["recovered_from"] == "worker-a"
        cals = _calibrations(engine)
        assert len(cals) == 1 and cals[0][1] == "succeeded" and cals[0][2] == f"api/job/{job_id}"
        with engine.connect() as conn:
            runs = conn.execute(select(func.count()).select_from(tables.CalibrationRun)).scalar_one()
        assert runs == 12
        _, err = second.output()
        assert "recovered stalled queue job" in err
    finally:
        for p in procs:
            if p.alive():
                p.stop()
        engine.dispose()


def test_queue_app_tasks_retry_with_backoff_and_tick_periodically():
    settings = fast_settings("postgresql+psycopg://u@127.0.0.1:1/none", job_retries=3, job_retry_wait_s=4,
                             schedule_tick_s=15)
    app = build_queue_app(make_engine(settings.database_url), settings)  # nothing connects until opened
    task = app.tasks[TASK_CALIBRATE]
    assert task.queue == QUEUE and task.retry_strategy.max_attempts == 3
    assert task.retry_strategy.exponential_wait == 4
    periodic = {pt.task.name: pt.cron for pt in app.periodic_registry.periodic_tasks.values()}
    assert periodic == {TASK_SCHEDULE_TICK: "* * * * * */15", TASK_RECOVER: "* * * * * */15"}
    with pytest.raises(ValueError, match="PostgreSQL"):
        build_queue_app(make_engine("sqlite://"), settings)

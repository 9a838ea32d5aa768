"""The calibration, job and schedule routes, on SQLite (jobs in-process) and PostgreSQL (procrastinate: a real
worker in this process drains the queue): 202 + Location, the job's life, the stored calibration and its
picture, 401/403/404/422 paths."""

from __future__ import annotations

import pytest
from sqlalchemy import text

from tests.service.jobs_support import FAST_VARY, auth, drain_queue, wait_job

FAST = {"gear": "bench-uav", "vary": list(FAST_VARY)}


def _run_jobs(client, jobs_engine, jobs_settings, job_id: int) -> dict:
    """Let the backend's job runner finish job ``job_id``: in-process (SQLite) or a procrastinate worker."""
    if jobs_engine.dialect.name == "postgresql":
        with jobs_engine.connect() as conn:
            n = conn.execute(text("SELECT count(*) FROM procrastinate.procrastinate_jobs "
                                  "WHERE task_name = 'shimmylab.calibrate' AND status = 'todo'")).scalar_one()
        assert n >= 1  # deferred to the queue, not run in the API process
        drain_queue(jobs_engine, jobs_settings)
    return wait_job(client.get, job_id)


def test_calibration_job_end_to_end(jobs_client, jobs_engine, jobs_settings, api_keys):
    r = jobs_client.post("/api/v1/calibrations", json={**FAST, "runs": "all", "global": False},
                         headers=auth(api_keys["uploader"]))
    assert r.status_code == 202, r.text
    body = r.json()
    job_id = body["job_id"]
    assert r.headers["location"] == f"/api/v1/jobs/{job_id}" == body["location"]
    assert body["job"]["status"] in ("queued", "running") and body["job"]["kind"] == "calibration"
    job = _run_jobs(jobs_client, jobs_engine, jobs_settings, job_id)
    assert job["status"] == "succeeded" and job["error"] is None and job["attempts"] == 1
    assert job["progress"]["evaluations"] > 0 and job["started_at"] and job["finished_at"]
    cid = job["calibration_id"]
    assert job["links"]["calibration"] == f"/api/v1/calibrations/{cid}"

    cal = jobs_client.get(f"/api/v1/calibrations/{cid}").json()
    assert cal["status"] == "succeeded" and cal["gear"] == "bench-uav" and cal["jobs"] == [job_id]
    assert cal["trigger"] == f"api/job/{job_id}" and cal["varied"] == list(FAST_VARY)
    assert set(cal["parameters"]) == set(FAST_VARY)
    for p in cal["parameters"].values():
        assert p["value"] > 0 and p["stderr"] > 0
    assert abs(cal["correlation"]["k_lambda"]["c_theta"]) <= 1
    assert len(cal["residuals"]) == len(cal["runs"]) == 6
    assert {"frequency", "amplitude", "predicted"} <= set(cal["residuals"][0])
    assert cal["identifiability"]["singular_values"] and cal["identifiability"]["summary"]
    assert cal["redchi"] > 0 and cal["aic"] is not None and cal["bic"] is not None
    assert isinstance(cal["warnings"], list)

    png = jobs_client.get(f"/api/v1/calibrations/{cid}/plot.png")
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n" and len(png.content) > 20_000

    page = jobs_client.get("/api/v1/calibrations", params={"gear": "bench-uav", "status": "succeeded"}).json()
    assert page["total"] == 1 and page["items"][0]["id"] == cid
    assert jobs_client.get("/api/v1/calibrations", params={"gear": "other"}).json()["total"] == 0
    assert jobs_client.get("/api/v1/calibrations", params={"status": "failed"}).json()["items"] == []
    jobs = jobs_client.get("/api/v1/jobs", params={"gear": "bench-uav", "limit": 1}).json()
    assert jobs["total"] == 1 and jobs["items"][0]["id"] == job_id and jobs["limit"] == 1


def test_calibration_request_errors(jobs_client, api_keys):
    post = jobs_client.post
    assert post("/api/v1/calibrations", json=FAST).status_code == 401
    r = post("/api/v1/calibrations", json=FAST, headers=auth(api_keys["reader"]))
    assert r.status_code == 403 and r.json()["error"]["code"] == "forbidden"
    up = auth(api_keys["uploader"])
    cases = [
        ({**FAST, "method": "nelder"}, "method"),
        ({**FAST, "variant": "nonsense"}, "variant"),
        ({**FAST, "vary": ["speed"]}, "vary"),
        ({**FAST, "vary": ["bogus"]}, "vary"),
        ({**FAST, "runs": [999]}, "runs"),
        ({**FAST, "runs": [1]}, "runs"),  # 1 run cannot determine 2 parameters
        ({"gear": "paper-nlg"}, "gear"),  # no stored runs
        ({**FAST, "posterior_steps": 1}, "posterior_steps"),
        ({**FAST, "unknown": 1}, "unknown"),
    ]
    for body, field in cases:
        r = post("/api/v1/calibrations", json=body, headers=up)
        assert r.status_code == 422, (body, r.text)
        err = r.json()["error"]
        assert err["field"] == field and err["message"], (body, err)
    assert jobs_client.get("/api/v1/jobs").json()["total"] == 0  # nothing was queued


def test_missing_things_are_404(jobs_client):
    for url in ("/api/v1/jobs/999", "/api/v1/calibrations/999", "/api/v1/calibrations/999/plot.png",
                "/api/v1/schedules/bench-uav"):
        r = jobs_client.get(url)
        assert r.status_code == 404, url
        assert r.json()["error"]["code"] == "not_found"
    assert jobs_client.get("/api/v1/jobs/0").status_code == 422


def test_schedules(jobs_client, api_keys):
    assert jobs_client.get("/api/v1/schedules").json() == []
    body = {"cron": "0 3 * * *", "request": {"vary": ["k_lambda", "c_theta"]}}
    assert jobs_client.put("/api/v1/schedules/bench-uav", json=body).status_code == 401
    assert jobs_client.put("/api/v1/schedules/bench-uav", json=body, headers=auth(api_keys["uploader"])).status_code \
        == 403
    admin = auth(api_keys["admin"])
    for cron, why in (("61 * * * *", "out of range"), ("* * *", "3 fields"), ("bogus cron x y z", "not acceptable")):
        r = jobs_client.put("/api/v1/schedules/bench-uav", json={"cron": cron}, headers=admin)
        assert r.status_code == 422 and r.json()["error"]["field"] == "cron" and why in r.json()["error"]["message"]
    r = jobs_client.put("/api/v1/schedules/bench-uav", json={"cron": "0 3 * * *", "request": {"vary": ["nope"]}},
                        headers=admin)
    assert r.status_code == 422 and r.json()["error"]["field"] == "request.vary"
    r = jobs_client.put("/api/v1/schedules/no-such-gear", json=body, headers=admin)
    assert r.status_code == 404 and r.json()["error"]["code"] == "unknown_gear"
    r = jobs_client.put("/api/v1/schedules/bench-uav", json=body, headers=admin)
    assert r.status_code == 201, r.text
    out = r.json()
    assert out["cron"] == "0 3 * * *" and out["enabled"] and out["request"]["vary"] == ["k_lambda", "c_theta"]
    assert "T03:00:00" in out["next_run_at"] and out["last_enqueued_at"] is None
    r = jobs_client.put("/api/v1/schedules/bench-uav", json={"cron": "30 4 * * 1", "enabled": False}, headers=admin)
    assert r.status_code == 200 and r.json()["next_run_at"] is None
    listed = jobs_client.get("/api/v1/schedules").json()
    assert [s["gear"] for s in listed] == ["bench-uav"] and listed[0]["cron"] == "30 4 * * 1"
    assert jobs_client.get("/api/v1/schedules/bench-uav").json()["enabled"] is False


@pytest.mark.parametrize("backend", ["sqlite"])
def test_failed_calibration_has_no_plot(jobs_client, jobs_engine, api_keys):
    from service.calibrations import CalibrationRequest, run_calibration

    cid = run_calibration(jobs_engine, CalibrationRequest(gear="bench-uav", runs=[1], vary=FAST_VARY))
    cal = jobs_client.get(f"/api/v1/calibrations/{cid}").json()
    assert cal["status"] == "failed" and "cannot determine" in cal["error"]
    r = jobs_client.get(f"/api/v1/calibrations/{cid}/plot.png")
    assert r.status_code == 409 and r.json()["error"]["code"] == "calibration_not_succeeded"

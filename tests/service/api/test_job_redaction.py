"""A job's worker identities (``<kind>:<host>:<pid>``: ``progress.worker`` and, after a recovery,
``progress.recovered_from``) are cut to their kind for every reader but an admin -- in the API and on the jobs
page -- on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient
from sqlalchemy.orm import Session

from service import tables
from tests.service.api_support import auth
from tests.web.test_session import sign_in

PROGRESS = {"stage": "fit", "worker": "serve:lab-host:4242", "recovered_from": "serve:gone-host:1717", "attempt": 2}


@pytest.fixture
def job_id(engine) -> int:
    with Session(engine) as s, s.begin():
        job = tables.Job(kind="calibration", gear_name="bench-uav", status="running", request={"gear": "bench-uav"},
                         attempts=2, progress=dict(PROGRESS))
        s.add(job)
        s.flush()
        return int(job.id)


def test_recovered_job_hides_host_and_pid_below_admin(client, keys, job_id):
    for who in (None, "reader", "uploader"):
        headers = auth(keys[who]) if who else {}
        for body in (client.get(f"/api/v1/jobs/{job_id}", headers=headers).json(),
                     client.get("/api/v1/jobs", headers=headers).json()["items"][0]):
            assert body["progress"]["worker"] == "serve", (who, body)
            assert body["progress"]["recovered_from"] == "serve", (who, body)
    admin = client.get(f"/api/v1/jobs/{job_id}", headers=auth(keys["admin"])).json()
    assert admin["progress"]["recovered_from"] == PROGRESS["recovered_from"]
    assert admin["progress"]["worker"] == PROGRESS["worker"]


def test_jobs_page_hides_host_and_pid_below_admin(app, keys, job_id):
    with TestClient(app, base_url="http://testserver") as c:
        sign_in(c, keys["reader"])
        page = c.get("/jobs").text
        assert "lab-host" not in page and "gone-host" not in page

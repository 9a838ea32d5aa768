"""The use cases' errors answer through the one table (``service.api.errors.ERROR_STATUS``) with exactly the
status, code, message, field, extra keys and headers the routes once wrote by hand for them."""

from __future__ import annotations

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from service.api.errors import install_error_handlers
from service.calibration_queries import CalibrationNotFoundError
from service.calibrations import RunSelectionError
from service.errors import ConflictError, NotFoundError, ServiceError
from service.exclusions import ExcludedRunNotFoundError, ExclusionConflictError, ExclusionError
from service.jobs.requests import JobFinishedError, JobNotFoundError, NotJobOwnerError, QueueFullError
from service.jobs.schedules import ScheduleNotFoundError
from service.runs import ChannelNotFoundError, RunNotFoundError

QUEUE_FULL = QueueFullError(2, 2)

CASES = [
    (ExcludedRunNotFoundError("run 7 not found", field="run_id"), 404, "not_found", "run_id", {}),
    (ExclusionConflictError("run 7 is already included", field="run_id"), 409, "conflict", "run_id", {}),
    (RunSelectionError("runs not found: 9"), 422, "invalid_request", "runs", {}),
    (RunSelectionError("gear 'x' has no stored runs", "gear", "no_runs"), 422, "no_runs", "gear", {}),
    (QUEUE_FULL, 429, "queue_full", None, {"active": 2, "limit": 2, "retry_after": 60}),
    (JobFinishedError("job 3 is already succeeded: nothing to cancel", field="job_id"), 409, "job_finished",
     "job_id", {}),
    (JobNotFoundError("job 3 not found", field="job_id"), 404, "not_found", "job_id", {}),
    (NotJobOwnerError("job 3 was not asked for by this API key", field="job_id"), 403, "forbidden", "job_id", {}),
    (RunNotFoundError("run 5 not found", field="run_id"), 404, "not_found", "run_id", {}),
    (NotFoundError("run 5 has no stored samples", field="run_id"), 404, "not_found", "run_id", {}),
    (ChannelNotFoundError("run 5 has no channel 4 (it has 1)", field="number"), 404, "not_found", "number", {}),
    (CalibrationNotFoundError("calibration 8 not found", field="calibration_id"), 404, "not_found",
     "calibration_id", {}),
    (ConflictError("calibration 8 is failed: it has no fit to draw", code="calibration_not_succeeded",
                   field="calibration_id"), 409, "calibration_not_succeeded", "calibration_id", {}),
    (ScheduleNotFoundError("gear 'g' has no schedule", field="gear"), 404, "not_found", "gear", {}),
    (ServiceError("cron: bad", code="invalid_cron", field="cron"), 422, "invalid_cron", "cron", {}),
    (NotFoundError("gear 'g' is not registered", code="unknown_gear", field="gear"), 404, "unknown_gear", "gear",
     {}),
    (ServiceError("posterior_steps = 9000: at most 5000 (setting max_posterior_steps)",
                  code="too_many_posterior_steps", field="posterior_steps"), 422, "too_many_posterior_steps",
     "posterior_steps", {}),
]


@pytest.fixture(scope="module")
def client():
    app = FastAPI()
    install_error_handlers(app)

    @app.get("/raise/{i}")
    def raising(i: int) -> None:
        raise CASES[i][0]

    with TestClient(app, raise_server_exceptions=False) as c:
        yield c


@pytest.mark.parametrize("i", range(len(CASES)), ids=[f"{type(c[0]).__name__}-{c[2]}" for c in CASES])
def test_domain_error_answers(client, i):
    exc, status, code, field, extra = CASES[i]
    r = client.get(f"/raise/{i}")
    assert r.status_code == status, r.text
    assert r.json() == {"error": {"code": code, "message": str(exc), "field": field, **extra}}
    assert ("Retry-After" in r.headers) == ("retry_after" in extra)
    if "retry_after" in extra:
        assert r.headers["Retry-After"] == str(extra["retry_after"])


def test_old_catches_still_catch():
    """Callers that caught these errors by their old bases still do."""
    assert isinstance(ExcludedRunNotFoundError("x"), ExclusionError)
    assert isinstance(ExclusionConflictError("x"), ExclusionError)
    for cls in (RunNotFoundError, JobNotFoundError, CalibrationNotFoundError):
        assert issubclass(cls, LookupError)
    from calibration.fit import CalibrationError

    assert issubclass(RunSelectionError, CalibrationError)
    assert (QUEUE_FULL.active, QUEUE_FULL.limit) == (2, 2)

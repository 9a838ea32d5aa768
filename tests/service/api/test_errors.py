"""Errors of the REST API by layer: a bad input from the science or ingest layer (``ShimmyError``) answers
with its status from ``service.api.errors.ERROR_STATUS`` and its message; a programming error (TypeError,
KeyError, a bare ValueError, ...) is a 500 with the JSON error body -- never a 422 that hides the bug."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from calibration.errors import ConditionError, GearFileError, ShimmyError
from calibration.features import SpectrumError
from service.api.deps import get_session
from service.ingest.errors import FileTooLargeError, InvalidMetadataError, UnsupportedFormatError
from tests.service.api_support import auth

RUNS = "/api/v1/runs"


def _raising(exc: BaseException):
    def dependency():
        raise exc
        yield  # a generator dependency, like the real get_session

    return dependency


def _get(make_app, keys, exc: BaseException):
    app = make_app()
    app.dependency_overrides[get_session] = _raising(exc)
    # raise_server_exceptions=False: the client sees what a real client sees (Starlette re-raises 500s).
    with TestClient(app, raise_server_exceptions=False) as client:
        return client.get(RUNS, headers=auth(keys["reader"]))


@pytest.mark.parametrize("backend", ["sqlite"])  # error mapping does not depend on the database
@pytest.mark.parametrize("exc", [TypeError("unsupported operand"), KeyError("speed"),
                                 ValueError("could not convert string to float"), ZeroDivisionError("division"),
                                 AttributeError("'NoneType' object has no attribute 'id'")],
                         ids=lambda e: type(e).__name__)
def test_programming_error_is_a_500_with_the_json_body(make_app, keys, exc):
    r = _get(make_app, keys, exc)
    assert r.status_code == 500, r.text
    assert r.json() == {"error": {"code": "internal_error", "field": None,
                                  "message": "internal server error (logged); please report it"}}
    assert str(exc) not in r.text  # internals are logged, not sent


@pytest.mark.parametrize("backend", ["sqlite"])
@pytest.mark.parametrize("exc, status, code", [
    (ShimmyError("speed = -1 m/s: expected > 0"), 422, "invalid_input"),
    (ConditionError("speed = 0 m/s: expected > 0"), 422, "invalid_condition"),
    (GearFileError("K_theta", "K_theta = -1: expected > 0"), 422, "invalid_gear"),
    (SpectrumError("record too short: 3 s", "too_short"), 422, "too_short"),
    (InvalidMetadataError("speed: expected > 0", code="speed", field="speed"), 422, "speed"),
    (FileTooLargeError("3 MB is over the limit", code="too_large"), 413, "too_large"),
    (UnsupportedFormatError("not UFF or CSV", code="unsupported_format"), 415, "unsupported_format"),
], ids=lambda v: type(v).__name__ if isinstance(v, Exception) else None)
def test_bad_input_answers_with_its_status_and_message(make_app, keys, exc, status, code):
    r = _get(make_app, keys, exc)
    assert r.status_code == status, r.text
    error = r.json()["error"]
    assert (error["code"], error["message"]) == (code, str(exc))
    if isinstance(exc, InvalidMetadataError):
        assert (error["field"], error["kind"]) == ("speed", "invalid_metadata")

"""The gear registry's errors are service errors: the REST API answers each with its status from
``service.api.errors.ERROR_STATUS``, its stable code, ``field`` and ``key`` and, when busy, ``Retry-After``; the
registry itself knows no HTTP status."""

from __future__ import annotations

import pytest
from fastapi import FastAPI
from fastapi.testclient import TestClient

from service import gears
from service.api.errors import install_error_handlers
from service.errors import ServiceError

#: (error, status, code, field, key): the answers of the registry's errors.
CASES = [
    (gears.GearNotFoundError("unknown gear 'x'", key="name"), 404, "gear_not_found", "name", "name"),
    (gears.GearNotFoundError("gear 'x' has no version 9", key="version"), 404, "gear_not_found", "version", "version"),
    (gears.GearNotFoundError("unknown gear 'x'"), 404, "gear_not_found", None, None),
    (gears.GearInUseError("used by 2 run(s)", key="version"), 409, "gear_in_use", "version", "version"),
    (gears.GearConflictError("registered as 'y'", key="name"), 409, "gear_conflict", "name", "name"),
    (gears.InvalidGearError("[strut] E = 210: wrong unit?", key="E"), 422, "invalid_gear", "E", "E"),
    (gears.InvalidGearError("not valid TOML", key=""), 422, "invalid_gear", "file", ""),
    (gears.GearTooLargeError("over the limit", key="file"), 422, "too_large", "file", "file"),
]


def _client(exc: Exception) -> TestClient:
    app = FastAPI()
    install_error_handlers(app)

    @app.get("/boom")
    def boom() -> None:
        raise exc

    return TestClient(app, raise_server_exceptions=False)


@pytest.mark.parametrize("exc, status, code, field, key", CASES, ids=[f"{c[2]}-{c[3]}" for c in CASES])
def test_a_registry_error_answers_its_status_code_field_and_key(exc, status, code, field, key):
    assert isinstance(exc, ServiceError) and not hasattr(exc, "status")
    r = _client(exc).get("/boom")
    assert r.status_code == status, r.text
    assert r.json() == {"error": {"code": code, "message": str(exc), "field": field, "key": key}}
    assert "Retry-After" not in r.headers


def test_a_busy_registry_answers_503_with_retry_after():
    exc = gears.GearBusyError("gear 'x': concurrent registrations took the next version 5 times")
    r = _client(exc).get("/boom")
    assert r.status_code == 503 and r.headers["Retry-After"] == "1"
    assert r.json() == {"error": {"code": "gear_busy", "message": str(exc), "field": None, "key": None,
                                  "retry_after": 1}}


def test_the_registry_errors_stay_catchable_by_their_former_names():
    assert issubclass(gears.GearNotFoundError, LookupError)
    for cls in (gears.InvalidGearError, gears.GearTooLargeError, gears.GearBusyError, gears.GearNotFoundError,
                gears.GearInUseError, gears.GearConflictError):
        assert issubclass(cls, gears.GearRegistryError)

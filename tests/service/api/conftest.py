"""Fixtures of the REST API tests beyond the shared ones of ``tests/service/conftest.py``.

``calibrated``: per module and backend, a database with the bundled bench runs and one succeeded 2-parameter
calibration (read-only tests: predictions, maps).
"""

from __future__ import annotations

import shutil
from collections.abc import Iterator

import pytest

from service.calibrations import CalibrationRequest, run_calibration
from service.db import make_engine
from tests.service.jobs_support import FAST_VARY, Calibrated


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def calibrated(request: pytest.FixtureRequest, tmp_path_factory: pytest.TempPathFactory) -> Iterator[Calibrated]:
    """Per module and backend: the runs and one 2-parameter calibration (read-only tests)."""
    if request.param == "sqlite":
        path = tmp_path_factory.mktemp("calibrated") / "cal.db"
        shutil.copy(request.getfixturevalue("sqlite_jobs_template"), path)
        url, server = f"sqlite:///{path}", None
    else:
        server = request.getfixturevalue("pg_server")
        url = server.clone(request.getfixturevalue("pg_jobs_template"), "cal")
    engine = make_engine(url)
    try:
        cid = run_calibration(engine, CalibrationRequest(gear="bench-uav", vary=FAST_VARY))
    finally:
        engine.dispose()
    yield Calibrated(url, request.param, cid)
    if server is not None:
        server.release(url)

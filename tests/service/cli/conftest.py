"""Fixtures of the command-line tests: ``calibrated_url``, a SQLite database of the bundled bench runs with one
succeeded calibration of ``bench-uav`` (a 2-parameter fit, ~2 s), made once per test module."""

from __future__ import annotations

import shutil

import pytest

from service.calibrations import CalibrationRequest, run_calibration
from service.db import make_engine
from tests.service.jobs_support import FAST_VARY


@pytest.fixture(scope="module")
def calibrated_url(sqlite_jobs_template, tmp_path_factory) -> str:
    path = tmp_path_factory.mktemp("cli-calibrated") / "cal.db"
    shutil.copy(sqlite_jobs_template, path)
    url = f"sqlite:///{path}"
    engine = make_engine(url)
    try:
        run_calibration(engine, CalibrationRequest(gear="bench-uav", vary=FAST_VARY))
    finally:
        engine.dispose()
    return url

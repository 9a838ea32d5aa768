"""Shared test fixtures."""

from __future__ import annotations

import pytest

from calibration.gear import load_gear


@pytest.fixture(scope="session")
def paper_gear():
    return load_gear("paper-nlg")


@pytest.fixture(scope="session")
def bench_gear():
    return load_gear("bench-uav")

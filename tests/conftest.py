"""Shared test fixtures, and the order in which pytest-xdist hands the tests out.

With ``-n 2`` the tests are handed out as ``--dist loadgroup`` (pyproject's addopts): tests marked
``xdist_group`` go to one worker together (the browser tests share one dashboard server and one Chromium per
worker: tests/web/conftest.py), largest group first, then the other tests one by one in collection order.
That order puts the tests marked ``slow`` (and the groups holding one) first, so that a long test does not
start last and leave the other worker idle while it runs.
"""

from __future__ import annotations

import pytest

from calibration.gear import load_gear


@pytest.fixture(scope="session")
def paper_gear():
    return load_gear("paper-nlg")


@pytest.fixture(scope="session")
def bench_gear():
    return load_gear("bench-uav")


def _unit(item: pytest.Item) -> str:
    """The unit of work xdist's loadgroup hands to one worker: the test's group, or the test itself."""
    groups = sorted(str(m.args[0] if m.args else m.kwargs.get("name", "default"))
                    for m in item.iter_markers("xdist_group"))
    return "@" + "_".join(groups) if groups else item.nodeid


@pytest.hookimpl(trylast=True)
def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """Slow tests and groups holding one first (collection order otherwise); each group stays in its order."""
    slow = {_unit(item) for item in items if item.get_closest_marker("slow")}
    items.sort(key=lambda item: _unit(item) not in slow)  # stable: False (slow) first

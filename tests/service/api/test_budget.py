"""The compute budget's worker pool: a runaway computation is cut off at the budget and its worker killed, the
pool serves the next request at once, and errors cross back as they were raised."""

from __future__ import annotations

import os
import threading
import time

import pytest

from calibration.errors import ConditionError
from service.api import budget
from service.api.errors import ApiError


def _pid() -> int:
    return os.getpid()


def _sleep(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def _fail() -> None:
    raise ConditionError("the load is outside the model's domain", field="load")


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.fixture(autouse=True)
def _fresh_pool(monkeypatch):
    monkeypatch.setattr(budget, "_warm", True)  # these tasks use no compiled kernel: no warm-up
    budget.shutdown_pool()
    yield
    budget.shutdown_pool()


def test_a_runaway_computation_is_cut_off_and_its_worker_killed():
    worker = budget.run_bounded(_pid, budget_s=5.0, what="the probe")
    assert worker != os.getpid()
    t0 = time.perf_counter()
    with pytest.raises(ApiError) as err:
        budget.run_bounded(_sleep, 30.0, budget_s=0.3, what="the sleeper")
    assert 0.25 < time.perf_counter() - t0 < 2.0
    assert err.value.status == 503 and err.value.code == "over_budget" and err.value.headers["Retry-After"] == "1"
    assert budget.pool_status()["busy"] == 0
    deadline = time.monotonic() + 5.0
    while not _gone(worker) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert _gone(worker)  # the worker that ran the sleeper (the only idle one) is dead, not left computing
    assert budget.run_bounded(_pid, budget_s=5.0, what="the next") not in (worker, os.getpid())


def test_workers_are_reused_and_errors_cross_back():
    first = budget.run_bounded(_pid, budget_s=5.0, what="the probe")
    assert budget.run_bounded(_pid, budget_s=5.0, what="the probe") == first  # no fork per computation
    with pytest.raises(ConditionError, match="outside the model's domain"):
        budget.run_bounded(_fail, budget_s=5.0, what="the failure")
    assert budget.run_bounded(_pid, budget_s=5.0, what="the probe") == first  # an error does not cost the worker
    assert budget.run_bounded(lambda: os.getpid(), budget_s=5.0, what="a closure") not in (first, os.getpid())


def test_a_cancelled_computation_stops_its_worker():
    cancel = threading.Event()
    threading.Timer(0.2, cancel.set).start()
    with pytest.raises(budget.CancelledError):
        budget.run_bounded(_sleep, 30.0, budget_s=10.0, what="the sleeper", cancel=cancel)
    assert budget.pool_status()["busy"] == 0


def test_an_idle_worker_that_died_is_replaced():
    worker = budget.run_bounded(_pid, budget_s=5.0, what="the probe")
    os.kill(worker, 9)
    time.sleep(0.1)
    assert budget.run_bounded(_pid, budget_s=5.0, what="the next") not in (worker, os.getpid())

"""The compute limit's worker pool: a runaway computation is cut off at the budget and its worker killed, the
pool serves the next request at once, and errors cross back as they were raised."""

from __future__ import annotations

import os
import threading
import time
from pathlib import Path

import pytest

from calibration.errors import ConditionError, ShimmyError
from service import compute_limit
from service.api.errors import error_status
from service.errors import BusyError, ServiceError


def _pid() -> int:
    return os.getpid()


def _sleep(seconds: float) -> int:
    time.sleep(seconds)
    return os.getpid()


def _fail() -> None:
    raise ConditionError("the load is outside the model's domain", field="load")


class _TwoPartError(ShimmyError):
    """A domain error whose constructor does not take its own ``args`` back (pickle cannot rebuild it)."""

    code = "two_parts"

    def __init__(self, what: str, why: str) -> None:
        super().__init__(f"{what}: {why}")
        self.field = what


def _fail_two_part() -> None:
    raise _TwoPartError("speed", "too fast")


def _fail_service() -> None:
    raise ServiceError("no Hopf point in 30-80 m/s", code="no_hopf_point", field="speed_min", extra={"seen": [1, 2]})


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    return False


@pytest.fixture(autouse=True)
def _fresh_pool(monkeypatch):
    monkeypatch.setattr(compute_limit, "_warm", True)  # these tasks use no compiled kernel: no warm-up
    compute_limit.shutdown_pool()
    yield
    compute_limit.shutdown_pool()


def test_a_runaway_computation_is_cut_off_and_its_worker_killed():
    worker = compute_limit.run_bounded(_pid, budget_s=5.0, what="the probe")
    assert worker != os.getpid()
    t0 = time.perf_counter()
    with pytest.raises(BusyError) as err:
        compute_limit.run_bounded(_sleep, 30.0, budget_s=0.3, what="the sleeper")
    assert 0.25 < time.perf_counter() - t0 < 2.0
    assert error_status(err.value) == (503, "over_budget") and err.value.retry_after_s == 1  # Retry-After: 1
    assert compute_limit.pool_status()["busy"] == 0
    deadline = time.monotonic() + 5.0
    while not _gone(worker) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert _gone(worker)  # the worker that ran the sleeper (the only idle one) is dead, not left computing
    assert compute_limit.run_bounded(_pid, budget_s=5.0, what="the next") not in (worker, os.getpid())


def test_workers_are_reused_and_errors_cross_back():
    first = compute_limit.run_bounded(_pid, budget_s=5.0, what="the probe")
    assert compute_limit.run_bounded(_pid, budget_s=5.0, what="the probe") == first  # no fork per computation
    with pytest.raises(ConditionError, match="outside the model's domain"):
        compute_limit.run_bounded(_fail, budget_s=5.0, what="the failure")
    assert compute_limit.run_bounded(_pid, budget_s=5.0, what="the probe") == first  # an error does not cost the worker
    assert compute_limit.run_bounded(lambda: os.getpid(), budget_s=5.0, what="a closure") not in (first, os.getpid())


def test_a_cancelled_computation_stops_its_worker():
    cancel = threading.Event()
    threading.Timer(0.2, cancel.set).start()
    with pytest.raises(compute_limit.CancelledError):
        compute_limit.run_bounded(_sleep, 30.0, budget_s=10.0, what="the sleeper", cancel=cancel)
    assert compute_limit.pool_status()["busy"] == 0


def _wait_until_dead(pid: int, timeout_s: float = 10.0) -> None:
    """Until the killed process ``pid`` has ended (a zombie or gone): a SIGKILL takes effect later on a loaded
    machine, and until then the pool rightly sees a live worker."""
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        try:
            if Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] == "Z":
                return
        except (FileNotFoundError, ProcessLookupError):
            return
        time.sleep(0.02)


def test_an_idle_worker_that_died_is_replaced():
    worker = compute_limit.run_bounded(_pid, budget_s=5.0, what="the probe")
    os.kill(worker, 9)
    _wait_until_dead(worker)
    assert compute_limit.run_bounded(_pid, budget_s=5.0, what="the next") not in (worker, os.getpid())


def test_domain_errors_cross_the_pool_with_their_class_code_field_and_extra():
    with pytest.raises(ServiceError) as err:
        compute_limit.run_bounded(_fail_service, budget_s=5.0, what="the failure")
    assert (err.value.code, err.value.field, err.value.extra) == ("no_hopf_point", "speed_min", {"seen": [1, 2]})
    assert str(err.value) == "no Hopf point in 30-80 m/s"
    with pytest.raises(_TwoPartError) as err2:  # not picklable as it is: rebuilt as its own class in the parent
        compute_limit.run_bounded(_fail_two_part, budget_s=5.0, what="the failure")
    assert str(err2.value) == "speed: too fast" and err2.value.field == "speed"
    assert error_status(err2.value) == (422, "two_parts")

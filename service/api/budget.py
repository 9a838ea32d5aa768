"""A wall-time budget for the heavy computations of the REST API (predictions, stability maps).

The computation runs in a **forked child process**; the request's thread waits for its answer on a pipe,
polling every :data:`POLL_S`. When the budget (setting ``compute_time_budget_s``) ends first, or the client
has gone away (``cancel`` is set by the route, which watches the connection), the child is killed
(SIGKILL), which is what actually stops the CPU work -- a thread cannot be stopped, and the science layer's
loops (the critical-speed search, the map's grid, numba kernels) have no checkpoints. The answer is then 503
``over_budget`` with ``Retry-After`` and the reason (or nothing, for a client that is gone).

Fork (not spawn) keeps the start cheap -- tens of ms (56 ms per call measured on a loaded 2-core machine,
against seconds to re-import and re-compile in a spawned process), paid by cold computations only (cached
answers never fork): the child inherits the imported modules, the numba
functions already compiled and the loaded gear and calibration; it only computes and sends back a
picklable result, touching no database, lock or socket of the parent. What a child compiles is lost with
it, so the parent compiles the science layer's numba kernels once (:func:`warm_up`, before the first
fork; about 1 s from numba's disk cache, much longer on a cold cache) and that time is not counted in
any budget; ``shimmylab serve`` starts it in the background at start (:func:`start_warm_up`). A budget
of 0 runs the computation in the calling thread (no limit).
"""

from __future__ import annotations

import asyncio
import math
import multiprocessing
import pickle
import threading
import time
from collections.abc import Awaitable, Callable
from typing import Any, TypeVar

from fastapi import Request
from fastapi.concurrency import run_in_threadpool

from calibration.errors import ShimmyError
from service.api.errors import ApiError, error_status

T = TypeVar("T")
#: How often the waiting thread looks at the pipe, the deadline and the cancel flag [s].
POLL_S = 0.02


_warm_lock = threading.Lock()
_warm = False


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels of maps, Hopf curves, critical speeds, modes and the
    bench forward model in this process, once: a tiny map with curves, a critical-speed search, and the
    predicted features of a lateral + torsion run that is stable (expected Welch spectrum, bending peak) and
    one that is not (limit-cycle simulation), on the bench gear. Without the last two every forked prediction
    with features compiled them again (2-7 s a request)."""
    global _warm
    with _warm_lock:
        if _warm:
            return
        from calibration.gear import load_gear
        from calibration.hopf import critical_speeds
        from calibration.maps import stability_map

        gear = load_gear("bench-uav")
        stability_map(gear, ("speed", 5.0, 60.0), ("load", 10.0, 400.0), nx=5, ny=5, curves=True)
        critical_speeds(gear, (2.0, 60.0), samples=16, strut_outer_length=0.2)
        from dataclasses import replace

        from calibration.bench import BenchRuns, Channel, nominal_coefficients, predict_channels

        channels = ((Channel("lateral", 0.08), Channel("torsion", 0.05)),)
        for load in (70.0, 250.0):  # stable and unstable at 12 m/s on the bench gear
            runs = BenchRuns.from_records(gear, [{"strut_outer_length": 0.125, "speed": 12.0, "load": load}])
            predict_channels(gear, replace(runs, channels=channels), nominal_coefficients(gear))
        _warm = True


def start_warm_up(report: Callable[[str], None]) -> threading.Thread:
    """:func:`warm_up` on a daemon thread at server start, so that the first request finds the kernels compiled
    (a fresh install's first prediction otherwise waited 7-11 s for them); ``report`` gets one line when it ends,
    with its time or why it failed (then the first request warms up, as without this). A request that arrives
    during the warm-up waits for it on the lock."""

    def run() -> None:
        t0 = time.perf_counter()
        try:
            warm_up()
            report(f"warm-up: prediction kernels ready in {time.perf_counter() - t0:.1f} s")
        except Exception as exc:  # noqa: BLE001 -- the server serves either way
            report(f"warm-up skipped ({type(exc).__name__}: {exc}); the first prediction compiles its kernels")

    thread = threading.Thread(target=run, name="shimmylab-warm-up", daemon=True)
    thread.start()
    return thread


class CancelledError(Exception):
    """The client went away: the computation was stopped."""


def _portable(exc: BaseException) -> BaseException:
    """``exc``, or an equivalent that survives pickling (an :class:`ApiError` or a lower-layer error keeps its
    status and code)."""
    if isinstance(exc, ApiError):
        return _RemoteApiError(exc.status, exc.code, exc.message, exc.field, exc.headers, exc.extra)
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - a custom __init__: rebuilt from its text and code
        if isinstance(exc, ShimmyError):
            status, code = error_status(exc)
            return _RemoteApiError(status, code, str(exc), getattr(exc, "field", None), {}, {})
        return RuntimeError(f"{type(exc).__name__}: {exc}")


class _RemoteApiError(Exception):
    """An :class:`ApiError` in transit from the child (plain arguments, so it pickles)."""

    def api_error(self) -> ApiError:
        status, code, message, field, headers, extra = self.args
        return ApiError(status, code, message, field=field, headers=headers, extra=extra)


def _child(send: Any, fn: Callable[..., Any], args: tuple) -> None:
    try:
        out: tuple[str, Any] = ("ok", fn(*args))
    except BaseException as exc:  # noqa: BLE001 - everything is sent back to the parent
        out = ("error", _portable(exc))
    try:
        send.send_bytes(pickle.dumps(out))
    except Exception as exc:  # noqa: BLE001 - an unpicklable result
        send.send_bytes(pickle.dumps(("error", RuntimeError(f"the answer could not be sent back: {exc}"))))
    finally:
        send.close()


def over_budget(budget_s: float, what: str) -> ApiError:
    """The 503 of a computation that did not end within ``budget_s`` [s]."""
    retry = max(1, math.ceil(budget_s))
    return ApiError(503, "over_budget", f"{what} did not finish within the time budget of {budget_s:g} s (setting "
                    "compute_time_budget_s) and was stopped; ask for less (a coarser grid, fewer conditions, a "
                    f"narrower speed range) or retry in {retry} s", headers={"Retry-After": str(retry)},
                    extra={"budget_s": budget_s, "retry_after": retry})


def run_bounded(fn: Callable[..., T], *args: Any, budget_s: float, what: str,
                cancel: threading.Event | None = None) -> T:
    """``fn(*args)`` in a forked child, killed at the end of ``budget_s`` [s] or when ``cancel`` is set.

    Blocking: call from a worker thread. An exception of ``fn`` is raised here (pickled across).

    Raises
    ------
    ApiError
        503 ``over_budget`` (with ``Retry-After``) when the budget ends first.
    CancelledError
        ``cancel`` was set (the client disconnected).
    """
    if budget_s <= 0:
        return fn(*args)
    warm_up()
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, fn, args), daemon=True)
    deadline = time.monotonic() + budget_s
    answered = False
    proc.start()
    send.close()
    try:
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise over_budget(budget_s, what)
            if cancel is not None and cancel.is_set():
                raise CancelledError(what)
            if recv.poll(min(POLL_S, remaining)):
                try:
                    status, value = pickle.loads(recv.recv_bytes())
                except EOFError:
                    raise RuntimeError(f"{what}: the worker process ended without an answer "
                                       f"(exit code {proc.exitcode})") from None
                answered = True
                if status == "error":
                    raise value.api_error() if isinstance(value, _RemoteApiError) else value
                return value
            if not proc.is_alive() and not recv.poll(0):
                raise RuntimeError(f"{what}: the worker process died (exit code {proc.exitcode})")
    finally:
        recv.close()
        if not answered:  # over budget, cancelled or failed: stop the CPU work now
            proc.kill()
            proc.join(1.0)
        # an answered child exits by itself; multiprocessing reaps it at the next start (no wait here)


async def bounded(request: Request, fn: Callable[..., T], *args: Any, budget_s: float, what: str,
                  once: tuple[Any, Any] | None = None) -> T:
    """:func:`run_bounded` from a route: waits in the thread pool and stops the child when the client goes away.

    ``once = (cache, key)``: the result is ``cache.get_or_compute(key, ...)`` (a
    :class:`service.api._cache.ComputeOnce`), so that concurrent requests of the same key compute once.
    """
    cancel = threading.Event()

    def call() -> T:
        return run_bounded(fn, *args, budget_s=budget_s, what=what, cancel=cancel)

    target = call if once is None else (lambda: once[0].get_or_compute(once[1], call))
    task: Awaitable[T] = asyncio.ensure_future(run_in_threadpool(target))
    try:
        while True:
            done, _ = await asyncio.wait({task}, timeout=0.25)  # type: ignore[arg-type]
            if done:
                return task.result()  # type: ignore[union-attr]
            if await request.is_disconnected():
                cancel.set()
    except CancelledError:
        raise ApiError(400, "client_disconnected", f"the client went away: {what} was stopped") from None
    finally:
        cancel.set()

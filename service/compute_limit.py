"""A wall-time limit for the heavy computations (predictions, stability maps, limit cycles), the pool of worker
processes that runs them, and the warm-up of their numba kernels.

The computation runs in a **worker process**; the calling thread waits for its answer on a socket pair,
polling every :data:`POLL_S`. When the limit (setting ``compute_time_budget_s``) ends first, or the caller
cancels (``cancel`` is set, e.g. by a REST route whose client has gone away), the worker is killed (SIGKILL),
which is what actually stops the CPU work -- a thread cannot be stopped, and the science layer's loops (the
critical-speed search, the map's grid, numba kernels) have no checkpoints. The caller then gets a
:class:`service.errors.BusyError` ``over_budget`` with ``retry_after_s`` (the REST API's 503 with
``Retry-After``), or :class:`CancelledError`.

The workers are **pre-forked and reused**: :data:`POOL_SIZE` idle workers wait for tasks (the function and
its arguments, pickled: 14 kB and 0.3 ms for a prediction), so a cheap computation pays a pickle round trip
instead of a fork (30-60 ms measured on the loaded 2-core machine, the largest part of an uncached
prediction). A worker that answered goes back to the pool; a killed one is replaced by a fork on a background
thread, as are the workers missing after a burst of concurrent computations (beyond the idle ones, a
computation forks its own worker). A worker inherits the imported modules and the numba functions already
compiled: the parent compiles the science layer's kernels once (:func:`warm_up`, before the first fork; about
1 s from numba's disk cache, much longer on a cold cache), and that time is not counted in any limit;
``shimmylab serve`` starts it, then forks the pool, in the background at start (:func:`start_warm_up`). A
worker touches no database, lock or socket of the parent; it ends when told, when its parent ends, or after
:data:`MAX_TASKS` tasks (replaced by a fresh fork). A function or argument that does not pickle runs in a
child forked for it alone. A limit of 0 runs the computation in the calling thread (no limit).

An exception of the computation is raised in the caller as it was raised: pickled across, or, for a
:class:`calibration.errors.ShimmyError` whose constructor does not take its ``args`` back, rebuilt as the same
class with its attributes (a domain error keeps its ``code``, ``field`` and ``extra``).
"""

from __future__ import annotations

import atexit
import contextlib
import importlib
import math
import multiprocessing
import os
import pickle
import signal
import threading
import time
from collections.abc import Callable
from multiprocessing.connection import Connection, Pipe
from typing import Any, TypeVar

from calibration.errors import ShimmyError
from service.errors import BusyError

T = TypeVar("T")
#: How often the waiting thread looks at the pipe, the deadline and the cancel flag [s].
POLL_S = 0.02


_warm_lock = threading.Lock()
_warm = False


def warm_up() -> None:
    """Compile (or load from numba's cache) the kernels of maps, Hopf curves, critical speeds, modes and the
    bench forward model in this process, once: a tiny map with curves, a critical-speed search, and the
    predicted features of a lateral + torsion run that is stable (expected Welch spectrum, bending peak) and
    one that is not (limit-cycle simulation), and a short limit-cycle branch (collocation kernels), on the bench
    gear. Without these every forked prediction with features compiled them again (2-7 s a request)."""
    global _warm
    with _warm_lock:
        if _warm:
            return
        from dataclasses import replace

        from calibration.bench import BenchRuns, Channel, nominal_coefficients, predict_channels
        from calibration.cycles import orbit_at
        from calibration.gear import load_gear
        from calibration.hopf import critical_speeds
        from calibration.maps import stability_map

        gear = load_gear("bench-uav")
        stability_map(gear, ("speed", 5.0, 60.0), ("load", 10.0, 400.0), nx=5, ny=5, curves=True)
        critical_speeds(gear, (2.0, 60.0), samples=16, strut_outer_length=0.2)

        channels = ((Channel("lateral", 0.08), Channel("torsion", 0.05)),)
        for load in (70.0, 250.0):  # stable and unstable at 12 m/s on the bench gear
            runs = BenchRuns.from_records(gear, [{"strut_outer_length": 0.125, "speed": 12.0, "load": load}])
            predict_channels(gear, replace(runs, channels=channels), nominal_coefficients(gear))
        # the collocation kernels (and the point kernels of the model and of l1) a limit-cycle prediction uses
        orbit_at(gear, 12.0, (0.6, 48.0), strut_outer_length=0.125, load=250.0, fast=True)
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
            ready = time.perf_counter() - t0
            _refill()
            report(f"warm-up: prediction kernels ready in {ready:.1f} s; {pool_status()['idle']} compute workers "
                   "forked")
        except Exception as exc:  # noqa: BLE001 -- the server serves either way
            report(f"warm-up skipped ({type(exc).__name__}: {exc}); the first prediction compiles its kernels")

    thread = threading.Thread(target=run, name="shimmylab-warm-up", daemon=True)
    thread.start()
    return thread


class CancelledError(Exception):
    """The caller cancelled (a REST client went away): the computation was stopped."""


def _portable(exc: BaseException) -> BaseException:
    """``exc``, or a stand-in that survives pickling: a :class:`calibration.errors.ShimmyError` travels as a
    :class:`_RemoteError` (rebuilt as its own class in the parent), anything else as a RuntimeError."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:  # noqa: BLE001 - a constructor that does not take its own args back
        if isinstance(exc, ShimmyError):
            return _RemoteError(type(exc).__module__, type(exc).__qualname__, exc.args, dict(vars(exc)), str(exc))
        return RuntimeError(f"{type(exc).__name__}: {exc}")


class _RemoteError(Exception):
    """A domain error in transit from a worker: its class (module and name), args and attributes, so that the
    parent raises the same class without calling its constructor."""

    def rebuilt(self) -> BaseException:
        """The error as it was raised in the worker (a RuntimeError with its text if its class is not found)."""
        module, name, args, state, text = self.args
        try:
            cls: Any = importlib.import_module(module)
            for part in name.split("."):
                cls = getattr(cls, part)
            exc = cls.__new__(cls)
            exc.args = args
            exc.__dict__.update(state)
            return exc
        except Exception:  # noqa: BLE001 - the class is gone: its text survives
            return RuntimeError(f"{name}: {text}")


def _raised(value: BaseException) -> BaseException:
    """The exception to raise for an error answer of a worker."""
    return value.rebuilt() if isinstance(value, _RemoteError) else value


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


def over_budget(budget_s: float, what: str) -> BusyError:
    """The error of a computation that did not end within ``budget_s`` [s]: ``over_budget``, retry after the
    limit rounded up [s] (the REST API's 503 with ``Retry-After``)."""
    retry = max(1, math.ceil(budget_s))
    return BusyError(f"{what} did not finish within the time budget of {budget_s:g} s (setting "
                     "compute_time_budget_s) and was stopped; ask for less (a coarser grid, fewer conditions, a "
                     f"narrower speed range) or retry in {retry} s", code="over_budget", retry_after_s=retry,
                     extra={"budget_s": budget_s})


class _Worker:
    """A pre-forked worker process: it waits on its end of a socket pair for pickled ``(fn, args)`` tasks and
    answers each with a pickled ``("ok", value)`` or ``("error", exception)``."""

    def __init__(self, pid: int, conn: Connection) -> None:
        self.pid = pid
        self.conn = conn
        self.tasks = 0

    def alive(self) -> bool:
        """The process still runs (a dead one is reaped here)."""
        try:
            pid, _ = os.waitpid(self.pid, os.WNOHANG)
        except ChildProcessError:
            return False
        return pid == 0

    def kill(self) -> None:
        """Stop the process at once (SIGKILL) and reap it."""
        with contextlib.suppress(OSError):
            self.conn.close()
        with contextlib.suppress(ProcessLookupError):
            os.kill(self.pid, signal.SIGKILL)
        with contextlib.suppress(ChildProcessError):
            os.waitpid(self.pid, 0)

    def retire(self) -> None:
        """Let an idle worker end by itself (the stop message), without waiting for it."""
        try:
            self.conn.send_bytes(_STOP)
            self.conn.close()
        except OSError:
            self.kill()
            return
        threading.Thread(target=self._reap, name="shimmylab-worker-reap", daemon=True).start()

    def _reap(self) -> None:
        deadline = time.monotonic() + 5.0
        while time.monotonic() < deadline:
            if not self.alive():
                return
            time.sleep(0.05)
        self.kill()


#: The stop message of an idle worker.
_STOP = b"stop"
#: Idle pre-forked workers kept ready [-]: one per core of the machine this was tuned on (2 cores); more
#: concurrent computations fork further workers on demand, kept when one of the idle ones is missing.
POOL_SIZE = 2
#: Tasks a worker runs before it is replaced by a fresh fork (which inherits the parent's current modules) [-].
MAX_TASKS = 500
_pool_lock = threading.Lock()
_idle: list[_Worker] = []
_busy: set[_Worker] = set()
_pool_pid = os.getpid()


def _serve(conn: Connection, parent: int) -> None:
    """A worker's loop: run each task received on ``conn`` and send its answer back; end on the stop message,
    when the parent's end closes, or when the parent has gone (re-parented)."""
    while True:
        if not conn.poll(1.0):
            if os.getppid() != parent:
                return
            continue
        try:
            msg = conn.recv_bytes()
        except (EOFError, OSError):
            return
        if msg == _STOP:
            return
        try:
            fn, args = pickle.loads(msg)
            out: tuple[str, Any] = ("ok", fn(*args))
        except BaseException as exc:  # noqa: BLE001 - everything is sent back to the parent
            out = ("error", _portable(exc))
        try:
            data = pickle.dumps(out, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # noqa: BLE001 - an unpicklable result
            data = pickle.dumps(("error", RuntimeError(f"the answer could not be sent back: {exc}")))
        try:
            conn.send_bytes(data)
        except OSError:
            return


def _fork_worker() -> _Worker:
    """A new worker, forked from this process as it is now (modules imported, kernels compiled)."""
    ours, theirs = Pipe(duplex=True)
    with _pool_lock:
        others = [w.conn for w in (*_idle, *_busy)]
        pid = os.fork()
        if pid == 0:  # the child: only this thread survives the fork
            code = 0
            try:
                signal.signal(signal.SIGINT, signal.SIG_DFL)
                signal.signal(signal.SIGTERM, signal.SIG_DFL)
                ours.close()
                for c in others:  # the siblings' ends: their EOF must not depend on this process
                    with contextlib.suppress(OSError):
                        c.close()
                _serve(theirs, os.getppid())
            except BaseException:  # noqa: BLE001 - a worker never returns into the parent's code
                code = 1
            finally:
                os._exit(code)
    theirs.close()
    return _Worker(pid, ours)


def _acquire(fresh: bool = False) -> _Worker:
    """An idle worker (forked now when none is ready, or when ``fresh``), marked busy."""
    global _pool_pid
    with _pool_lock:
        if _pool_pid != os.getpid():  # a forked copy of this module: the parent's workers are not ours
            _idle.clear()
            _busy.clear()
            _pool_pid = os.getpid()
        while _idle and not fresh:
            w = _idle.pop()
            if w.alive():
                _busy.add(w)
                return w
            w.kill()
    w = _fork_worker()
    with _pool_lock:
        _busy.add(w)
    return w


def _release(w: _Worker, healthy: bool) -> None:
    """Back to the idle workers after an answer (or retired: pool full, too many tasks), or killed."""
    with _pool_lock:
        _busy.discard(w)
        keep = healthy and w.tasks < MAX_TASKS and len(_idle) < POOL_SIZE
        if keep:
            _idle.append(w)
    if not healthy:
        w.kill()
        _refill_later()
    elif not keep:
        w.retire()
        _refill_later()


def _refill() -> None:
    """Fork workers until :data:`POOL_SIZE` exist, idle or busy (after the warm-up: they inherit the compiled
    kernels)."""
    while True:
        with _pool_lock:
            if len(_idle) + len(_busy) >= POOL_SIZE:
                return
        w = _fork_worker()
        with _pool_lock:
            if len(_idle) + len(_busy) < POOL_SIZE:
                _idle.append(w)
                continue
        w.retire()
        return


def _refill_later() -> None:
    """:func:`_refill` on a daemon thread (a request never waits for it)."""
    threading.Thread(target=_refill, name="shimmylab-worker-fork", daemon=True).start()


def pool_status() -> dict[str, int]:
    """Idle and busy pre-forked workers of this process [-] (a busy one is computing a request)."""
    with _pool_lock:
        return {"idle": len(_idle), "busy": len(_busy)}


def shutdown_pool() -> None:
    """Stop every worker of this process (at exit; also for tests)."""
    with _pool_lock:
        workers = [*_idle, *_busy]
        _idle.clear()
        _busy.clear()
    for w in workers:
        w.kill()


atexit.register(shutdown_pool)


def _await_answer(conn: Any, deadline: float, budget_s: float, what: str, cancel: threading.Event | None,
                  gone: Callable[[], str | None]) -> None:
    """Wait until ``conn`` holds the worker's answer; raise the over-budget error at ``deadline`` [monotonic s],
    :class:`CancelledError` on ``cancel``, a RuntimeError with ``gone()`` once the worker died (None: alive)."""
    while (remaining := deadline - time.monotonic()) > 0:
        if cancel is not None and cancel.is_set():
            raise CancelledError(what)
        if conn.poll(min(POLL_S, remaining)):
            return
        if (message := gone()) is not None:
            raise RuntimeError(f"{what}: {message}")
    raise over_budget(budget_s, what)


def run_bounded(fn: Callable[..., T], *args: Any, budget_s: float, what: str,
                cancel: threading.Event | None = None) -> T:
    """``fn(*args)`` in a pre-forked worker process, killed at the end of ``budget_s`` [s] or when ``cancel``
    is set.

    Blocking: call from a worker thread. An exception of ``fn`` is raised here (pickled across). ``fn`` and
    ``args`` are pickled to the worker (a module-level function and plain data); what does not pickle runs in a
    child forked for it alone, as before the pool.

    Raises
    ------
    BusyError
        ``over_budget`` (with ``retry_after_s``) when the budget ends first.
    CancelledError
        ``cancel`` was set (the caller cancelled).
    """
    if budget_s <= 0:
        return fn(*args)
    warm_up()
    deadline = time.monotonic() + budget_s
    try:
        task = pickle.dumps((fn, args), protocol=pickle.HIGHEST_PROTOCOL)
    except Exception:  # noqa: BLE001 - a closure or an unpicklable argument
        return _run_forked(fn, args, deadline, budget_s, what, cancel)
    w = _acquire()
    healthy = False
    try:
        try:
            w.conn.send_bytes(task)
        except OSError:  # an idle worker that died since its last answer: a fresh one
            _release(w, healthy=False)
            w = _acquire(fresh=True)
            w.conn.send_bytes(task)
        w.tasks += 1
        _await_answer(w.conn, deadline, budget_s, what, cancel,
                      lambda: None if w.alive() else "the worker process died")
        try:
            status, value = pickle.loads(w.conn.recv_bytes())
        except (EOFError, OSError):
            raise RuntimeError(f"{what}: the worker process ended without an answer") from None
        healthy = True
        if status == "error":
            raise _raised(value)
        return value
    finally:
        _release(w, healthy)  # over budget, cancelled or failed: killed now, which stops the CPU work


def _run_forked(fn: Callable[..., T], args: tuple, deadline: float, budget_s: float, what: str,
                cancel: threading.Event | None) -> T:
    """``fn(*args)`` in a child forked for it (it inherits ``fn`` and ``args``: nothing is pickled on the way
    in), killed at ``deadline`` or on ``cancel``."""
    ctx = multiprocessing.get_context("fork")
    recv, send = ctx.Pipe(duplex=False)
    proc = ctx.Process(target=_child, args=(send, fn, args), daemon=True)
    answered = False
    proc.start()
    send.close()
    try:
        _await_answer(recv, deadline, budget_s, what, cancel, lambda: None if proc.is_alive() or recv.poll(0) else
                      f"the worker process died (exit code {proc.exitcode})")
        try:
            status, value = pickle.loads(recv.recv_bytes())
        except EOFError:
            raise RuntimeError(f"{what}: the worker process ended without an answer "
                               f"(exit code {proc.exitcode})") from None
        answered = True
        if status == "error":
            raise _raised(value)
        return value
    finally:
        recv.close()
        if not answered:  # over budget, cancelled or failed: stop the CPU work now
            proc.kill()
            proc.join(1.0)
        # an answered child exits by itself; multiprocessing reaps it at the next start (no wait here)

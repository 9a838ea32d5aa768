"""What the compute routes (predictions, stability maps, limit cycles) share: the app's calibration store, and
the bridge from an async route to a blocking use case that stops when the client goes away."""

from __future__ import annotations

import asyncio
import threading
from collections.abc import Callable
from typing import Any, TypeVar

from fastapi import Request
from fastapi.concurrency import run_in_threadpool

from service.api.errors import ApiError
from service.compute_limit import CancelledError
from service.prediction_cache import CalibrationStore

T = TypeVar("T")


def calibration_store(request: Request) -> CalibrationStore:
    """The app's :class:`~service.prediction_cache.CalibrationStore` (``app.state.calibration_store``, built in
    the app's lifespan)."""
    return request.app.state.calibration_store


async def computed(request: Request, use_case: Callable[..., T], *args: Any) -> T:
    """``use_case(*args, cancel=event)`` in the thread pool; ``event`` is set when the client goes away, which
    stops the computation's worker process (:func:`service.compute_limit.run_bounded`).

    Raises
    ------
    ApiError
        400 ``client_disconnected`` when the client went away (nobody reads the answer).
    """
    cancel = threading.Event()
    task = asyncio.ensure_future(run_in_threadpool(use_case, *args, cancel=cancel))
    try:
        while True:
            done, _ = await asyncio.wait({task}, timeout=0.25)
            if done:
                return task.result()
            if await request.is_disconnected():
                cancel.set()
    except CancelledError as exc:
        raise ApiError(400, "client_disconnected", f"the client went away: {exc} was stopped") from None
    finally:
        cancel.set()

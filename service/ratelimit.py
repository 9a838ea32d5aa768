"""A simple in-memory token-bucket rate limiter, per client (API key or address).

Each client has a bucket of ``capacity`` tokens that refills at ``rate_per_minute / 60`` tokens per second;
a request takes one token and is refused (HTTP 429 at the API) when the bucket is empty, with the time
until the next token. The state lives in one process (one uvicorn worker): with several processes each
enforces the limit on its own. Idle buckets are dropped so that the memory stays bounded.
"""

from __future__ import annotations

import re
import threading
import time
import urllib.parse
from collections.abc import Callable
from dataclasses import dataclass


@dataclass
class _Bucket:
    tokens: float
    updated: float


class TokenBucketLimiter:
    """Token buckets keyed by client.

    Parameters
    ----------
    rate_per_minute : int
        Sustained rate [1/min]; 0 disables the limiter (every request allowed).
    capacity : int, optional
        Burst size [requests]; default ``rate_per_minute`` (a client may use a minute's allowance at once).
    clock : callable, optional
        Monotonic time source [s] (tests).
    max_clients : int
        Buckets kept before full (and idle) buckets are dropped.
    """

    def __init__(self, rate_per_minute: int, capacity: int | None = None, *,
                 clock: Callable[[], float] = time.monotonic, max_clients: int = 10_000) -> None:
        self.rate = max(0, int(rate_per_minute)) / 60.0
        self.capacity = float(capacity if capacity is not None else max(1, int(rate_per_minute)))
        self.clock = clock
        self.max_clients = max_clients
        self._buckets: dict[str, _Bucket] = {}
        self._lock = threading.Lock()

    @property
    def enabled(self) -> bool:
        """False when the rate is 0 (no limit)."""
        return self.rate > 0

    def acquire(self, client: str) -> float:
        """Take a token for ``client``; return 0 when allowed, else the wait until a token is free [s]."""
        if not self.enabled:
            return 0.0
        now = self.clock()
        with self._lock:
            bucket = self._buckets.get(client)
            if bucket is None:
                if len(self._buckets) >= self.max_clients:
                    self._evict(now)
                bucket = self._buckets[client] = _Bucket(self.capacity, now)
            else:
                bucket.tokens = min(self.capacity, bucket.tokens + (now - bucket.updated) * self.rate)
                bucket.updated = now
            if bucket.tokens >= 1.0:
                bucket.tokens -= 1.0
                return 0.0
            return (1.0 - bucket.tokens) / self.rate

    def _evict(self, now: float) -> None:
        full = [k for k, b in self._buckets.items() if b.tokens + (now - b.updated) * self.rate >= self.capacity]
        for k in full:
            del self._buckets[k]
        if len(self._buckets) >= self.max_clients:  # all busy: forget the oldest half
            for k in sorted(self._buckets, key=lambda k: self._buckets[k].updated)[: self.max_clients // 2]:
                del self._buckets[k]


#: Paths of the expensive reads (model computations and rendered plots), below ``/api/v1``.
_EXPENSIVE_PATH = re.compile(r"^/api/v1/(predictions|stability-map|limit-cycles|calibrations/[^/]+/plot\.png)/?$")
_SPECTRUM_PATH = re.compile(r"^/api/v1/runs/[^/]+/(channels/[^/]+/)?spectrum/?$")
_RUN_TABLE_PATH = re.compile(r"^/api/v1/runs/?$")


def _formats(query: str) -> set[str]:
    """The ``format`` values of ``query`` as the route parses them (percent-decoded: ``format=%70ng`` is png)."""
    return {v.strip().lower() for v in urllib.parse.parse_qs(query, keep_blank_values=True).get("format", [])}


def is_expensive(method: str, path: str, query: str, accept: str) -> bool:
    """True for the requests limited by ``expensive_rate_limit_per_minute``: ``/predictions`` (GET, POST),
    ``/stability-map``, ``/limit-cycles``, ``/calibrations/{id}/plot.png``, a run's or a channel's spectrum as PNG
    (``format=png``, percent-encoded or not, or an ``Accept`` of images without JSON) and the run table as CSV or
    Parquet (``GET /runs?format=csv``: every matching run, not one page). Preflights (OPTIONS) and HEAD are
    not."""
    if method not in ("GET", "POST"):
        return False
    if _EXPENSIVE_PATH.match(path):
        return True
    if _RUN_TABLE_PATH.match(path):
        return bool({"csv", "parquet"} & _formats(query))
    if _SPECTRUM_PATH.match(path):
        formats = _formats(query)
        if "png" in formats:
            return True
        return "json" not in formats and ("image/png" in accept or "image/*" in accept) and \
            "application/json" not in accept
    return False

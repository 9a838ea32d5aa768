"""Per-app caches of predictions, stability maps and limit cycles: loaded calibrations, resolved "latest",
nominal gears, results.

Calibration rows are immutable, so a calibration loaded once -- its fit result and its gear file --
stays valid for the life of the process: an LRU by calibration id is safe. ``latest`` of a gear is a query;
it is remembered for ``latest_calibration_ttl_s`` so that a hot prediction does not touch the database,
and a new calibration is picked up within that time; so is the latest version of a gear asked for its nominal
coefficients (``calibration=nominal``). Results (predictions, maps) are cached by calibration
id and the (rounded) inputs; a computation that several requests need at once runs once (per-key lock).

The REST app keeps one :class:`CalibrationStore` on ``app.state.calibration_store`` (built in its lifespan), so
apps on different databases never share entries. The caches are :mod:`cachetools`' LRU and TTL
caches; only the compute-once lock (:class:`ComputeOnce`) is written here.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Hashable
from dataclasses import dataclass
from typing import Any, Generic, TypeVar

import cachetools
from sqlalchemy import Engine

from calibration.fit import CalibrationResult
from calibration.gear import Gear
from service import gears, tables
from service.calibrations import gear_of_row, get_calibration, latest_calibration, result_of_row
from service.db import session_scope
from service.errors import NotFoundError, ServiceError
from service.settings import Settings

V = TypeVar("V")


class ComputeOnce(Generic[V]):
    """A thread-safe :class:`cachetools.LRUCache` of at most ``maxsize`` entries (0: caches nothing) whose
    :meth:`get_or_compute` runs a missing entry's computation once, however many threads ask at the same time."""

    def __init__(self, maxsize: int) -> None:
        self.maxsize = int(maxsize)
        self._data: cachetools.LRUCache[Hashable, V] = cachetools.LRUCache(max(1, self.maxsize))
        self._lock = threading.Lock()
        self._key_locks: dict[Hashable, threading.Lock] = {}
        self.hits = 0
        self.misses = 0

    def get(self, key: Hashable) -> V | None:
        """The entry of ``key`` (now the most recent), or None; counted in :attr:`hits` / :attr:`misses`."""
        with self._lock:
            value = self._data.get(key)
            if value is None:
                self.misses += 1
            else:
                self.hits += 1
            return value

    def put(self, key: Hashable, value: V) -> None:
        """Store ``value`` under ``key``, evicting the least recent entry beyond ``maxsize``."""
        if self.maxsize > 0:
            with self._lock:
                self._data[key] = value

    def get_or_compute(self, key: Hashable, compute: Callable[[], V]) -> V:
        """The entry of ``key``; computed (once, however many threads ask at the same time) when missing."""
        value = self.get(key)
        if value is not None:
            return value
        with self._lock:
            lock = self._key_locks.setdefault(key, threading.Lock())
        try:
            with lock:
                with self._lock:
                    value = self._data.get(key)
                if value is None:
                    value = compute()
                    self.put(key, value)
        finally:
            with self._lock:
                self._key_locks.pop(key, None)
        return value

    def __len__(self) -> int:
        with self._lock:
            return len(self._data)


@dataclass(frozen=True)
class LoadedCalibration:
    """A succeeded calibration, ready for predictions.

    Attributes
    ----------
    id : int
        Calibration id.
    gear_name : str
        Its gear.
    result : CalibrationResult
        The fit (values, covariance, posterior samples).
    gear : Gear
        The exact gear file the runs were measured against.
    created_at : str
        ISO 8601 time the calibration was stored.
    gear_version : int
        The version of that gear file in the registry.
    """

    id: int
    gear_name: str
    result: CalibrationResult
    gear: Gear
    created_at: str
    gear_version: int = 0


class CalibrationStore:
    """Loaded calibrations by id (LRU), ``latest`` and the nominal gear per gear name (TTL), and result caches,
    for one app."""

    def __init__(self, engine: Engine, settings: Settings) -> None:
        self.engine = engine
        self.settings = settings
        self.calibrations: ComputeOnce[LoadedCalibration] = ComputeOnce(settings.calibration_cache_size)
        self.predictions: ComputeOnce[bytes] = ComputeOnce(settings.prediction_cache_size)
        #: The parsed request (what to predict, the rounded condition) of each raw query string that has been
        #: answered: a repeated query finds its cached answer without parsing (``service.app``'s fast path).
        self.queries: ComputeOnce[Any] = ComputeOnce(settings.prediction_cache_size)
        self.maps: ComputeOnce[Any] = ComputeOnce(32)
        ttl = settings.latest_calibration_ttl_s
        self._latest: cachetools.TTLCache[str, int] | None = cachetools.TTLCache(1024, ttl) if ttl > 0 else None
        self._nominal: cachetools.TTLCache[str, tuple[Gear, int]] | None = (
            cachetools.TTLCache(256, ttl) if ttl > 0 else None)
        self._lock = threading.Lock()

    # ---- lookups that never touch the database
    def latest_cached(self, gear: str) -> int | None:
        """The remembered latest calibration id of ``gear`` while fresh, else None."""
        if self._latest is None:
            return None
        with self._lock:
            return self._latest.get(gear)

    def loaded_cached(self, cal_id: int) -> LoadedCalibration | None:
        """The loaded calibration ``cal_id`` if it is in memory."""
        return self.calibrations.get(cal_id)

    # ---- lookups that may (blocking: call from a threadpool)
    def resolve(self, gear: str, ident: str | int) -> LoadedCalibration:
        """The succeeded calibration ``ident`` (an id, or ``latest``) of ``gear``.

        Raises
        ------
        NotFoundError
            ``no_calibration`` when the gear has no succeeded calibration, ``not_found`` when the id does not
            exist.
        ServiceError
            ``wrong_gear`` when the id belongs to another gear, ``calibration_not_succeeded`` when it did not
            succeed (``failed``, ``skipped``).
        """
        if str(ident) == "latest":
            cal_id = self.latest_cached(gear)
            if cal_id is None:
                with session_scope(self.engine) as session:
                    row = latest_calibration(session, gear)
                    if row is None:
                        raise NotFoundError(f"gear {gear!r} has no succeeded calibration yet: calibrate it first "
                                            "(POST /api/v1/calibrations, or `shimmylab calibrate`)",
                                            code="no_calibration", field="gear")
                    cal_id = int(row.id)
                if self._latest is not None:
                    with self._lock:
                        self._latest[gear] = cal_id
            loaded = self.load(cal_id)
        else:
            loaded = self.load(int(ident))
            if loaded.gear_name != gear:
                raise ServiceError(f"calibration {loaded.id} belongs to gear {loaded.gear_name!r}, not {gear!r}",
                                   code="wrong_gear", field="calibration")
        return loaded

    def load(self, cal_id: int) -> LoadedCalibration:
        """Calibration ``cal_id`` with its fit result and gear (cached: the rows are immutable)."""
        def read() -> LoadedCalibration:
            with session_scope(self.engine) as session:
                try:
                    row = get_calibration(session, int(cal_id))
                except LookupError as exc:
                    raise NotFoundError(str(exc), field="calibration") from None
                if row.status != "succeeded":
                    raise ServiceError(f"calibration {row.id} is {row.status}; predictions need a succeeded "
                                       "calibration (use calibration=latest)", code="calibration_not_succeeded",
                                       field="calibration")
                gear_row = session.get(tables.Gear, row.gear_id)
                return LoadedCalibration(int(row.id), row.gear_name, result_of_row(row), gear_of_row(gear_row),
                                         row.created_at.isoformat(), int(gear_row.version))

        return self.calibrations.get_or_compute(int(cal_id), read)

    def nominal_gear(self, name: str, remembered: bool = True) -> tuple[Gear, int]:
        """The gear ``name`` (latest version) and that version, for nominal coefficients; with ``remembered``,
        kept ``latest_calibration_ttl_s`` (else the registry is asked every time).

        Raises
        ------
        NotFoundError
            ``unknown_gear``: no gear of that name.
        """
        if self._nominal is not None and remembered:
            with self._lock:
                hit = self._nominal.get(name)
            if hit is not None:
                return hit
        try:
            row, gear = gears.load_or_register_bundled(self.engine, name)
        except gears.GearNotFoundError as exc:
            raise NotFoundError(str(exc), code="unknown_gear", field="gear") from None
        out = (gear, int(row.version))
        if self._nominal is not None and remembered:
            with self._lock:
                self._nominal[name] = out
        return out

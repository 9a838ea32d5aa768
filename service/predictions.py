"""Predictions for strut heights nobody has tested: the use cases behind ``GET``/``POST /predictions``.

A prediction comes from :func:`calibration.predict.predict` under a **succeeded** calibration (``latest`` of the
gear, or an id) and names it: stability and the probability of stability, the modes, the critical speeds with
a standard deviation and a 95 % interval each, and the predicted bench features with their standard deviations.
``calibration=nominal`` predicts from the gear file's own coefficients instead (:func:`nominal_prediction`:
the critical speeds of :func:`calibration.hopf.critical_speeds` and, at an unstable condition, the limit cycle,
without uncertainty and bench features).

Before anything is computed the condition is checked against the gear's envelope and the model's physical
domain (:func:`service.conditions.check_condition`). A new computation runs under the time limit
``compute_time_budget_s`` in a worker process (:mod:`service.compute_limit`); a batch shares one limit.
Every answer is cached as its JSON bytes by calibration and condition (rounded to 6 significant digits,
:func:`point`) in the app's :class:`~service.prediction_cache.CalibrationStore`; a computation several callers
need at once runs once.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from typing import Any, NamedTuple

from calibration.errors import ShimmyError
from calibration.gear import Gear, Violation
from calibration.predict import Condition
from calibration.predict import predict as predict_condition
from service.common import jsonable
from service.compute_limit import run_bounded
from service.conditions import USER_FIELD, check_condition
from service.errors import NotFoundError, ServiceError
from service.prediction_cache import CalibrationStore, LoadedCalibration

#: The note of a nominal prediction.
NOMINAL_NOTE = ("nominal: the gear file's own coefficients, no calibration; no uncertainty is available (calibrate "
                "the gear on bench runs for standard deviations and intervals)")
#: The ``band_note`` of a nominal prediction's limit cycle.
NOMINAL_BAND_NOTE = ("nominal coefficients: no covariance, so no standard deviations of the limit cycle (a "
                     "calibrated prediction carries them)")
#: Initial samples of the speed range in the nominal critical-speed search [-] (as `shimmylab critical-speeds`).
NOMINAL_SPEED_SAMPLES = 400


def _sig(x: float | None, digits: int = 6) -> float | None:
    """``x`` rounded to ``digits`` significant digits (the cache key and the value predicted)."""
    return None if x is None else float(f"{float(x):.{digits}g}")


class Point(NamedTuple):
    """One condition to predict, rounded to 6 significant digits (:func:`point`): the values predicted and part
    of the cache key."""

    strut_outer_length: float
    speed: float
    load: float | None
    pressure: float | None
    speed_min: float | None
    speed_max: float | None


def point(strut_outer_length: float, speed: float, load: float | None = None, pressure: float | None = None,
          speed_min: float | None = None, speed_max: float | None = None) -> Point:
    """The rounded condition: L1 [m], speed V [m/s], total load F_z [N] (None: the gear's), tyre pressure ratio of
    both tyres [-] (None: the gear's), and the speeds searched for critical speeds [m/s] (None: 0.25 to 4 x V)."""
    return Point(*(_sig(x) for x in (strut_outer_length, speed, load, pressure, speed_min, speed_max)))  # type: ignore[arg-type]


@dataclass(frozen=True)
class PredictionRequest:
    """What to predict, besides the conditions: the gear, the calibration (``latest``, an id or ``nominal``),
    the uncertainty (``linearised`` or ``samples``), whether to predict the bench features, and whether to
    compute outside the gear's envelope."""

    gear: str
    calibration: str = "latest"
    uncertainty: str = "linearised"
    features: bool = True
    extrapolate: bool = False


@dataclass(frozen=True)
class Source:
    """Where a prediction's coefficients come from: a loaded calibration, or the gear file (nominal)."""

    gear: Gear
    gear_version: int
    calibration: str
    loaded: LoadedCalibration | None

    @property
    def ident(self) -> Any:
        """Cache identity: the calibration id, or the nominal gear's content hash."""
        return self.loaded.id if self.loaded is not None else ("nominal", self.gear.sha256)


def resolve_source(store: CalibrationStore, gear: str, calibration: str | None, remembered: bool = True) -> Source:
    """The coefficients of ``calibration`` of ``gear`` (blocking: may read the database).

    ``calibration``: ``latest``, an id, ``nominal`` (the gear file's own coefficients), or None: the latest
    succeeded calibration, and nominal when the gear has none.
    ``remembered``: a nominal gear as remembered for ``latest_calibration_ttl_s`` (predictions), else read
    from the registry (maps and limit cycles).

    Raises
    ------
    NotFoundError
        ``unknown_gear``, ``no_calibration`` or ``not_found`` (:meth:`CalibrationStore.resolve`).
    ServiceError
        ``wrong_gear`` or ``calibration_not_succeeded``.
    """
    if calibration == "nominal":
        g, version = store.nominal_gear(gear, remembered)
        return Source(g, version, "nominal", None)
    if calibration is None:
        try:
            loaded = store.resolve(gear, "latest")
        except NotFoundError:
            return resolve_source(store, gear, "nominal", remembered)
    else:
        loaded = store.resolve(gear, calibration)
    return Source(loaded.gear, loaded.gear_version, str(loaded.id), loaded)


def check_point(gear: Gear, pt: Point, extrapolate: bool, index: int | None = None) -> bool:
    """:func:`service.conditions.check_condition` for one condition to predict (the searched speeds against the
    physical domain too); ``index``: its place in a batch, which names the field ``conditions.3.speed``.
    True when it lies outside the envelope and ``extrapolate`` allows it."""
    def locate(v: Violation) -> tuple[str, str]:
        field = USER_FIELD.get(v.field, v.field)
        return (field, "") if index is None else (f"conditions.{index}.{field}", f"conditions[{index}]: ")

    condition = {"strut_outer_length": pt.strut_outer_length, "speed": pt.speed, "load": pt.load,
                 "p_L": pt.pressure, "p_R": pt.pressure}
    return check_condition(gear, condition, extrapolate=extrapolate, searched=(pt.speed_min, pt.speed_max),
                           locate=locate)


def nominal_prediction(gear: Gear, pt: Point, limit_cycle: bool = True) -> dict[str, Any]:
    """Stability, modes and critical speeds from the gear file's coefficients (MODEL.md section 7; the search
    of :func:`calibration.hopf.critical_speeds`, as ``shimmylab critical-speeds``), no uncertainty; with
    ``limit_cycle``, at an unstable condition the limit cycle there (:func:`nominal_limit_cycle`)."""
    from calibration.hopf import critical_speeds
    from calibration.model import model_parameters
    from calibration.stability import modes

    L1, V, load, p, vmin, vmax = pt
    fixed: dict[str, float] = {"strut_outer_length": L1}
    if load is not None:
        fixed["load"] = load
    if p is not None:
        fixed.update(p_L=p, p_R=p)
    at = modes(model_parameters(gear, speed=V, **fixed)).point()
    lo, hi = (vmin, vmax) if vmin is not None else (0.25 * V, 4.0 * V)
    found = critical_speeds(gear, (lo, hi), samples=NOMINAL_SPEED_SAMPLES, lyapunov=False, **fixed)
    crit = [{"speed": c.value, "std": None, "ci95": None, "label": c.label, "direction": c.direction,
             "frequency_hz": c.frequency_hz} for c in found]
    out = {"stable": at["stable"], "probability_stable": None, "modes": at["modes"],
           "eigenvalues": at["eigenvalues"], "critical_speeds": crit, "predicted": None, "speed_range": [lo, hi],
           "uncertainty": None, "n_samples": 0, "note": NOMINAL_NOTE}
    if limit_cycle and not at["stable"]:
        out["limit_cycle"] = nominal_limit_cycle(gear, V, (lo, hi), fixed)
    return out


def nominal_limit_cycle(gear: Gear, speed: float, speed_range: tuple[float, float], fixed: dict[str, float]
                        ) -> dict[str, Any] | None:
    """The limit cycle of the gear file's coefficients at ``speed`` [m/s], as a calibrated prediction's
    ``limit_cycle`` (:func:`calibration.predict.limit_cycle_band`): the orbit of the branch reaching it
    (:func:`calibration.cycles.orbit_at`, Hopf points searched over
    :func:`calibration.predict.limit_cycle_range` of ``speed_range`` [m/s]; the vibrometer velocity at the gear's
    ``[bench]`` z_m), with ``amplitude_std``, ``period_std`` and ``frequency_std`` None and ``band_note`` saying
    why (no covariance); None when no branch reaches the speed."""
    from calibration.cycles import orbit_at, orbit_summary
    from calibration.predict import limit_cycle_range

    orbit = orbit_at(gear, speed, limit_cycle_range(gear, speed, speed_range), fast=True, **fixed)
    if orbit is None:
        return None
    return {**orbit_summary(orbit), "amplitude_std": None, "period_std": None, "frequency_std": None,
            "band_method": None, "band_note": NOMINAL_BAND_NOTE}


def compute(src: Source, gear_name: str, pt: Point, uncertainty: str, features: bool, extrapolated: bool) -> bytes:
    """One prediction's JSON bytes (a pure computation: runs in the worker process). A
    :class:`calibration.errors.ShimmyError` of the science layer (e.g. a condition outside the model) passes."""
    L1, V, load, p, vmin, vmax = pt
    gear = src.gear
    if src.loaded is None:
        out = nominal_prediction(gear, pt, limit_cycle=features)
        variant = gear.variant
    else:
        out = predict_condition(gear, src.loaded.result, Condition(L1, V, load, p, p),
                                speed_range=(vmin, vmax) if vmin is not None else None, uncertainty=uncertainty,
                                features=features)
        variant = src.loaded.result.variant
    condition = {"strut_outer_length": L1, "speed": V,
                 "load": load if load is not None else float(gear.params["load"]),
                 "p_L": p if p is not None else float(gear.params["p_L"]),
                 "p_R": p if p is not None else float(gear.params["p_R"])}
    body = {"calibration_id": src.loaded.id if src.loaded else None, "calibration": src.calibration,
            "gear": gear_name, "gear_version": src.gear_version, "variant": variant, "condition": condition,
            "extrapolated": extrapolated, **out}
    return json.dumps(jsonable(body), separators=(",", ":"), allow_nan=False).encode()


def _key(src_ident: Any, ask: PredictionRequest, pt: Point) -> tuple:
    return (src_ident, ask.gear, pt, ask.uncertainty, ask.features, ask.extrapolate)


def cached(store: CalibrationStore, ask: PredictionRequest, pt: Point) -> bytes | None:
    """The cached answer of a prediction, found without the database or the model (``latest`` as remembered
    for ``latest_calibration_ttl_s``), or None."""
    cal_id = store.latest_cached(ask.gear) if ask.calibration == "latest" else (
        None if ask.calibration == "nominal" else int(ask.calibration))
    return None if cal_id is None else store.predictions.get(_key(cal_id, ask, pt))


def predict(store: CalibrationStore, ask: PredictionRequest, pt: Point,
            cancel: threading.Event | None = None) -> bytes:
    """The prediction at ``pt`` as JSON bytes (blocking): the coefficients resolved, the condition checked, then
    computed under the time limit (once, however many callers ask at the same time) and cached.

    Raises
    ------
    NotFoundError, ServiceError
        Of :func:`resolve_source`; :class:`~service.conditions.OutsideEnvelopeError` (unless ``extrapolate``)
        and :class:`~service.conditions.OutsideDomainError` of :func:`check_point`.
    BusyError
        ``over_budget``: the computation did not end within ``compute_time_budget_s``.
    """
    src = resolve_source(store, ask.gear, ask.calibration)
    extrapolated = check_point(src.gear, pt, ask.extrapolate)  # before any computation
    budget = store.settings.compute_time_budget_s

    def run() -> bytes:
        return run_bounded(compute, src, ask.gear, pt, ask.uncertainty, ask.features, extrapolated, budget_s=budget,
                           what="the prediction", cancel=cancel)

    return store.predictions.get_or_compute(_key(src.ident, ask, pt), run)


def _batch_compute(src: Source, ask: PredictionRequest, pts: list[Point], todo: list[tuple[int, bool]]
                   ) -> list[bytes]:
    """The predictions of the conditions ``todo`` (index, extrapolated), in the worker process; an error names
    its condition (``conditions.3``)."""
    out = []
    for i, extrapolated in todo:
        try:
            out.append(compute(src, ask.gear, pts[i], ask.uncertainty, ask.features, extrapolated))
        except ShimmyError as exc:
            raise ServiceError(f"conditions[{i}]: {exc}", field=f"conditions.{i}") from None
    return out


def predict_batch(store: CalibrationStore, ask: PredictionRequest, pts: list[Point]) -> bytes:
    """The predictions at ``pts``, in order, from one calibration, as the JSON bytes of a batch (blocking):
    every condition checked before any is computed; the missing ones computed under one time limit.

    Raises
    ------
    ServiceError
        ``too_many_conditions`` beyond ``max_batch_predictions``; a condition the model refuses (``field``
        ``conditions.N``); and as :func:`predict`, with the field of the condition (``conditions.3.speed``).
    """
    limit = store.settings.max_batch_predictions
    if len(pts) > limit:
        raise ServiceError(f"{len(pts)} conditions: at most {limit} per request", code="too_many_conditions",
                           field="conditions")
    src = resolve_source(store, ask.gear, ask.calibration)
    flags = [check_point(src.gear, pt, ask.extrapolate, i) for i, pt in enumerate(pts)]  # before any computation
    keys = [_key(src.ident, ask, pt) for pt in pts]
    items: list[bytes | None] = [store.predictions.get(k) for k in keys]
    todo = [(i, flags[i]) for i, item in enumerate(items) if item is None]
    if todo:
        done = run_bounded(_batch_compute, src, ask, pts, todo, budget_s=store.settings.compute_time_budget_s,
                           what=f"the batch of {len(pts)} predictions")
        for (i, _), item in zip(todo, done, strict=True):
            items[i] = item
            store.predictions.put(keys[i], item)
    head = json.dumps({"gear": ask.gear, "gear_version": src.gear_version, "calibration": src.calibration,
                       "calibration_id": src.loaded.id if src.loaded else None}, separators=(",", ":"))[:-1]
    return head.encode() + b',"items":[' + b",".join(items) + b"]}"  # type: ignore[arg-type]

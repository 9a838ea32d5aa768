"""Predictions for strut heights nobody has tested: ``GET /predictions`` (one condition), ``POST /predictions``
(a batch), and ``GET /ping`` (a trivial route, the baseline of the prediction benchmark).

A prediction comes from :func:`calibration.predict.predict` under a **succeeded** calibration (``latest`` of the
gear by default, or an id) and always names it (``calibration_id``): stability and the probability of
stability (parameter samples pushed through the modal analysis), the modes, the critical speeds over a speed
range with a standard deviation and a 95 % interval each, and the predicted dominant frequency and amplitude
of the bench features with their standard deviations. 404 when the gear has no succeeded calibration.

``calibration=nominal`` predicts from the gear file's own coefficients instead (no calibration needed, e.g. the
paper's ``paper-nlg``): stability, modes and the critical speeds of :func:`calibration.hopf.critical_speeds`
(the numbers of ``shimmylab critical-speeds``), without uncertainty (``uncertainty`` null, with a ``note``)
and without bench features.

Envelope: the condition is checked against the gear's envelope
(:func:`calibration.gear.check_condition`) before anything is computed; outside it the answer is 422
``outside_envelope`` naming the field, with the envelope and the ``violations``. ``extrapolate=true``
computes anyway and the answer says ``"extrapolated": true``.

Cost: a new computation runs under the wall-time budget ``compute_time_budget_s``
(:mod:`service.api.budget`: in a pre-forked worker process, killed at the deadline, 503 with ``Retry-After``);
a batch is at most ``max_batch_predictions`` conditions and shares one budget.

Speed: a calibration's result and gear are cached per calibration id (the rows are immutable), ``latest`` is
resolved from memory for ``latest_calibration_ttl_s``, and every answer is cached as its JSON bytes by
calibration id and condition -- the condition rounded to 6 significant digits (the values used are echoed
in ``condition``). A repeated prediction is a dictionary lookup (no database, no model); a new one takes
about 10-20 ms without bench features (modes, the probability from 400 samples, the critical-speed search and
its implicit-function spread), 0.1-0.4 s with them at a stable condition (three peak fits), seconds at an
unstable one (limit cycles).
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from typing import Annotated, Any, Literal

import cachetools
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from calibration.errors import ShimmyError
from calibration.gear import Gear, check_condition, check_domain, envelope
from calibration.parameters import QUANTITIES
from calibration.predict import Condition, predict
from service import gears
from service.api._cache import LoadedCalibration, calibration_store
from service.api.budget import bounded, run_bounded
from service.api.conditions import Load, Pressure, Speed, StrutOuterLength, describe
from service.api.deps import Principal, require_role, single_query_values
from service.api.errors import ApiError, error_responses
from service.common import ID_PATTERN, jsonable

router = APIRouter(tags=["predictions"], dependencies=[Depends(single_query_values)])

Uncertainty = Literal["linearised", "samples"]
CALIBRATION_REF = f"^(latest|nominal|{ID_PATTERN})$"
#: The note of a nominal prediction.
NOMINAL_NOTE = ("nominal: the gear file's own coefficients, no calibration; no uncertainty is available (calibrate "
                "the gear on bench runs for standard deviations and intervals)")
#: Initial samples of the speed range in the nominal critical-speed search [-] (as `shimmylab critical-speeds`).
NOMINAL_SPEED_SAMPLES = 400
#: Condition fields (calibration.gear.check_condition) -> the request's names.
USER_FIELD = {"p_L": "pressure", "p_R": "pressure"}


def _sig(x: float | None, digits: int = 6) -> float | None:
    """``x`` rounded to ``digits`` significant digits (the cache key and the value predicted)."""
    return None if x is None else float(f"{float(x):.{digits}g}")


def _names(name: str) -> AliasChoices:
    return AliasChoices(*QUANTITIES[name].names)


class ConditionIn(BaseModel):
    """One condition to predict [SI units]; names as in :mod:`calibration.parameters`, bounds of
    :data:`calibration.parameters.BOUNDS`."""

    model_config = ConfigDict(extra="forbid")

    strut_outer_length: StrutOuterLength = Field(validation_alias=_names("strut_outer_length"))
    speed: Speed
    load: Load | None = Field(None, description=describe("load", "default the gear's"))
    pressure: Pressure | None = Field(None, description=describe("pressure", "default the gear's"))
    speed_max: Speed | None = Field(None, description="highest speed searched for critical speeds [m/s]; default "
                                    "4 x speed")
    speed_min: Speed | None = Field(None, validate_default=True, description="lowest speed searched for critical "
                                    "speeds [m/s]; default 0.25 x speed")

    @field_validator("speed_min")
    @classmethod
    def _range(cls, value: float | None, info: ValidationInfo) -> float | None:
        if "speed_max" not in info.data:  # speed_max itself failed: its error is reported
            return value
        top = info.data["speed_max"]
        if (value is None) != (top is None):
            raise ValueError("give both speed_min and speed_max, or neither")
        if value is not None and not value < top:
            raise ValueError(f"speed_min = {value} m/s must be below speed_max = {top} m/s")
        return value

    def key(self) -> tuple:
        """The rounded condition (cache key and the values predicted)."""
        return (_sig(self.strut_outer_length), _sig(self.speed), _sig(self.load), _sig(self.pressure),
                _sig(self.speed_min), _sig(self.speed_max))


class PredictionQuery(ConditionIn):
    """The query of ``GET /predictions``: a condition, the gear, the calibration and what to compute."""

    gear: str = Field(min_length=1, max_length=200, pattern=f"^{gears.NAME_PATTERN}$",
                      description="gear name, e.g. `bench-uav`")
    calibration: str = Field("latest", pattern=CALIBRATION_REF, description="`latest` (the gear's newest succeeded "
                             "calibration), a calibration id, or `nominal` (the gear file's own coefficients, no "
                             "uncertainty)")
    uncertainty: Uncertainty = Field("linearised", description="`linearised` (covariance) or `samples`")
    features: bool = Field(True, description="also predict the bench features f_d and A_d")
    extrapolate: bool = Field(False, description="compute even outside the gear's envelope (the answer says "
                              "`extrapolated: true`); default: 422 `outside_envelope`")


class CriticalSpeedOut(BaseModel):
    """A critical (Hopf) speed in the searched range."""

    speed: float = Field(description="critical speed at the calibrated values [m/s]")
    std: float | None = Field(description="its standard deviation from the calibration [m/s]")
    ci95: list[float] | None = Field(description="95 % interval [m/s]")
    label: str = Field(description="the mode that crosses: `torsional` or `lateral`")
    direction: str = Field(description="`destabilising` or `stabilising` with growing speed")
    frequency_hz: float | None = Field(description="frequency of the crossing mode [Hz]")


class PredictedFeaturesOut(BaseModel):
    """The bench features the calibrated model predicts at the condition (BENCH.md section 4)."""

    frequency_hz: float | None = Field(description="dominant frequency f_d [Hz]")
    frequency_std: float | None = Field(description="its standard deviation [Hz]")
    amplitude: float | None = Field(description="band-RMS velocity amplitude A_d [m/s]")
    amplitude_std: float | None = Field(description="its standard deviation [m/s]")
    source: str | None = Field(None, description="where the predicted spectrum comes from: `spectrum` (the expected "
                               "Welch spectrum of the linear response, a stable condition), `orbit` (the limit "
                               "cycle's periodic orbit by collocation) or `simulation` (a noise-free time simulation, "
                               "where no stable orbit reaches the condition)")


class PredictionOut(BaseModel):
    """A prediction at one condition, from one succeeded calibration."""

    model_config = ConfigDict(extra="allow")

    calibration_id: int | None = Field(description="the succeeded calibration the prediction comes from; null for "
                                       "`calibration=nominal`")
    calibration: str = Field(description="`nominal`, or the calibration id used")
    gear: str
    gear_version: int = Field(description="the gear file's version")
    extrapolated: bool = Field(description="true when the condition lies outside the gear's envelope "
                               "(`extrapolate=true`)")
    condition: dict[str, float | None] = Field(description="the condition predicted (rounded to 6 significant "
                                               "digits): strut_outer_length [m], speed [m/s], load [N], p_L, p_R [-]")
    stable: bool = Field(description="straight rolling is stable at the calibrated values")
    probability_stable: float | None = Field(description="share of the parameter samples that are stable [-]; null "
                                             "for nominal")
    modes: list[dict[str, Any]] = Field(description="oscillatory modes: eigenvalue, frequency_hz [Hz], damping_ratio "
                                        "[-], torsional_fraction [-], label")
    critical_speeds: list[CriticalSpeedOut]
    predicted: PredictedFeaturesOut | None = Field(None, description="predicted bench features (if `features`)")
    speed_range: list[float] = Field(description="speeds searched for critical speeds [m/s]")
    uncertainty: str | None = Field(description="`linearised` (covariance) or `samples`; null for nominal")
    n_samples: int = Field(description="parameter samples behind probability_stable [-]")
    note: str | None = Field(None, description="what a nominal prediction leaves out")


class PredictionBatchIn(BaseModel):
    """Several conditions of one gear under one calibration."""

    model_config = ConfigDict(extra="forbid")

    gear: str = Field(min_length=1, max_length=200, pattern=f"^{gears.NAME_PATTERN}$", examples=["bench-uav"])
    calibration: str = Field("latest", pattern=CALIBRATION_REF, description="`latest`, a calibration id or `nominal`")
    uncertainty: Uncertainty = Field("linearised", description="`linearised` (covariance) or `samples`")
    features: bool = Field(True, description="also predict the bench features")
    extrapolate: bool = Field(False, description="compute even outside the gear's envelope")
    conditions: list[ConditionIn] = Field(min_length=1, description="the conditions (at most "
                                          "`max_batch_predictions`, default 200)")


class PredictionBatchOut(BaseModel):
    """Predictions in the order of the conditions."""

    gear: str
    calibration_id: int | None
    items: list[PredictionOut]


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


def _nominal_gear(request: Request, name: str) -> tuple[Gear, int]:
    """The gear ``name`` (latest version) for nominal predictions; remembered ``latest_calibration_ttl_s``."""
    state = request.app.state
    cache = getattr(state, "nominal_gears", None)
    ttl = state.settings.latest_calibration_ttl_s
    if cache is None and ttl > 0:
        cache = state.nominal_gears = cachetools.TTLCache(256, ttl)
    hit = cache.get(name) if cache is not None else None
    if hit is not None:
        return hit
    try:
        row, gear = gears.resolve_gear(calibration_store(request).engine, name)
    except gears.GearNotFoundError as exc:
        raise ApiError(404, "unknown_gear", str(exc), field="gear") from None
    if cache is not None:
        cache[name] = (gear, int(row.version))
    return gear, int(row.version)


def resolve_source(request: Request, gear: str, calibration: str) -> Source:
    """The coefficients of ``calibration`` (``latest``, an id or ``nominal``) of ``gear`` (blocking)."""
    if calibration == "nominal":
        g, version = _nominal_gear(request, gear)
        return Source(g, version, "nominal", None)
    loaded = calibration_store(request).resolve(gear, calibration)
    return Source(loaded.gear, loaded.gear_version, str(loaded.id), loaded)


def envelope_error(gear: Gear, violations: list[Any], prefix: str = "", field_prefix: str = "") -> ApiError:
    """422 ``outside_envelope``: the first violating field (the request's name), the envelope, every violation."""
    first = violations[0]
    field = USER_FIELD.get(first.field, first.field)
    env = envelope(gear)
    return ApiError(422, "outside_envelope", f"{prefix}{first.message}. Envelope of gear {gear.name!r}: {env.text()}; "
                    "pass extrapolate=true to compute anyway (the answer is marked extrapolated: true)",
                    field=field_prefix + field,
                    extra={"violations": [{**v.as_dict(), "field": USER_FIELD.get(v.field, v.field)}
                                          for v in violations], "envelope": env.as_dict()})


def domain_error(gear: Gear, violations: list[Any], prefix: str = "", field_prefix: str = "") -> ApiError:
    """422 ``outside_model_domain``: the first field outside the model's physical domain (the request's name), with
    every violation; ``extrapolate`` does not lift it."""
    first = violations[0]
    field = USER_FIELD.get(first.field, first.field)
    return ApiError(422, "outside_model_domain", f"{prefix}{first.message} (gear {gear.name!r})",
                    field=field_prefix + field,
                    extra={"violations": [{**v.as_dict(), "field": USER_FIELD.get(v.field, v.field)}
                                          for v in violations]})


def check_envelope(gear: Gear, cond: ConditionIn, extrapolate: bool, prefix: str = "",
                   field_prefix: str = "") -> bool:
    """True when ``cond`` lies outside the envelope and ``extrapolate`` allows it; 422 ``outside_envelope`` when
    it does not, and 422 ``outside_model_domain`` outside the physical bounds (:func:`calibration.gear.check_domain`)
    whatever ``extrapolate`` says."""
    L1, V, load, p, vmin, vmax = cond.key()
    condition = {"strut_outer_length": L1, "speed": V, "load": load, "p_L": p, "p_R": p}
    violations = check_condition(gear, condition)
    if violations and not extrapolate:
        raise envelope_error(gear, violations, prefix, field_prefix)
    speeds = [V, *(v for v in (vmin, vmax) if v is not None)]
    domain = check_domain(gear, {**condition, "speed": speeds})
    if domain:
        raise domain_error(gear, domain, prefix, field_prefix)
    return bool(violations)


def _nominal_prediction(gear: Gear, cond: ConditionIn) -> dict[str, Any]:
    """Stability, modes and critical speeds from the gear file's coefficients (MODEL.md section 7; the search
    of :func:`calibration.hopf.critical_speeds`, as ``shimmylab critical-speeds``), no uncertainty."""
    from calibration.hopf import critical_speeds
    from calibration.model import model_parameters
    from calibration.stability import modes

    L1, V, load, p, vmin, vmax = cond.key()
    fixed: dict[str, float] = {"strut_outer_length": L1}
    if load is not None:
        fixed["load"] = load
    if p is not None:
        fixed.update(p_L=p, p_R=p)
    point = modes(model_parameters(gear, speed=V, **fixed)).point()
    lo, hi = (vmin, vmax) if vmin is not None else (0.25 * V, 4.0 * V)
    found = critical_speeds(gear, (lo, hi), samples=NOMINAL_SPEED_SAMPLES, lyapunov=False, **fixed)
    crit = [{"speed": c.value, "std": None, "ci95": None, "label": c.label, "direction": c.direction,
             "frequency_hz": c.frequency_hz} for c in found]
    return {"stable": point["stable"], "probability_stable": None, "modes": point["modes"],
            "eigenvalues": point["eigenvalues"], "critical_speeds": crit, "predicted": None, "speed_range": [lo, hi],
            "uncertainty": None, "n_samples": 0, "note": NOMINAL_NOTE}


def _compute(src: Source, gear_name: str, cond: ConditionIn, uncertainty: str, features: bool,
             extrapolated: bool) -> bytes:
    """One prediction's JSON bytes (pure computation: runs in the budgeted child)."""
    L1, V, load, p, vmin, vmax = cond.key()
    gear = src.gear
    if src.loaded is None:
        out = _nominal_prediction(gear, cond)
        variant = gear.variant
    else:
        out = predict(gear, src.loaded.result, Condition(L1, V, load, p, p),
                      speed_range=(vmin, vmax) if vmin is not None else None, uncertainty=uncertainty,
                      features=features)  # a ShimmyError is a 422 (service.api.errors)
        variant = src.loaded.result.variant
    condition = {"strut_outer_length": L1, "speed": V,
                 "load": load if load is not None else float(gear.params["load"]),
                 "p_L": p if p is not None else float(gear.params["p_L"]),
                 "p_R": p if p is not None else float(gear.params["p_R"])}
    body = {"calibration_id": src.loaded.id if src.loaded else None, "calibration": src.calibration,
            "gear": gear_name, "gear_version": src.gear_version, "variant": variant, "condition": condition,
            "extrapolated": extrapolated, **out}
    return json.dumps(jsonable(body), separators=(",", ":"), allow_nan=False).encode()


def _key(src_ident: Any, gear: str, cond: ConditionIn, uncertainty: str, features: bool, extrapolate: bool) -> tuple:
    return (src_ident, gear, cond.key(), uncertainty, features, extrapolate)


@router.get("/predictions", summary="Predict stability at one condition", response_class=Response,
            responses={200: {"model": PredictionOut, "description": "The prediction"},
                       **error_responses(401, 403, 404, 422, 429)})
async def get_prediction(request: Request, query: Annotated[PredictionQuery, Query()],
                         _principal: Principal = Depends(require_role("reader"))) -> Response:
    """Stability, probability of stability, modes, critical speeds (± std, 95 % interval) and predicted bench
    features (± std) at a condition, from the gear's latest (or the named) succeeded calibration.

    ``calibration=nominal``: the gear file's own coefficients, no uncertainty. 404 when the gear has no
    succeeded calibration (or the id does not exist); 422 for an invalid condition, a condition outside the
    gear's envelope (``outside_envelope``, unless ``extrapolate=true``), a calibration of another gear or one
    that did not succeed; 503 (``Retry-After``) when the computation exceeds the time budget."""
    q = query
    store = calibration_store(request)
    cal_id = store.latest_cached(q.gear) if q.calibration == "latest" else (
        None if q.calibration == "nominal" else int(q.calibration))
    if cal_id is not None:
        body = store.predictions.get(_key(cal_id, q.gear, q, q.uncertainty, q.features, q.extrapolate))
        if body is not None:
            return Response(body, media_type="application/json")
    src = await run_in_threadpool(resolve_source, request, q.gear, q.calibration)
    extrapolated = check_envelope(src.gear, q, q.extrapolate)  # before any computation
    key = _key(src.ident, q.gear, q, q.uncertainty, q.features, q.extrapolate)
    body = await bounded(request, _compute, src, q.gear, q, q.uncertainty, q.features, extrapolated,
                         budget_s=request.app.state.settings.compute_time_budget_s, what="the prediction",
                         once=(store.predictions, key))
    return Response(body, media_type="application/json")


def _batch_compute(src: Source, body: PredictionBatchIn, todo: list[tuple[int, bool]]) -> list[bytes]:
    """The predictions of the conditions ``todo`` (index, extrapolated), in the budgeted child."""
    out = []
    for i, extrapolated in todo:
        try:
            out.append(_compute(src, body.gear, body.conditions[i], body.uncertainty, body.features, extrapolated))
        except ApiError as exc:
            raise ApiError(exc.status, exc.code, f"conditions[{i}]: {exc.message}", field=f"conditions.{i}") from None
        except ShimmyError as exc:
            raise ApiError(422, "invalid_request", f"conditions[{i}]: {exc}", field=f"conditions.{i}") from None
    return out


def _batch(request: Request, body: PredictionBatchIn) -> bytes:
    store = calibration_store(request)
    src = resolve_source(request, body.gear, body.calibration)
    flags = [check_envelope(src.gear, c, body.extrapolate, f"conditions[{i}]: ", f"conditions.{i}.")
             for i, c in enumerate(body.conditions)]  # every condition before any computation
    keys = [_key(src.ident, body.gear, c, body.uncertainty, body.features, body.extrapolate) for c in body.conditions]
    items: list[bytes | None] = [store.predictions.get(k) for k in keys]
    todo = [(i, flags[i]) for i, item in enumerate(items) if item is None]
    if todo:
        budget = request.app.state.settings.compute_time_budget_s
        done = run_bounded(_batch_compute, src, body, todo, budget_s=budget,
                           what=f"the batch of {len(body.conditions)} predictions")
        for (i, _), item in zip(todo, done, strict=True):
            items[i] = item
            store.predictions.put(keys[i], item)
    head = json.dumps({"gear": body.gear, "gear_version": src.gear_version, "calibration": src.calibration,
                       "calibration_id": src.loaded.id if src.loaded else None}, separators=(",", ":"))[:-1]
    return head.encode() + b',"items":[' + b",".join(items) + b"]}"  # type: ignore[arg-type]


@router.post("/predictions", summary="Predict stability at several conditions (JSON, CSV or Parquet)",
             response_class=Response,
             responses={200: {"model": PredictionBatchOut, "description": "The predictions, in order (`format=csv` "
                              "or `parquet`: one row each)",
                              "content": {"text/csv": {}, "application/vnd.apache.parquet": {}}},
                        **error_responses(401, 403, 404, 422, 429)})
async def post_predictions(body: PredictionBatchIn, request: Request,
                           format: Literal["json", "csv", "parquet"] = Query(
                               "json", description="`json`, or one row per prediction as `csv` or `parquet` (the "
                               "columns of the client's `.to_frame()`)"),
                           _principal: Principal = Depends(require_role("reader"))) -> Response:
    """The predictions of ``GET /predictions`` for each condition, all from one calibration (named once).

    422 beyond ``max_batch_predictions`` conditions (default 200) or for an invalid condition (``field``
    names it, e.g. ``conditions.3``; ``outside_envelope`` for a condition outside the gear's envelope unless
    ``extrapolate``); 404 when the gear has no succeeded calibration; 503 over the time budget."""
    limit = request.app.state.settings.max_batch_predictions
    if len(body.conditions) > limit:
        raise ApiError(422, "too_many_conditions", f"{len(body.conditions)} conditions: at most {limit} per request",
                       field="conditions")
    out = await run_in_threadpool(_batch, request, body)
    if format != "json":
        from service import tables_export as tx

        items = json.loads(out)["items"]
        return tx.table_response(tx.PREDICTION_COLUMNS, tx.prediction_rows(items), format, f"predictions-{body.gear}")
    return Response(out, media_type="application/json")


@router.get("/ping", summary="A trivial route (liveness; the prediction benchmark's baseline)",
            responses={200: {"content": {"application/json": {"example": {"ok": True}}}}})
async def ping() -> Response:
    """``{"ok": true}``, without touching the database."""
    return Response(b'{"ok":true}', media_type="application/json")

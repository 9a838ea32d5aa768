"""Predictions for strut heights nobody has tested: ``GET /predictions`` (one condition), ``POST /predictions``
(a batch), and ``GET /ping`` (a trivial route, the baseline of the prediction benchmark).

A prediction comes from :func:`calibration.predict.predict` under a **succeeded** calibration (``latest`` of the
gear by default, or an id) and always names it (``calibration_id``): stability and the probability of
stability (parameter samples pushed through the modal analysis), the modes, the critical speeds over a speed
range with a standard deviation and a 95 % interval each, and the predicted dominant frequency and amplitude
of the bench features with their standard deviations. 404 when the gear has no succeeded calibration.

Speed: a calibration's result and gear are cached per calibration id (the rows are immutable), ``latest`` is
resolved from memory for ``latest_calibration_ttl_s``, and every answer is cached as its JSON bytes by
calibration id and condition -- the condition rounded to 6 significant digits (the values used are echoed
in ``condition``). A repeated prediction is a dictionary lookup (no database, no model); a new one takes
0.1-1 s (the critical-speed search and the feature prediction with their finite-difference uncertainty).
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from calibration.errors import ShimmyError
from calibration.gear import SCHEMA
from calibration.parameters import QUANTITIES
from calibration.predict import Condition, predict
from service.api._cache import CalibrationStore, calibration_store
from service.api.deps import Principal, require_role, single_query_values
from service.api.errors import ApiError, error_responses
from service.common import jsonable

router = APIRouter(tags=["predictions"], dependencies=[Depends(single_query_values)])

Uncertainty = Literal["linearised", "samples"]
#: A calibration id 1..2**31 - 1 (ids are 32-bit integers), as a pattern so that the schema says what is accepted.
ID_PATTERN = ("[1-9][0-9]{0,8}|1[0-9]{9}|20[0-9]{8}|21[0-3][0-9]{7}|214[0-6][0-9]{6}|2147[0-3][0-9]{5}"
              "|21474[0-7][0-9]{4}|214748[0-2][0-9]{3}|2147483[0-5][0-9]{2}|21474836[0-3][0-9]|214748364[0-7]")
CALIBRATION_REF = f"^(latest|{ID_PATTERN})$"
_Finite = {"allow_inf_nan": False}
#: Upper bound of the tyre pressure ratio [-], the gear file's (calibration.gear.SCHEMA["p_L"]).
PRESSURE_MAX = SCHEMA["p_L"].hi
#: Upper bound of L1 [m], the gear file's (calibration.gear.SCHEMA["L1"]).
LENGTH_MAX = SCHEMA["L1"].hi


def _sig(x: float | None, digits: int = 6) -> float | None:
    """``x`` rounded to ``digits`` significant digits (the cache key and the value predicted)."""
    return None if x is None else float(f"{float(x):.{digits}g}")


def _names(name: str) -> AliasChoices:
    return AliasChoices(*QUANTITIES[name].names)


class ConditionIn(BaseModel):
    """One condition to predict [SI units]; names as in :mod:`calibration.parameters` (deprecated alias of
    ``strut_outer_length``: ``strut_length``)."""

    model_config = ConfigDict(extra="forbid")

    strut_outer_length: float = Field(gt=0, lt=LENGTH_MAX, validation_alias=_names("strut_outer_length"),
                                      description="strut outer-cylinder free length L1 [m] (deprecated alias "
                                      "`strut_length`)", **_Finite)
    speed: float = Field(gt=0, le=1000, description="speed V [m/s]", **_Finite)
    load: float | None = Field(None, gt=0, le=1e8, description="total vertical load F_z [N]; default the gear's",
                               **_Finite)
    pressure: float | None = Field(None, gt=0, lt=PRESSURE_MAX, description="tyre pressure ratio, both tyres [-]; "
                                   "default the gear's", **_Finite)
    speed_max: float | None = Field(None, gt=0, le=4000, description="highest speed searched [m/s]; default "
                                    "4 x speed", **_Finite)
    speed_min: float | None = Field(None, gt=0, le=1000, validate_default=True, description="lowest speed searched "
                                    "for critical speeds [m/s]; default 0.25 x speed", **_Finite)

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

    gear: str = Field(min_length=1, max_length=200, description="gear name, e.g. `bench-uav`")
    calibration: str = Field("latest", pattern=CALIBRATION_REF, description="`latest` (the gear's newest succeeded "
                             "calibration) or a calibration id")
    uncertainty: Uncertainty = Field("linearised", description="`linearised` (covariance) or `samples`")
    features: bool = Field(True, description="also predict the bench features f_d and A_d")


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


class PredictionOut(BaseModel):
    """A prediction at one condition, from one succeeded calibration."""

    model_config = ConfigDict(extra="allow")

    calibration_id: int = Field(description="the succeeded calibration the prediction comes from")
    gear: str
    condition: dict[str, float | None] = Field(description="the condition predicted (rounded to 6 significant "
                                               "digits): strut_outer_length [m], speed [m/s], load [N], p_L, p_R [-]")
    stable: bool = Field(description="straight rolling is stable at the calibrated values")
    probability_stable: float = Field(description="share of the parameter samples that are stable [-]")
    modes: list[dict[str, Any]] = Field(description="oscillatory modes: eigenvalue, frequency_hz [Hz], damping_ratio "
                                        "[-], torsional_fraction [-], label")
    critical_speeds: list[CriticalSpeedOut]
    predicted: PredictedFeaturesOut | None = Field(None, description="predicted bench features (if `features`)")
    speed_range: list[float] = Field(description="speeds searched for critical speeds [m/s]")
    uncertainty: str = Field(description="`linearised` (covariance) or `samples`")
    n_samples: int = Field(description="parameter samples behind probability_stable [-]")


class PredictionBatchIn(BaseModel):
    """Several conditions of one gear under one calibration."""

    model_config = ConfigDict(extra="forbid")

    gear: str = Field(min_length=1, max_length=200, examples=["bench-uav"])
    calibration: str = Field("latest", pattern=CALIBRATION_REF, description="`latest` or a calibration id")
    uncertainty: Uncertainty = Field("linearised", description="`linearised` (covariance) or `samples`")
    features: bool = Field(True, description="also predict the bench features")
    conditions: list[ConditionIn] = Field(min_length=1, description="the conditions (at most "
                                          "`max_batch_predictions`, default 200)")


class PredictionBatchOut(BaseModel):
    """Predictions in the order of the conditions."""

    gear: str
    calibration_id: int
    items: list[PredictionOut]


def _compute(store: CalibrationStore, cal_id: int, gear_name: str, cond: ConditionIn, uncertainty: str,
             features: bool) -> bytes:
    loaded = store.load(cal_id)
    L1, V, load, p, vmin, vmax = cond.key()
    gear = loaded.gear

    def run() -> bytes:
        out = predict(gear, loaded.result, Condition(L1, V, load, p, p),
                      speed_range=(vmin, vmax) if vmin is not None else None, uncertainty=uncertainty,
                      features=features)  # a ShimmyError is a 422 (service.api.errors)
        condition = {"strut_outer_length": L1, "speed": V,
                     "load": load if load is not None else float(gear.params["load"]),
                     "p_L": p if p is not None else float(gear.params["p_L"]),
                     "p_R": p if p is not None else float(gear.params["p_R"])}
        body = {"calibration_id": loaded.id, "gear": gear_name, "variant": loaded.result.variant,
                "condition": condition, **out}
        return json.dumps(jsonable(body), separators=(",", ":"), allow_nan=False).encode()

    key = (loaded.id, gear_name, cond.key(), uncertainty, features)
    return store.predictions.get_or_compute(key, run)


def _resolve_and_compute(store: CalibrationStore, gear: str, calibration: str, cond: ConditionIn, uncertainty: str,
                         features: bool) -> bytes:
    loaded = store.resolve(gear, calibration)
    return _compute(store, loaded.id, gear, cond, uncertainty, features)


@router.get("/predictions", summary="Predict stability at one condition", response_class=Response,
            responses={200: {"model": PredictionOut, "description": "The prediction"},
                       **error_responses(401, 403, 404, 422, 429)})
async def get_prediction(request: Request, query: Annotated[PredictionQuery, Query()],
                         _principal: Principal = Depends(require_role("reader"))) -> Response:
    """Stability, probability of stability, modes, critical speeds (± std, 95 % interval) and predicted bench
    features (± std) at a condition, from the gear's latest (or the named) succeeded calibration.

    404 when the gear has no succeeded calibration (or the id does not exist); 422 for an invalid condition,
    a calibration of another gear or one that did not succeed."""
    q = query
    store = calibration_store(request)
    cal_id = store.latest_cached(q.gear) if q.calibration == "latest" else int(q.calibration)
    if cal_id is not None:
        body = store.predictions.get((cal_id, q.gear, q.key(), q.uncertainty, q.features))
        if body is not None:
            return Response(body, media_type="application/json")
    body = await run_in_threadpool(_resolve_and_compute, store, q.gear, q.calibration, q, q.uncertainty, q.features)
    return Response(body, media_type="application/json")


def _batch(store: CalibrationStore, body: PredictionBatchIn) -> bytes:
    loaded = store.resolve(body.gear, body.calibration)
    items = []
    for i, cond in enumerate(body.conditions):
        try:
            items.append(_compute(store, loaded.id, body.gear, cond, body.uncertainty, body.features))
        except ApiError as exc:
            raise ApiError(exc.status, exc.code, f"conditions[{i}]: {exc.message}", field=f"conditions.{i}") from None
        except ShimmyError as exc:
            raise ApiError(422, "invalid_request", f"conditions[{i}]: {exc}", field=f"conditions.{i}") from None
    head = json.dumps({"gear": body.gear, "calibration_id": loaded.id}, separators=(",", ":"))[:-1]
    return head.encode() + b',"items":[' + b",".join(items) + b"]}"


@router.post("/predictions", summary="Predict stability at several conditions", response_class=Response,
             responses={200: {"model": PredictionBatchOut, "description": "The predictions, in order"},
                        **error_responses(401, 403, 404, 422, 429)})
async def post_predictions(body: PredictionBatchIn, request: Request,
                           _principal: Principal = Depends(require_role("reader"))) -> Response:
    """The predictions of ``GET /predictions`` for each condition, all from one calibration (named once).

    422 beyond ``max_batch_predictions`` conditions (default 200) or for an invalid condition (``field``
    names it, e.g. ``conditions.3``); 404 when the gear has no succeeded calibration."""
    limit = request.app.state.settings.max_batch_predictions
    if len(body.conditions) > limit:
        raise ApiError(422, "too_many_conditions", f"{len(body.conditions)} conditions: at most {limit} per request",
                       field="conditions")
    out = await run_in_threadpool(_batch, calibration_store(request), body)
    return Response(out, media_type="application/json")


@router.get("/ping", summary="A trivial route (liveness; the prediction benchmark's baseline)",
            responses={200: {"content": {"application/json": {"example": {"ok": True}}}}})
async def ping() -> Response:
    """``{"ok": true}``, without touching the database."""
    return Response(b'{"ok":true}', media_type="application/json")

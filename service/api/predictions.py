"""Predictions for strut heights nobody has tested: ``GET /predictions`` (one condition), ``POST /predictions``
(a batch), and ``GET /ping`` (a trivial route, the baseline of the prediction benchmark).

A prediction comes from :func:`calibration.predict.predict` under a **succeeded** calibration (``latest`` of the
gear by default, or an id) and always names it (``calibration_id``): stability and the probability of
stability (parameter samples pushed through the modal analysis), the modes, the critical speeds over a speed
range with a standard deviation and a 95 % interval each, and the predicted dominant frequency and amplitude
of the bench features with their standard deviations. 404 when the gear has no succeeded calibration.

``calibration=nominal`` predicts from the gear file's own coefficients instead (no calibration needed, e.g. the
paper's ``paper-nlg``): stability, modes and the critical speeds of :func:`calibration.hopf.critical_speeds`
(the numbers of ``shimmylab critical-speeds``) and, at an unstable condition, the limit cycle (``limit_cycle``,
without a band: ``band_note``), without uncertainty (``uncertainty`` null, with a ``note``) and without bench
features. A calibrated prediction's ``limit_cycle`` carries the standard deviations of the amplitudes, period and
frequency from the calibration's covariance (:func:`calibration.predict.limit_cycle_band`).

Envelope: the condition is checked against the gear's envelope
(:func:`calibration.gear.check_condition`) before anything is computed; outside it the answer is 422
``outside_envelope`` naming the field, with the envelope and the ``violations``. ``extrapolate=true``
computes anyway and the answer says ``"extrapolated": true``.

Cost: a new computation runs under the wall-time budget ``compute_time_budget_s``
(:mod:`service.compute_limit`: in a pre-forked worker process, killed at the deadline, 503 with ``Retry-After``);
a batch is at most ``max_batch_predictions`` conditions and shares one budget.

The routes parse the request and shape the answer; the use cases are :mod:`service.predictions`.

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
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from calibration.parameters import QUANTITIES
from service import gears, predictions
from service.api._compute import calibration_store, computed
from service.api.condition_fields import Load, Pressure, Speed, StrutOuterLength, describe
from service.api.deps import Principal, require_role, single_query_values
from service.api.errors import error_responses
from service.common import ID_PATTERN
from service.predictions import Point, PredictionRequest

router = APIRouter(tags=["predictions"], dependencies=[Depends(single_query_values)])

Uncertainty = Literal["linearised", "samples"]
CALIBRATION_REF = f"^(latest|nominal|{ID_PATTERN})$"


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

    def point(self) -> Point:
        """The rounded condition (cache key and the values predicted)."""
        return predictions.point(self.strut_outer_length, self.speed, self.load, self.pressure, self.speed_min,
                                 self.speed_max)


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

    def ask(self) -> PredictionRequest:
        """What to predict, besides the condition."""
        return PredictionRequest(self.gear, self.calibration, self.uncertainty, self.features, self.extrapolate)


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


class LimitCycleOut(BaseModel):
    """The limit cycle at an unstable condition: the orbit of the limit-cycle branch reaching it."""

    model_config = ConfigDict(extra="allow")

    speed: float = Field(description="speed of the orbit [m/s]")
    amplitudes: dict[str, float] = Field(description="half peak-to-peak amplitudes: theta [rad], phi [rad], the "
                                         "vibrometer velocity [m/s] (when the gear has a vibrometer spot)")
    frequency_hz: float = Field(description="frequency of the cycle [Hz]")
    period: float = Field(description="period [s]")
    stable: bool = Field(description="the orbit is stable (Floquet multipliers inside the unit circle)")
    hopf: dict[str, Any] | None = Field(None, description="the Hopf point of its branch")
    amplitude_std: dict[str, float | None] | None = Field(None, description="standard deviations of the "
                                                          "amplitudes from the calibration's covariance "
                                                          "(linearised); null for nominal (`band_note`)")
    period_std: float | None = Field(None, description="standard deviation of the period [s]")
    frequency_std: float | None = Field(None, description="standard deviation of the frequency [Hz]")
    band_method: str | None = Field(None, description="`linearised`; null without a band")
    band_note: str | None = Field(None, description="why a standard deviation is null")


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
    limit_cycle: LimitCycleOut | None = Field(None, description="at an unstable condition (with `features`): the "
                                              "limit cycle of the branch there, with its band under a calibration; "
                                              "null when no branch reaches the condition")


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

    def ask(self) -> PredictionRequest:
        """What to predict, besides the conditions."""
        return PredictionRequest(self.gear, self.calibration, self.uncertainty, self.features, self.extrapolate)


class PredictionBatchOut(BaseModel):
    """Predictions in the order of the conditions."""

    gear: str
    calibration_id: int | None
    items: list[PredictionOut]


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
    store = calibration_store(request)
    ask, pt = query.ask(), query.point()
    body = predictions.cached(store, ask, pt)  # no database, no model
    if body is None:
        body = await computed(request, predictions.predict, store, ask, pt)
    raw = bytes(request.scope.get("query_string", b""))
    if len(raw) <= MAX_REMEMBERED_QUERY:     # a padded spelling of a query is answered, not kept
        store.queries.put(raw, (ask, pt))
    return Response(body, media_type="application/json")


#: The longest raw query string whose parse is remembered for the fast path [bytes] (a prediction's is about 100;
#: the values' padding, e.g. ``speed=11.000...0``, would otherwise let one client keep up to ~64 kB per entry).
MAX_REMEMBERED_QUERY = 1024


def remembered_answer(store: Any, query_string: bytes) -> bytes | None:
    """The cached answer of a ``GET /predictions`` whose raw query string ``query_string`` has been answered
    before (:attr:`service.prediction_cache.CalibrationStore.queries`: the same bytes parse to the same request),
    found as :func:`service.predictions.cached` finds it (``latest`` as remembered, the answer still in the
    cache), or None: then the route answers (parsing, checks, computation)."""
    parsed = store.queries.get(bytes(query_string))
    return None if parsed is None else predictions.cached(store, *parsed)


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
    out = await run_in_threadpool(predictions.predict_batch, calibration_store(request), body.ask(),
                                  [c.point() for c in body.conditions])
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

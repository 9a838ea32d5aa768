"""Limit cycles past the shimmy boundary: ``GET /limit-cycles`` -- every branch of periodic orbits born at a Hopf
point in a speed range, with its stability, folds and the hysteresis interval, as JSON or a PNG bifurcation diagram.

The branches come from :func:`calibration.cycles.limit_cycles` (orthogonal collocation, pseudo-arclength
continuation in speed, Floquet multipliers): per orbit the speed [m/s], period [s], amplitudes of theta [rad],
phi [rad] and of the vibrometer velocity z_m phi' [m/s] (z_m from ``z_m`` or the gear's ``[bench]``), the
multipliers and the stability; per branch its Hopf point (speed, frequency, first Lyapunov coefficient,
criticality), its folds, its hysteresis interval (between V_Hopf and V_fold) for a subcritical Hopf point, and where and
why it stopped (``stop_reason``: ``range_end``, ``max_points``, ``time_budget``, ``step_too_small``,
``singular_jacobian``, ``amplitude_zero``, ``diverged``).

Coefficients as for the stability map (:mod:`service.api.maps`): with a calibration (``latest`` or an id; the
default is the gear's latest succeeded one when it has any) its fitted values enter as in
:func:`calibration.bench.calibrated_overrides`, under its model variant; ``calibration=nominal`` uses the gear
file's coefficients. With a calibration (and ``band=true``, the default) ``band`` holds, per branch, the
standard deviation of its Hopf speed and of its fold speed from the calibration's covariance, by the
linearisation of the critical speed (:func:`calibration.cycles.diagram_band`); the amplitudes carry no band
(``note``).

Envelope: the strut length, load, pressure and the speed range are checked against the gear's envelope before
anything is computed (422 ``outside_envelope`` unless ``extrapolate=true``; 422 ``outside_model_domain`` outside
the physical bounds). Errors: 422 ``no_hopf_point`` (field ``speed_min``) when no branch starts in the range,
422 ``singular_jacobian`` when a branch cannot start; a branch cut by the point budget or the time budget is
an answer (its ``stop_reason``), not an error. Cost: ``points`` per branch (at most 400), the whole diagram
under ``compute_time_budget_s`` (:mod:`service.api.budget`): each branch stops by itself at 80 % of it, so
that the answer carries what was computed. Answers are cached per calibration and query.

The paper's gear at its nominal condition, as a picture:
``/api/v1/limit-cycles?gear=paper-nlg&calibration=nominal&speed_min=2&speed_max=120&format=png``
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from sqlalchemy import Engine

from calibration.bench import calibrated_overrides
from calibration.cycles import NoHopfPointError, SingularJacobianError, diagram_band, limit_cycles
from calibration.gear import Gear, check_condition, check_domain, envelope
from calibration.parameters import QUANTITIES
from service import gears
from service.api._cache import LoadedCalibration, calibration_store
from service.api.budget import bounded
from service.api.conditions import Load, Pressure, Speed, SpotDistance, StrutOuterLength, describe
from service.api.deps import Principal, get_engine, require_role, single_query_values
from service.api.errors import ApiError, error_responses
from service.api.maps import _source
from service.api.predictions import domain_error, envelope_error
from service.common import ID_PATTERN, jsonable
from service.plots.calibration import figure_bytes
from service.plots.cycles import plot_limit_cycles

router = APIRouter(tags=["limit-cycles"], dependencies=[Depends(single_query_values)])

#: Largest number of orbits per branch a request may ask for [-].
MAX_POINTS = 400
#: Share of the compute budget the branches may use before they stop by themselves [-].
BUDGET_SHARE = 0.8
#: What the answer says about the uncertainty band.
BAND_NOTE = ("the orbits are computed at the coefficients' point values; with a calibration, `band` gives the "
             "standard deviation of each branch's Hopf and fold speeds (linearised), no band of the amplitudes")


class LimitCycleQuery(BaseModel):
    """The query of ``GET /limit-cycles`` [SI units]."""

    model_config = ConfigDict(extra="forbid")

    gear: str = Field(min_length=1, max_length=200, pattern=f"^{gears.NAME_PATTERN}$",
                      description="gear name, e.g. `paper-nlg`")
    speed_min: Speed = Field(2.0, description="lowest speed of the branches [m/s]")
    speed_max: Speed = Field(120.0, description="highest speed of the branches [m/s]")
    strut_outer_length: StrutOuterLength | None = Field(None, validation_alias=AliasChoices(
        *QUANTITIES["strut_outer_length"].names), description=describe("strut_outer_length", "default the gear's"))
    load: Load | None = Field(None, description=describe("load", "default the gear's"))
    pressure: Pressure | None = Field(None, description=describe("pressure", "default the gear's"))
    z_m: SpotDistance | None = Field(None, description=describe("z_m", "for the velocity amplitude; default the "
                                                                "gear's [bench] z_m"))
    points: int = Field(100, ge=2, le=MAX_POINTS, description="orbits per branch at most [-]")
    calibration: str | None = Field(None, pattern=f"^(latest|nominal|{ID_PATTERN})$",
                                    description="`latest`, an id, or `nominal` (the gear file's coefficients); "
                                                "default the latest succeeded calibration if any, else nominal")
    output: Literal["theta", "phi", "velocity"] = Field("theta", description="amplitude drawn in the PNG")
    band: bool = Field(True, description="with a calibration: the standard deviations of the Hopf and fold speeds")
    extrapolate: bool = Field(False, description="compute even outside the gear's envelope (the answer says "
                              "`extrapolated: true`)")
    format: Literal["json", "png"] = Field("json", description="`json` or `png`")

    @field_validator("speed_max")
    @classmethod
    def _range(cls, value: float, info: ValidationInfo) -> float:
        lo = info.data.get("speed_min")
        if lo is not None and not lo < value:
            raise ValueError(f"speed_max = {value} m/s must be above speed_min = {lo} m/s")
        return value


def _conditions(gear: Gear, q: LimitCycleQuery) -> dict[str, float]:
    """The fixed conditions given, as model_parameters keywords."""
    out: dict[str, float] = {"strut_outer_length": float(q.strut_outer_length or gear.params["L1"])}
    if q.load is not None:
        out["load"] = float(q.load)
    if q.pressure is not None:
        out.update(p_L=float(q.pressure), p_R=float(q.pressure))
    return out


def check_cycle_envelope(gear: Gear, q: LimitCycleQuery, fixed: dict[str, float]) -> bool:
    """True when the query leaves the envelope and ``extrapolate`` allows it; else the 422s of
    :mod:`service.api.predictions` (``outside_envelope``, ``outside_model_domain``)."""
    cond: dict[str, Any] = {"speed": [q.speed_min, q.speed_max], **fixed}
    violations = check_condition(gear, cond)
    if violations and not q.extrapolate:
        err = envelope_error(gear, violations)
        if err.field == "speed":
            err.field = "speed_min" if not envelope(gear)["speed"].contains(q.speed_min) else "speed_max"
        raise err
    domain = check_domain(gear, cond)
    if domain:
        err = domain_error(gear, domain)
        if err.field == "speed":       # the query's name of the end outside the physical bounds
            err.field = "speed_min" if check_domain(gear, {**fixed, "speed": q.speed_min}) else "speed_max"
        raise err
    return bool(violations)


def _build(gear: Gear, loaded: LoadedCalibration | None, version: int, q: LimitCycleQuery, fixed: dict[str, float],
           extrapolated: bool, budget_s: float, entry: dict[str, Any] | None) -> dict[str, Any]:
    """The diagram's JSON document and the requested rendering (pure computation, in the budgeted child)."""
    if entry is None:
        overrides = calibrated_overrides(loaded.result.values()) if loaded else {}
        variant = loaded.result.variant if loaded else None
        seconds = BUDGET_SHARE * budget_s if budget_s > 0 else None
        try:
            diagram = limit_cycles(gear, (q.speed_min, q.speed_max), variant=variant, z_m=q.z_m, max_points=q.points,
                                   max_seconds=seconds, **fixed, **overrides)
        except NoHopfPointError as exc:
            raise ApiError(422, "no_hopf_point", str(exc), field="speed_min") from None
        except SingularJacobianError as exc:
            raise ApiError(422, "singular_jacobian", str(exc), field="speed_min") from None
        band = None
        if loaded is not None and q.band:
            band = diagram_band(gear, loaded.result, diagram, z_m=q.z_m, max_points=q.points, **fixed)
        doc = jsonable(diagram.to_dict())
        doc.update({"calibration_id": loaded.id if loaded else None,
                    "calibration": str(loaded.id) if loaded else "nominal", "gear_version": version,
                    "variant": variant or gear.variant, "extrapolated": extrapolated,
                    "coefficients": ({k: float(v) for k, v in loaded.result.values().items()} if loaded
                                     else "nominal"), "band": band, "note": BAND_NOTE})
        entry = {"diagram": diagram, "doc": doc, "rendered": {}}
    key = "json" if q.format == "json" else f"png:{q.output}"
    if key not in entry["rendered"]:
        if q.format == "json":
            entry["rendered"][key] = json.dumps(entry["doc"], separators=(",", ":"), allow_nan=False).encode()
        else:
            cal_text = f"calibration {loaded.id}" if loaded else "nominal coefficients"
            title = (f"{gear.name} v{version} ({cal_text}): limit cycles, L1 = {fixed['strut_outer_length']:g} m"
                     + (" -- EXTRAPOLATED outside the gear's envelope" if extrapolated else ""))
            entry["rendered"][key] = figure_bytes(plot_limit_cycles(entry["diagram"], q.output, title=title), "png")
    return entry


@router.get("/limit-cycles", summary="Limit-cycle branches past the shimmy boundary: amplitude, stability, folds "
            "and the hysteresis speed", response_class=Response,
            responses={200: {"content": {"application/json": {}, "image/png": {}},
                             "description": "The branches as JSON, or the bifurcation diagram as PNG"},
                       **error_responses(401, 403, 404, 422, 429, 503)})
async def get_limit_cycles(request: Request, query: Annotated[LimitCycleQuery, Query()],
                           _principal: Principal = Depends(require_role("reader")),
                           engine: Engine = Depends(get_engine)) -> Response:
    """Every limit-cycle branch born at a Hopf point in [speed_min, speed_max]: the orbits (speed, period,
    amplitudes of theta, phi and the vibrometer velocity, Floquet multipliers, stability), the folds of cycles and,
    for a subcritical Hopf point, the hysteresis interval between V_Hopf and V_fold (straight rolling is stable
    there, but shimmy once started survives up to V_fold, the hysteresis speed).

    422 ``no_hopf_point`` when the range holds no Hopf point, ``singular_jacobian`` when a branch cannot start,
    ``outside_envelope`` outside the gear's envelope (unless ``extrapolate=true``); 404 for an unknown gear or
    calibration; 503 (``Retry-After``) over the time budget."""
    q = query
    settings = request.app.state.settings
    store = calibration_store(request)
    gear, version, loaded = await run_in_threadpool(_source, engine, store, q.gear, q.calibration)
    fixed = _conditions(gear, q)
    extrapolated = check_cycle_envelope(gear, q, fixed)   # before any computation
    ident = loaded.id if loaded else ("nominal", gear.sha256)
    key = ("limit-cycles", ident, q.gear, q.speed_min, q.speed_max, tuple(sorted(fixed.items())), q.z_m, q.points,
           q.band, extrapolated)
    entry = store.maps.get(key)
    rendered = "json" if q.format == "json" else f"png:{q.output}"
    if entry is None or rendered not in entry["rendered"]:
        budget = settings.compute_time_budget_s
        entry = await bounded(request, _build, gear, loaded, version, q, fixed, extrapolated, budget, entry,
                              budget_s=budget, what="the limit-cycle branches")
        store.maps.put(key, entry)
    media = "application/json" if q.format == "json" else "image/png"
    return Response(entry["rendered"][rendered], media_type=media)

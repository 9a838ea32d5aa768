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
file's coefficients. With a calibration (and ``band=true``, the default) every orbit carries the standard
deviations of its amplitudes (``amplitude_std``: theta [rad], phi [rad], velocity [m/s]), period
(``period_std`` [s]) and frequency (``frequency_std`` [Hz]) from the calibration's covariance
(:func:`calibration.cycles.branch_band`, the linearisation of :func:`calibration.cycles.amplitude_band`), shaded
as amplitude +- one standard deviation in the PNG, and ``band`` holds, per branch, the standard deviation of its
Hopf speed and of its fold speed, by the linearisation of the critical speed
(:func:`calibration.cycles.diagram_band`), and ``amplitude_note`` (why some orbits have no band). Near a Hopf
point or a fold (within 2 ``hopf_std`` or 2 ``fold_std``), or where it depends on the difference step, the
linearised band does not hold: such an orbit's stds are null and its ``amplitude_note`` says why. Without a band
(nominal coefficients, ``band=false``) those fields are null and ``band_note`` says why. The JSON's fields are in
the OpenAPI schema ``LimitCyclesOut``.

Envelope: the strut length, load, pressure and the speed range are checked against the gear's envelope before
anything is computed (422 ``outside_envelope`` unless ``extrapolate=true``; 422 ``outside_model_domain`` outside
the physical bounds). Errors: 422 ``no_hopf_point`` (field ``speed_min``) when the range holds no Hopf point,
422 ``singular_jacobian`` when no branch of the range can start; a branch that cannot start (a degenerate Hopf
point, a first orbit that does not converge) while another does is an empty branch of the answer (stop reason
``singular_jacobian``, its ``stop_message`` says why), and a branch cut by the point budget or the time budget
is an answer (its ``stop_reason``), not an error. Cost: ``points`` per branch (at most 400), the whole diagram
under ``compute_time_budget_s`` (:mod:`service.compute_limit`): each branch stops by itself at 80 % of it, so
that the answer carries what was computed. Answers are cached per calibration and query.

The paper's gear at its nominal condition, as a picture:
``/api/v1/limit-cycles?gear=paper-nlg&calibration=nominal&speed_min=2&speed_max=120&format=png``

The route parses the query and shapes the answer; the use case is :func:`service.limit_cycles.limit_cycle_diagram`.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from service import limit_cycles
from service.api._compute import calibration_store, computed
from service.api.condition_fields import Load, Pressure, Speed, SpotDistance, StrutOuterLength, optional
from service.api.deps import Principal, require_role, single_query_values
from service.api.errors import error_responses
from service.api.types import CalibrationRef, GearRef
from service.limit_cycles import MAX_POINTS

router = APIRouter(tags=["limit-cycles"], dependencies=[Depends(single_query_values)])


class LimitCycleQuery(BaseModel):
    """The query of ``GET /limit-cycles`` [SI units]."""

    model_config = ConfigDict(extra="forbid")

    gear: GearRef = Field(description="gear name, e.g. `paper-nlg`")
    speed_min: Speed = Field(2.0, description="lowest speed of the branches [m/s]")
    speed_max: Speed = Field(120.0, description="highest speed of the branches [m/s]")
    strut_outer_length: StrutOuterLength | None = optional("strut_outer_length", "default the gear's",
                                                           other_names=True)
    load: Load | None = optional("load", "default the gear's")
    pressure: Pressure | None = optional("pressure", "default the gear's")
    z_m: SpotDistance | None = optional("z_m", "for the velocity amplitude; default the gear's [bench] z_m")
    points: int = Field(100, ge=2, le=MAX_POINTS, description="orbits per branch at most [-]")
    calibration: CalibrationRef | None = Field(None, description="`latest`, an id, or `nominal` (the gear file's "
                                               "coefficients); default the latest succeeded calibration if any, "
                                               "else nominal")
    output: Literal["theta", "phi", "velocity"] = Field("theta", description="amplitude drawn in the PNG")
    band: bool = Field(True, description="with a calibration: the standard deviations of every orbit's amplitudes "
                       "and period and of the Hopf and fold speeds")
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

    def request(self) -> limit_cycles.CycleRequest:
        """The branches asked for."""
        return limit_cycles.CycleRequest(**self.model_dump())


class _Open(BaseModel):
    model_config = ConfigDict(extra="allow")


class OrbitOut(_Open):
    """One periodic orbit of a branch."""

    parameter: float = Field(description="speed of the orbit [m/s]")
    period: float = Field(description="period [s]")
    frequency_hz: float = Field(description="frequency [Hz]")
    amplitudes: dict[str, float] = Field(description="half peak-to-peak amplitudes: theta [rad], phi [rad], "
                                         "velocity (the vibrometer's, z_m phi') [m/s]")
    stable: bool = Field(description="every nontrivial Floquet multiplier inside the unit circle")
    multipliers: list[list[float]] = Field(description="nontrivial Floquet multipliers as [re, im], largest first")
    amplitude_std: dict[str, float] | None = Field(description="standard deviations of the amplitudes from the "
                                                   "calibration's covariance (linearised) [units of `amplitudes`]; "
                                                   "null without a band (`band_note`) or where it does not hold "
                                                   "(`amplitude_note`)")
    period_std: float | None = Field(description="standard deviation of the period [s]; null as `amplitude_std`")
    frequency_std: float | None = Field(description="standard deviation of the frequency [Hz]; null as "
                                        "`amplitude_std`")
    amplitude_note: str | None = Field(description="why this orbit has no band under a calibration (within 2 std of "
                                       "the Hopf point or a fold, a band that depends on the difference step, the "
                                       "budget); null when it has one, or when the answer has none (`band_note`)")


class BranchOut(_Open):
    """A branch of periodic orbits continued from a Hopf point."""

    hopf: dict[str, Any] = Field(description="its Hopf point: parameter [m/s], frequency_hz [Hz], first_lyapunov, "
                                 "slope [1/s per m/s], criticality, label")
    parameter: str = Field(description="continuation parameter (`speed`)")
    points: list[OrbitOut] = Field(description="the orbits in continuation order")
    events: list[dict[str, Any]] = Field(description="folds, period-doubling and torus points (kind, parameter "
                                         "[m/s], index, amplitudes, period [s])")
    folds: list[float] = Field(description="speeds of the folds of cycles [m/s]")
    hysteresis_interval: list[float] | None = Field(description="[V_lo, V_hi] between the Hopf point and the fold "
                                                    "of a subcritical Hopf point [m/s]")
    hysteresis_speed: float | None = Field(description="the fold below which no shimmy of this branch survives [m/s]")
    hysteresis_reason: str | None = Field(description="why `hysteresis_speed` is null")
    straight_rolling_stable_in_interval: bool | None = Field(description="straight rolling stable in the middle of "
                                                             "the hysteresis interval")
    stop_reason: str = Field(description="`range_end`, `max_points`, `time_budget`, `step_too_small`, "
                             "`singular_jacobian`, `amplitude_zero` or `diverged`")
    stop_message: str = Field(description="the stop in words, with where it happened")


class SpeedBandOut(_Open):
    """The band of one branch's Hopf and fold speeds under the calibration."""

    hopf_std: float | None = Field(description="standard deviation of the Hopf speed [m/s]")
    fold_std: float | None = Field(description="standard deviation of the first fold's speed [m/s]; null without one")
    method: str = Field(description="`linearised`")
    note: str | None = Field(None, description="why a standard deviation is null (e.g. the band's share of the "
                             "budget ran out)")
    amplitude_note: str | None = Field(None, description="why some orbits of the branch have no band")


class LimitCyclesOut(_Open):
    """The limit-cycle branches of a speed range (JSON)."""

    gear: str
    parameter: str = Field(description="`speed`")
    unit: str = Field(description="unit of the parameter (`m/s`)")
    range: list[float] = Field(description="[speed_min, speed_max] [m/s]")
    conditions: dict[str, Any] = Field(description="the fixed conditions [SI]")
    z_m: float | None = Field(description="vibrometer spot of the velocity amplitude [m]")
    hysteresis_intervals: list[list[float]] = Field(description="every branch's hysteresis interval [m/s]")
    hysteresis_speed: float | None = Field(description="the diagram's hysteresis speed [m/s]")
    hysteresis_reason: str | None = Field(description="why `hysteresis_speed` is null")
    branches: list[BranchOut]
    band: list[SpeedBandOut] | None = Field(description="per branch, with a calibration: the band of its Hopf and "
                                            "fold speeds; null without a band")
    band_note: str | None = Field(description="why there is no band (nominal coefficients, `band=false`)")
    calibration_id: int | None
    calibration: str = Field(description="`nominal`, or the calibration id used")
    gear_version: int
    variant: str
    extrapolated: bool
    coefficients: dict[str, float] | str = Field(description="the fitted coefficients used, or `nominal`")
    note: str = Field(description="what the standard deviations are")


@router.get("/limit-cycles", summary="Limit-cycle branches past the shimmy boundary: amplitude, stability, folds "
            "and the hysteresis speed", response_class=Response,
            responses={200: {"model": LimitCyclesOut, "content": {"image/png": {}},
                             "description": "The branches as JSON, or the bifurcation diagram as PNG"},
                       **error_responses(401, 403, 404, 422, 429, 503)})
async def get_limit_cycles(request: Request, query: Annotated[LimitCycleQuery, Query()],
                           _principal: Principal = Depends(require_role("reader"))) -> Response:
    """Every limit-cycle branch born at a Hopf point in [speed_min, speed_max]: the orbits (speed, period,
    amplitudes of theta, phi and the vibrometer velocity, Floquet multipliers, stability), the folds of cycles and,
    for a subcritical Hopf point, the hysteresis interval between V_Hopf and V_fold (straight rolling is stable
    there, but shimmy once started survives up to V_fold, the hysteresis speed).

    With a calibration each orbit carries the standard deviations of its amplitudes, period and frequency
    (``amplitude_std``, ``period_std``, ``frequency_std``; shaded in the PNG) and ``band`` those of each branch's
    Hopf and fold speeds.

    422 ``no_hopf_point`` when the range holds no Hopf point, ``singular_jacobian`` only when no branch of the
    range can start (a branch that cannot start beside one that does is an empty branch with stop reason
    ``singular_jacobian``), ``outside_envelope`` outside the gear's envelope (unless ``extrapolate=true``); 404 for
    an unknown gear or calibration; 503 (``Retry-After``) over the time budget."""
    body = await computed(request, limit_cycles.limit_cycle_diagram, calibration_store(request), query.request())
    return Response(body, media_type="application/json" if query.format == "json" else "image/png")

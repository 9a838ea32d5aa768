"""Stability maps: ``GET /stability-map`` -- the classified grid of two parameters with its Hopf curves, as JSON,
PNG or SVG, and, where a calibration is used, the uncertainty band of its stability boundaries.

Axes are ``NAME:LO:HI`` [SI units], NAME one of ``speed``, ``strut_outer_length`` (alias ``l1``), ``load``,
``pressure`` or a gear-file key (``C_sh``, ``p_L``, ...). Conditions that are not axes
come from ``speed`` / ``strut_outer_length`` / ``load`` / ``pressure`` or the gear's defaults.

Coefficients: with a calibration (``calibration=latest`` or an id; the default is the gear's latest succeeded
one when it has any) the fitted values enter as in :func:`calibration.bench.bench_parameters` -- ``c_theta``
as C_theta with C_sh = 0, ``k_lambda`` and ``C_phi`` as they are -- under the calibration's model variant, and
the band (:func:`calibration.map_band.boundary_band`) is the 2.5-97.5 % envelope (and mean ± 1 σ) of the
boundary along x (the critical speed when x is the speed) over ``map_band_samples`` parameter samples.
``calibration=nominal`` uses the gear file's own coefficients, without a band; the
JSON says ``"calibration": "nominal"``.

Envelope: the axes' ranges and the fixed conditions are checked against the gear's envelope
(:func:`calibration.gear.check_condition`) before anything is computed: outside it, 422 ``outside_envelope``
naming the axis (``x`` / ``y``) or the field, unless ``extrapolate=true`` (then ``"extrapolated": true``).
The default y axis is the envelope's strut-length range.

Cost: ``nx * ny`` is bounded by ``max_map_points``, the nodes along a speed axis by ``max_speed_samples``
(422 naming the limit), the band's samples by ``map_band_samples``; the computation runs under
``compute_time_budget_s`` (:mod:`service.compute_limit`, 503 with ``Retry-After`` beyond). Maps are cached per app.

The paper's planes (``paper-nlg``, nominal coefficients; ``docs/img/make_figures.py`` draws the same boxes):

- Figure 5, the (V, F_z) plane at L1 = 1.688, 1.588, 1.488 and 1.388 m (one map each; the figure overlays them):
  ``/api/v1/stability-map?gear=paper-nlg&calibration=nominal&x=speed:2:200&y=load:10000:600000&strut_outer_length=1.688``
- Figure 6, the (V, L1) plane at F_z = 160 kN:
  ``/api/v1/stability-map?gear=paper-nlg&calibration=nominal&x=speed:2:250&y=strut_outer_length:1.2:1.8&load=160000``

each with ``&format=png`` or ``&format=svg`` for the picture, and ``&nx=301&ny=301`` for the figures' grid.

The route parses the query and shapes the answer; the use case is :func:`service.maps.stability_map`.
"""

from __future__ import annotations

import json
from typing import Annotated, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from pydantic import BaseModel, ConfigDict, Field, ValidationInfo, field_validator

from calibration.parameters import parse_axis
from service import maps
from service.api._compute import calibration_store, computed
from service.api.condition_fields import Load, Pressure, Speed, StrutOuterLength, optional
from service.api.deps import Principal, require_role, single_query_values
from service.api.errors import error_responses
from service.api.types import CalibrationRef, GearRef

router = APIRouter(tags=["maps"], dependencies=[Depends(single_query_values)])


class MapQuery(BaseModel):
    """The query of ``GET /stability-map`` [SI units]; names as in :mod:`calibration.parameters`."""

    model_config = ConfigDict(extra="forbid")

    gear: GearRef = Field(description="gear name, e.g. `bench-uav`")
    x: str = Field("speed:5:20", max_length=120, description="x axis NAME:LO:HI [SI units]")
    y: str | None = Field(None, max_length=120, description="y axis NAME:LO:HI [SI units]; default "
                          "strut_outer_length over the gear's envelope")
    nx: int = Field(61, ge=2, le=2001, description="grid nodes along x [-]")
    ny: int = Field(61, ge=2, le=2001, description="grid nodes along y [-]")
    calibration: CalibrationRef | None = Field(None, description="`latest`, an id, or `nominal` (the gear file's own "
                                               "coefficients); default the latest succeeded calibration if the gear "
                                               "has one, else nominal")
    extrapolate: bool = Field(False, description="compute even where the axes or conditions leave the gear's "
                              "envelope (the answer says `extrapolated: true`); default: 422 `outside_envelope`")
    speed: Speed | None = optional("speed", "fixed when not an axis")
    strut_outer_length: StrutOuterLength | None = optional("strut_outer_length", "fixed when not an axis",
                                                           other_names=True)
    load: Load | None = optional("load", "fixed when not an axis")
    pressure: Pressure | None = optional("pressure", "fixed when not an axis")
    curves: bool = Field(True, description="compute the Hopf curves")
    band: bool = Field(True, description="compute the uncertainty band (with a calibration)")
    format: Literal["json", "png", "svg", "csv", "parquet"] = Field(
        "json", description="`json`, `png`, `svg`, or the grid as a long table (one row per node, the columns of the "
        "client's `.to_frame()`) as `csv` or `parquet`")

    @field_validator("x", "y")
    @classmethod
    def _axis(cls, text: str | None) -> str | None:
        if text is not None:
            parse_axis(text)  # a ParameterError is a ValueError: 422 naming the axis
        return text

    @field_validator("y")
    @classmethod
    def _two_axes(cls, text: str | None, info: ValidationInfo) -> str | None:
        if text is not None and "x" in info.data and parse_axis(info.data["x"])[0] == parse_axis(text)[0]:
            raise ValueError(f"x and y are both {parse_axis(text)[0]}: choose two different parameters")
        return text

    def request(self) -> maps.MapRequest:
        """The map asked for (the format aside)."""
        return maps.MapRequest(**self.model_dump(exclude={"format"}))


MEDIA = {"json": "application/json", "png": "image/png", "svg": "image/svg+xml"}


@router.get("/stability-map", summary="Stability map with Hopf curves and the critical boundary's uncertainty band",
            response_class=Response,
            responses={200: {"content": {"application/json": {}, "image/png": {}, "image/svg+xml": {},
                                         "text/csv": {}, "application/vnd.apache.parquet": {}},
                             "description": "The map as JSON (grid, classes, curves, band), PNG or SVG"},
                       **error_responses(401, 403, 404, 422, 429)})
async def get_stability_map(request: Request, query: Annotated[MapQuery, Query()],
                            _principal: Principal = Depends(require_role("reader"))) -> Response:
    """The map (classes 0 stable, 1 torsional shimmy, 2 lateral shimmy, 3 both; least damping ratio; Hopf curves
    and double-Hopf points) and, with a calibration, the band of its boundaries along x over parameter samples.

    422 for a malformed axis, the same parameter on both axes, a fixed condition that is also an axis,
    ``nx * ny`` above ``max_map_points``, more than ``max_speed_samples`` nodes along a speed axis, or axes or
    conditions outside the gear's envelope (``outside_envelope``, unless ``extrapolate=true``); 404 for an
    unknown gear or a calibration that does not exist; 503 (``Retry-After``) over the time budget."""
    fmt = query.format if query.format in MEDIA else "json"  # a table is made from the JSON document
    body = await computed(request, maps.stability_map, calibration_store(request), query.request(), fmt)
    if fmt != query.format:
        from service import tables_export as tx

        doc = json.loads(body)
        return tx.table_response(tx.map_columns(doc), tx.map_rows(doc), query.format, f"stability-map-{query.gear}")
    return Response(body, media_type=MEDIA[fmt])

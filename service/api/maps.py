"""Stability maps: ``GET /stability-map`` -- the classified grid of two parameters with its Hopf curves, as JSON,
PNG or SVG, and, where a calibration is used, the uncertainty band of its stability boundaries.

Axes are ``NAME:LO:HI`` [SI units], NAME one of ``speed``, ``strut_outer_length`` (aliases ``l1``, deprecated
``strut_length``), ``load``, ``pressure`` or a gear-file key (``C_sh``, ``p_L``, ...). Conditions that are not axes
come from ``speed`` / ``strut_outer_length`` / ``load`` / ``pressure`` or the gear's defaults.

Coefficients: with a calibration (``calibration=latest`` or an id; the default is the gear's latest succeeded
one when it has any) the fitted values enter as in :func:`calibration.bench.bench_parameters` -- ``c_theta``
as C_theta with C_sh = 0, ``k_lambda`` and ``C_phi`` as they are -- under the calibration's model variant, and
the band (:func:`calibration.map_band.boundary_band`) is the 2.5-97.5 % envelope (and mean ± 1 σ) of the
boundary along x (the critical speed when x is the speed) over ``map_band_samples`` parameter samples.
``calibration=none`` uses the gear file's nominal coefficients, without a band.

``nx * ny`` is bounded by the setting ``max_map_points`` (422 beyond). Maps are cached per app.
"""

from __future__ import annotations

import hashlib
import json
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from sqlalchemy import Engine

from calibration.gear import SCHEMA, Gear, load_gear
from calibration.map_band import boundary_band, map_overrides
from calibration.maps import stability_map
from calibration.parameters import QUANTITIES, parse_axis
from service.api._cache import CalibrationStore, LoadedCalibration, calibration_store
from service.api.calibrations import check_gear_known
from service.api.deps import Principal, get_engine, require_role, single_query_values
from service.api.errors import ApiError, error_responses
from service.api.predictions import ID_PATTERN
from service.plots.calibration import figure_bytes, plot_map_with_band

router = APIRouter(tags=["maps"], dependencies=[Depends(single_query_values)])

#: Largest grid of the band computation per axis [-] (the band is n_samples maps).
BAND_MAX_NODES = 81
_Finite = {"allow_inf_nan": False}
Axis = tuple[str, float, float]


class MapQuery(BaseModel):
    """The query of ``GET /stability-map`` [SI units]; names as in :mod:`calibration.parameters`."""

    model_config = ConfigDict(extra="forbid")

    gear: str = Field(min_length=1, max_length=200, description="gear name, e.g. `bench-uav`")
    x: str = Field("speed:5:20", max_length=120, description="x axis NAME:LO:HI [SI units]")
    y: str = Field("strut_outer_length:0.10:0.20", max_length=120, description="y axis NAME:LO:HI [SI units]")
    nx: int = Field(61, ge=2, le=2001, description="grid nodes along x [-]")
    ny: int = Field(61, ge=2, le=2001, description="grid nodes along y [-]")
    calibration: str | None = Field(None, pattern=f"^(latest|none|{ID_PATTERN})$",
                                    description="`latest`, an id, or `none` (nominal coefficients); default the "
                                                "latest succeeded calibration if the gear has one, else nominal")
    speed: float | None = Field(None, gt=0, le=1000, description="fixed speed [m/s] when not an axis", **_Finite)
    strut_outer_length: float | None = Field(None, gt=0, lt=SCHEMA["L1"].hi, validation_alias=AliasChoices(
        *QUANTITIES["strut_outer_length"].names), description="fixed L1 [m] when not an axis (deprecated alias "
        "`strut_length`)", **_Finite)
    load: float | None = Field(None, gt=0, le=1e8, description="fixed load F_z [N] when not an axis", **_Finite)
    pressure: float | None = Field(None, gt=0, lt=SCHEMA["p_L"].hi, description="fixed tyre pressure ratio [-] when "
                                   "not an axis", **_Finite)
    curves: bool = Field(True, description="compute the Hopf curves")
    band: bool = Field(True, description="compute the uncertainty band (with a calibration)")
    format: Literal["json", "png", "svg"] = Field("json", description="`json`, `png` or `svg`")

    @field_validator("x", "y")
    @classmethod
    def _axis(cls, text: str) -> str:
        parse_axis(text)  # a ParameterError is a ValueError: 422 naming the axis
        return text

    @field_validator("y")
    @classmethod
    def _two_axes(cls, text: str, info: ValidationInfo) -> str:
        if "x" in info.data and parse_axis(info.data["x"])[0] == parse_axis(text)[0]:
            raise ValueError(f"x and y are both {parse_axis(text)[0]}: choose two different parameters")
        return text

    @property
    def axes(self) -> tuple[Axis, Axis]:
        """The parsed axes (canonical name, lo, hi)."""
        return parse_axis(self.x), parse_axis(self.y)

    def fixed(self) -> dict[str, float]:
        """The fixed conditions that are given; 422 for one that is also an axis (named as sent)."""
        names = {a[0] for a in self.axes}
        out = {}
        for name in ("speed", "strut_outer_length", "load", "pressure"):
            value = getattr(self, name)
            if value is not None and name in names:
                raise ApiError(422, "invalid_request", f"{name} is an axis of the map; do not also fix it", field=name)
            if value is not None:
                out[name] = float(value)
        return out


def _gear_for(engine: Engine, store: CalibrationStore, gear: str, calibration: str | None
              ) -> tuple[Gear, LoadedCalibration | None]:
    if calibration == "none":
        check_gear_known(engine, gear)
        try:
            return load_gear(gear), None
        except Exception:  # noqa: BLE001 - a stored (uploaded) gear without a bundled file
            pass
        from sqlalchemy import select

        from service import tables
        from service.calibrations import gear_of_row
        from service.db import session_scope

        with session_scope(engine) as session:
            row = session.scalars(select(tables.Gear).where(tables.Gear.name == gear)
                                  .order_by(tables.Gear.id.desc())).first()
            return gear_of_row(row), None
    if calibration is None:
        try:
            loaded = store.resolve(gear, "latest")
        except ApiError as exc:
            if exc.status != 404:
                raise
            return _gear_for(engine, store, gear, "none")
        return loaded.gear, loaded
    loaded = store.resolve(gear, calibration)
    return loaded.gear, loaded


def _compute(engine: Engine, store: CalibrationStore, gear_name: str, calibration: str | None,
             x: tuple[str, float, float], y: tuple[str, float, float], nx: int, ny: int, fixed: dict[str, float],
             curves: bool, band: bool, fmt: str, n_samples: int) -> bytes:
    gear, loaded = _gear_for(engine, store, gear_name, calibration)
    ident = loaded.id if loaded else ("nominal", hashlib.sha256((gear.text or gear.name).encode()).hexdigest())
    key = (ident, gear_name, x, y, nx, ny, tuple(sorted(fixed.items())), curves, band, n_samples)

    def build() -> dict[str, Any]:
        overrides = map_overrides(loaded.result.values(), x, y) if loaded else {}
        variant = loaded.result.variant if loaded else None
        smap = stability_map(gear, x, y, nx=nx, ny=ny, curves=curves, variant=variant, **fixed, **overrides)
        bnd = None  # a ShimmyError of either is a 422 (service.api.errors)
        if loaded is not None and band:
            bnd = boundary_band(gear, loaded.result, x, y, nx=min(nx, BAND_MAX_NODES), ny=min(ny, BAND_MAX_NODES),
                                n_samples=n_samples, **fixed)
        doc = smap.to_dict()
        doc.update({"calibration_id": loaded.id if loaded else None,
                    "coefficients": ({k: float(v) for k, v in loaded.result.values().items()} if loaded else "nominal"),
                    "band": bnd.to_dict() if bnd is not None else None})
        return {"smap": smap, "band": bnd, "doc": doc, "rendered": {}}

    entry = store.maps.get_or_compute(key, build)
    rendered = entry["rendered"]
    if fmt not in rendered:
        if fmt == "json":
            rendered[fmt] = json.dumps(entry["doc"], separators=(",", ":"), allow_nan=False).encode()
        else:
            cal_text = f"calibration {loaded.id}" if loaded else "nominal coefficients"
            smap = entry["smap"]
            title = (f"{smap.gear} ({smap.variant} variant, {cal_text}): stability of straight rolling")
            fig = plot_map_with_band(smap, entry["band"], title=title)
            rendered[fmt] = figure_bytes(fig, fmt)
    return rendered[fmt]


MEDIA = {"json": "application/json", "png": "image/png", "svg": "image/svg+xml"}


@router.get("/stability-map", summary="Stability map with Hopf curves and the critical boundary's uncertainty band",
            response_class=Response,
            responses={200: {"content": {"application/json": {}, "image/png": {}, "image/svg+xml": {}},
                             "description": "The map as JSON (grid, classes, curves, band), PNG or SVG"},
                       **error_responses(401, 403, 404, 422, 429)})
async def get_stability_map(request: Request, query: Annotated[MapQuery, Query()],
                            _principal: Principal = Depends(require_role("reader")),
                            engine: Engine = Depends(get_engine)) -> Response:
    """The map (classes 0 stable, 1 torsional shimmy, 2 lateral shimmy, 3 both; least damping ratio; Hopf curves
    and double-Hopf points) and, with a calibration, the band of its boundaries along x over parameter samples.

    422 for a malformed axis, the same parameter on both axes, a fixed condition that is also an axis, or
    ``nx * ny`` above ``max_map_points``; 404 for an unknown gear or a calibration that does not exist."""
    q = query
    settings = request.app.state.settings
    if q.nx * q.ny > settings.max_map_points:
        raise ApiError(422, "map_too_large", f"nx * ny = {q.nx * q.ny} grid nodes: at most {settings.max_map_points} "
                       "(setting max_map_points)", field="nx")
    ax, ay = q.axes
    body = await run_in_threadpool(_compute, engine, calibration_store(request), q.gear, q.calibration, ax, ay, q.nx,
                                   q.ny, q.fixed(), q.curves, q.band, q.format, settings.map_band_samples)
    return Response(body, media_type=MEDIA[q.format])

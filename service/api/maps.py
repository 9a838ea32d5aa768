"""Stability maps: ``GET /stability-map`` -- the classified grid of two parameters with its Hopf curves, as JSON,
PNG or SVG, and, where a calibration is used, the uncertainty band of its stability boundaries.

Axes are ``NAME:LO:HI`` [SI units], NAME one of ``speed``, ``strut_length`` (also ``strut_outer_length``,
``l1``), ``load``, ``pressure`` or a gear-file key (``C_sh``, ``p_L``, ...). Conditions that are not axes
come from ``speed`` / ``strut_length`` / ``load`` / ``pressure`` or the gear's defaults.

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
import math
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from sqlalchemy import Engine

from calibration.errors import ShimmyError
from calibration.gear import Gear, load_gear
from calibration.hopf import canonical_parameter
from calibration.map_band import boundary_band, map_overrides
from calibration.maps import stability_map
from service.api._cache import CalibrationStore, LoadedCalibration, calibration_store
from service.api.calibrations import check_gear_known
from service.api.deps import Principal, get_engine, require_role
from service.api.errors import ApiError, error_responses
from service.plots.calibration import figure_bytes, plot_map_with_band

router = APIRouter(tags=["maps"])

_ALIASES = {"strut_length": "strut_outer_length"}
_FIXED = ("speed", "strut_outer_length", "load", "pressure")
_Finite = {"allow_inf_nan": False}
#: Largest grid of the band computation per axis [-] (the band is n_samples maps).
BAND_MAX_NODES = 81


def parse_axis(text: str, field: str) -> tuple[str, float, float]:
    """``NAME:LO:HI`` -> (canonical name, lo, hi); 422 naming ``field`` when malformed."""
    parts = text.split(":")
    if len(parts) != 3:
        raise ApiError(422, "invalid_axis", f"{field}={text!r}: expected NAME:LO:HI, e.g. speed:5:20", field=field)
    name, lo_s, hi_s = parts
    try:
        name = canonical_parameter(_ALIASES.get(name.strip(), name.strip()))
    except ShimmyError as exc:
        raise ApiError(422, "invalid_axis", f"{field}: {exc}", field=field) from None
    try:
        lo, hi = float(lo_s), float(hi_s)
    except ValueError:
        raise ApiError(422, "invalid_axis", f"{field}={text!r}: LO and HI must be numbers", field=field) from None
    if not (math.isfinite(lo) and math.isfinite(hi)) or not lo < hi:
        raise ApiError(422, "invalid_axis", f"{field}={text!r}: expected finite LO < HI", field=field)
    return name, lo, hi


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
        try:
            smap = stability_map(gear, x, y, nx=nx, ny=ny, curves=curves, variant=variant, **fixed, **overrides)
            bnd = None
            if loaded is not None and band:
                bnd = boundary_band(gear, loaded.result, x, y, nx=min(nx, BAND_MAX_NODES), ny=min(ny, BAND_MAX_NODES),
                                    n_samples=n_samples, **fixed)
        except (ValueError, ArithmeticError, np.linalg.LinAlgError) as exc:  # ShimmyError is a ValueError
            raise ApiError(422, "invalid_map", f"cannot compute this map: {exc}") from None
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
async def get_stability_map(
    request: Request,
    gear: str = Query(..., min_length=1, max_length=200, description="gear name, e.g. `bench-uav`"),
    x: str = Query("speed:5:20", max_length=120, description="x axis NAME:LO:HI [SI units]"),
    y: str = Query("strut_length:0.10:0.20", max_length=120, description="y axis NAME:LO:HI [SI units]"),
    nx: int = Query(61, ge=2, le=2001, description="grid nodes along x [-]"),
    ny: int = Query(61, ge=2, le=2001, description="grid nodes along y [-]"),
    calibration: str | None = Query(None, pattern=r"^(latest|none|[1-9][0-9]{0,9})$",
                                    description="`latest`, an id, or `none` (nominal coefficients); default the "
                                                "latest succeeded calibration if the gear has one, else nominal"),
    speed: float | None = Query(None, gt=0, le=1000, description="fixed speed [m/s] when not an axis", **_Finite),
    strut_length: float | None = Query(None, gt=0, le=100, description="fixed L1 [m] when not an axis", **_Finite),
    load: float | None = Query(None, gt=0, le=1e8, description="fixed load F_z [N] when not an axis", **_Finite),
    pressure: float | None = Query(None, gt=0, le=10, description="fixed tyre pressure ratio [-] when not an axis",
                                   **_Finite),
    curves: bool = Query(True, description="compute the Hopf curves"),
    band: bool = Query(True, description="compute the uncertainty band (with a calibration)"),
    format: Literal["json", "png", "svg"] = Query("json", description="`json`, `png` or `svg`"),
    _principal: Principal = Depends(require_role("reader")),
    engine: Engine = Depends(get_engine),
) -> Response:
    """The map (classes 0 stable, 1 torsional shimmy, 2 lateral shimmy, 3 both; least damping ratio; Hopf curves
    and double-Hopf points) and, with a calibration, the band of its boundaries along x over parameter samples.

    422 for a malformed axis, the same parameter on both axes, a fixed condition that is also an axis, or
    ``nx * ny`` above ``max_map_points``; 404 for an unknown gear or a calibration that does not exist."""
    settings = request.app.state.settings
    ax = parse_axis(x, "x")
    ay = parse_axis(y, "y")
    if ax[0] == ay[0]:
        raise ApiError(422, "invalid_axis", f"x and y are both {ax[0]}: choose two different parameters", field="y")
    if nx * ny > settings.max_map_points:
        raise ApiError(422, "map_too_large", f"nx * ny = {nx * ny} grid nodes: at most {settings.max_map_points} "
                       "(setting max_map_points)", field="nx")
    given = {"speed": speed, "strut_outer_length": strut_length, "load": load, "pressure": pressure}
    fixed = {}
    for name, value in given.items():
        if value is None:
            continue
        if name in (ax[0], ay[0]):
            q = "strut_length" if name == "strut_outer_length" else name
            raise ApiError(422, "invalid_request", f"{q} is an axis of the map; do not also fix it", field=q)
        fixed[name] = float(value)
    store = calibration_store(request)
    body = await run_in_threadpool(_compute, engine, store, gear, calibration, ax, ay, nx, ny, fixed, curves, band,
                                   format, settings.map_band_samples)
    return Response(body, media_type=MEDIA[format])

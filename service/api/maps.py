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
``compute_time_budget_s`` (:mod:`service.api.budget`, 503 with ``Retry-After`` beyond). Maps are cached per app.

The paper's planes (``paper-nlg``, nominal coefficients; ``docs/img/make_figures.py`` draws the same boxes):

- Figure 5, the (V, F_z) plane at L1 = 1.688, 1.588, 1.488 and 1.388 m (one map each; the figure overlays them):
  ``/api/v1/stability-map?gear=paper-nlg&calibration=nominal&x=speed:2:200&y=load:10000:600000&strut_outer_length=1.688``
- Figure 6, the (V, L1) plane at F_z = 160 kN:
  ``/api/v1/stability-map?gear=paper-nlg&calibration=nominal&x=speed:2:250&y=strut_outer_length:1.2:1.8&load=160000``

each with ``&format=png`` or ``&format=svg`` for the picture, and ``&nx=301&ny=301`` for the figures' grid.
"""

from __future__ import annotations

import json
from typing import Annotated, Any, Literal

from fastapi import APIRouter, Depends, Query, Request, Response
from fastapi.concurrency import run_in_threadpool
from pydantic import AliasChoices, BaseModel, ConfigDict, Field, ValidationInfo, field_validator
from sqlalchemy import Engine

from calibration.errors import GearFileError
from calibration.gear import CONDITION_ENVELOPE, CONDITION_KEY, SCHEMA, Gear, check_condition, check_domain, envelope
from calibration.map_band import boundary_band, map_overrides
from calibration.maps import stability_map
from calibration.parameters import QUANTITIES, parse_axis
from service import gears
from service.api._cache import CalibrationStore, LoadedCalibration, calibration_store
from service.api.budget import bounded
from service.api.conditions import Load, Pressure, Speed, StrutOuterLength, describe
from service.api.deps import Principal, get_engine, require_role, single_query_values
from service.api.errors import ApiError, error_responses
from service.api.predictions import domain_error, envelope_error
from service.common import ID_PATTERN
from service.plots.calibration import figure_bytes, plot_map_with_band

router = APIRouter(tags=["maps"], dependencies=[Depends(single_query_values)])

#: Largest grid of the band computation per axis [-] (the band is n_samples maps).
BAND_MAX_NODES = 81
Axis = tuple[str, float, float]


class MapQuery(BaseModel):
    """The query of ``GET /stability-map`` [SI units]; names as in :mod:`calibration.parameters`."""

    model_config = ConfigDict(extra="forbid")

    gear: str = Field(min_length=1, max_length=200, pattern=f"^{gears.NAME_PATTERN}$",
                      description="gear name, e.g. `bench-uav`")
    x: str = Field("speed:5:20", max_length=120, description="x axis NAME:LO:HI [SI units]")
    y: str | None = Field(None, max_length=120, description="y axis NAME:LO:HI [SI units]; default "
                          "strut_outer_length over the gear's envelope")
    nx: int = Field(61, ge=2, le=2001, description="grid nodes along x [-]")
    ny: int = Field(61, ge=2, le=2001, description="grid nodes along y [-]")
    calibration: str | None = Field(None, pattern=f"^(latest|nominal|{ID_PATTERN})$",
                                    description="`latest`, an id, or `nominal` (the gear file's own coefficients); "
                                                "default the latest succeeded calibration if the gear has one, else "
                                                "nominal")
    extrapolate: bool = Field(False, description="compute even where the axes or conditions leave the gear's "
                              "envelope (the answer says `extrapolated: true`); default: 422 `outside_envelope`")
    speed: Speed | None = Field(None, description=describe("speed", "fixed when not an axis"))
    strut_outer_length: StrutOuterLength | None = Field(None, validation_alias=AliasChoices(
        *QUANTITIES["strut_outer_length"].names), description=describe("strut_outer_length", "fixed when not an axis"))
    load: Load | None = Field(None, description=describe("load", "fixed when not an axis"))
    pressure: Pressure | None = Field(None, description=describe("pressure", "fixed when not an axis"))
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

    def axes(self, gear: Gear) -> tuple[Axis, Axis]:
        """The parsed axes (canonical name, lo, hi); the default y is L1 over ``gear``'s envelope."""
        if self.y is not None:
            return parse_axis(self.x), parse_axis(self.y)
        x = parse_axis(self.x)
        rng = envelope(gear)["strut_outer_length"]
        if x[0] == "strut_outer_length":
            raise ApiError(422, "invalid_request", "x is strut_outer_length: give y too (its default is "
                           "strut_outer_length)", field="y")
        return x, ("strut_outer_length", rng.lo, rng.hi)

    def fixed(self, gear: Gear) -> dict[str, float]:
        """The fixed conditions that are given; 422 for one that is also an axis (named as sent)."""
        names = {a[0] for a in self.axes(gear)}
        out = {}
        for name in ("speed", "strut_outer_length", "load", "pressure"):
            value = getattr(self, name)
            if value is not None and name in names:
                raise ApiError(422, "invalid_request", f"{name} is an axis of the map; do not also fix it", field=name)
            if value is not None:
                out[name] = float(value)
        return out


def _source(engine: Engine, store: CalibrationStore, gear: str, calibration: str | None
            ) -> tuple[Gear, int, LoadedCalibration | None]:
    """The gear, its version and the calibration of a map (blocking): nominal for ``nominal``/``none``, and
    for the default when the gear has no succeeded calibration."""
    if calibration in ("nominal", "none"):
        try:
            row, g = gears.resolve_gear(engine, gear)
        except gears.GearNotFoundError as exc:
            raise ApiError(404, "unknown_gear", str(exc), field="gear") from None
        return g, int(row.version), None
    if calibration is None:
        try:
            loaded = store.resolve(gear, "latest")
        except ApiError as exc:
            if exc.status != 404:
                raise
            return _source(engine, store, gear, "nominal")
        return loaded.gear, loaded.gear_version, loaded
    loaded = store.resolve(gear, calibration)
    return loaded.gear, loaded.gear_version, loaded


def _condition_ranges(x: Axis, y: Axis, fixed: dict[str, float]) -> tuple[dict[str, Any], dict[str, str]]:
    """The map's condition quantities as ranges for :func:`calibration.gear.check_condition`, and which request
    field each comes from."""
    cond: dict[str, Any] = {}
    origin: dict[str, str] = {}
    for name, value in fixed.items():
        for field in (("p_L", "p_R") if name == "pressure" else (name,)):
            cond[field], origin[field] = value, name
    for axis, (name, lo, hi) in (("x", x), ("y", y)):
        for field in (("p_L", "p_R") if name == "pressure" else (name,)):
            if field in CONDITION_ENVELOPE:
                cond[field], origin[field] = [lo, hi], axis
    return cond, origin


def check_map_envelope(gear: Gear, x: Axis, y: Axis, fixed: dict[str, float], extrapolate: bool) -> bool:
    """True when the map leaves the envelope and ``extrapolate`` allows it; 422 ``outside_envelope`` naming the
    axis or the fixed field when it does not."""
    for axis, (name, lo, hi) in (("x", x), ("y", y)):
        if name in SCHEMA and name not in CONDITION_KEY.values():  # a gear-file key: within its schema bounds
            try:
                gear.with_overrides(**{name: lo}).with_overrides(**{name: hi})
            except GearFileError as exc:
                raise ApiError(422, "invalid_request", f"axis {axis}: {exc}", field=axis) from None
    cond, origin = _condition_ranges(x, y, fixed)
    violations = check_condition(gear, cond)
    domain = check_domain(gear, cond)  # the physical bounds: no extrapolation lifts them
    for failed, error in ((violations and not extrapolate, envelope_error), (domain, domain_error)):
        if failed:
            found = violations if error is envelope_error else domain
            err = error(gear, found)
            err.field = origin.get(found[0].field, err.field)
            if err.field in ("x", "y"):
                err.message = f"axis {err.field}: {err.message}"
            raise err
    return bool(violations)


def _build(gear: Gear, loaded: LoadedCalibration | None, version: int, x: Axis, y: Axis, nx: int, ny: int,
           fixed: dict[str, float], curves: bool, band: bool, n_samples: int, extrapolated: bool,
           fmt: str, entry: dict[str, Any] | None) -> dict[str, Any]:
    """The map entry (the map, its band, the rendered JSON and pictures) with ``fmt`` rendered: a pure
    computation, run in the budgeted worker."""
    if entry is None:
        overrides = map_overrides(loaded.result.values(), x, y) if loaded else {}
        variant = loaded.result.variant if loaded else None
        smap = stability_map(gear, x, y, nx=nx, ny=ny, curves=curves, variant=variant, **fixed, **overrides)
        bnd = None  # a ShimmyError of either is a 422 (service.api.errors)
        if loaded is not None and band:
            bnd = boundary_band(gear, loaded.result, x, y, nx=min(nx, BAND_MAX_NODES), ny=min(ny, BAND_MAX_NODES),
                                n_samples=n_samples, estimate=smap, **fixed)  # the same grid: smap reused
        doc = smap.to_dict()
        doc.update({"calibration_id": loaded.id if loaded else None,
                    "calibration": str(loaded.id) if loaded else "nominal", "gear_version": version,
                    "extrapolated": extrapolated,
                    "coefficients": ({k: float(v) for k, v in loaded.result.values().items()} if loaded else "nominal"),
                    "band": bnd.to_dict() if bnd is not None else None})
        # the JSON is rendered at once whatever the format (the document itself is not kept: the entry travels
        # back from the budgeted worker and into the cache as the map, the band and the rendered bytes)
        entry = {"smap": smap, "band": bnd,
                 "rendered": {"json": json.dumps(doc, separators=(",", ":"), allow_nan=False).encode()}}
    rendered = entry["rendered"]
    if fmt not in rendered:  # a picture (the JSON is always there)
        cal_text = f"calibration {loaded.id}" if loaded else "nominal coefficients"
        smap = entry["smap"]
        title = (f"{smap.gear} v{version} ({smap.variant} variant, {cal_text}): stability of straight rolling"
                 + (" -- EXTRAPOLATED outside the gear's envelope" if extrapolated else ""))
        fig = plot_map_with_band(smap, entry["band"], title=title)
        rendered[fmt] = figure_bytes(fig, fmt)
    return entry


MEDIA = {"json": "application/json", "png": "image/png", "svg": "image/svg+xml"}


@router.get("/stability-map", summary="Stability map with Hopf curves and the critical boundary's uncertainty band",
            response_class=Response,
            responses={200: {"content": {"application/json": {}, "image/png": {}, "image/svg+xml": {},
                                         "text/csv": {}, "application/vnd.apache.parquet": {}},
                             "description": "The map as JSON (grid, classes, curves, band), PNG or SVG"},
                       **error_responses(401, 403, 404, 422, 429)})
async def get_stability_map(request: Request, query: Annotated[MapQuery, Query()],
                            _principal: Principal = Depends(require_role("reader")),
                            engine: Engine = Depends(get_engine)) -> Response:
    """The map (classes 0 stable, 1 torsional shimmy, 2 lateral shimmy, 3 both; least damping ratio; Hopf curves
    and double-Hopf points) and, with a calibration, the band of its boundaries along x over parameter samples.

    422 for a malformed axis, the same parameter on both axes, a fixed condition that is also an axis,
    ``nx * ny`` above ``max_map_points``, more than ``max_speed_samples`` nodes along a speed axis, or axes or
    conditions outside the gear's envelope (``outside_envelope``, unless ``extrapolate=true``); 404 for an
    unknown gear or a calibration that does not exist; 503 (``Retry-After``) over the time budget."""
    q = query
    settings = request.app.state.settings
    if q.nx * q.ny > settings.max_map_points:
        raise ApiError(422, "map_too_large", f"nx * ny = {q.nx * q.ny} grid nodes: at most {settings.max_map_points} "
                       "(setting max_map_points)", field="nx")
    store = calibration_store(request)
    gear, version, loaded = await run_in_threadpool(_source, engine, store, q.gear, q.calibration)
    ax, ay = q.axes(gear)
    for axis, (name, _lo, _hi), n in (("x", ax, q.nx), ("y", ay, q.ny)):
        if name == "speed" and n > settings.max_speed_samples:
            raise ApiError(422, "too_many_speed_samples", f"n{axis} = {n} nodes along the speed axis: at most "
                           f"{settings.max_speed_samples} (setting max_speed_samples)", field=f"n{axis}")
    fixed = q.fixed(gear)
    extrapolated = check_map_envelope(gear, ax, ay, fixed, q.extrapolate)  # before any computation
    ident = loaded.id if loaded else ("nominal", gear.sha256)
    key = (ident, q.gear, ax, ay, q.nx, q.ny, tuple(sorted(fixed.items())), q.curves, q.band,
           settings.map_band_samples, extrapolated)
    entry = store.maps.get(key)
    fmt = q.format if q.format in MEDIA else "json"  # a table is made from the JSON document
    if entry is None or fmt not in entry["rendered"]:
        entry = await bounded(request, _build, gear, loaded, version, ax, ay, q.nx, q.ny, fixed, q.curves, q.band,
                              settings.map_band_samples, extrapolated, fmt, entry, budget_s=settings.
                              compute_time_budget_s, what=f"the {q.nx} x {q.ny} stability map")
        store.maps.put(key, entry)
    if fmt != q.format:
        from service import tables_export as tx

        doc = json.loads(entry["rendered"]["json"])   # the entry keeps the rendered JSON, not the document
        return tx.table_response(tx.map_columns(doc), tx.map_rows(doc), q.format, f"stability-map-{q.gear}")
    return Response(entry["rendered"][fmt], media_type=MEDIA[fmt])

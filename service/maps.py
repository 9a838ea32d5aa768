"""Stability maps: the use case behind ``GET /stability-map`` -- the classified grid of two parameters with its Hopf
curves and, under a calibration, the uncertainty band of its boundaries, as JSON, PNG or SVG bytes.

Axes are ``(name, lo, hi)`` as :func:`calibration.parameters.parse_axis` reads ``NAME:LO:HI`` [SI units];
conditions that are not axes come from ``speed`` / ``strut_outer_length`` / ``load`` / ``pressure`` or the
gear's defaults; the default y axis is L1 over the gear's envelope (:func:`map_axes`). Coefficients: a
calibration's fitted values enter as in :func:`calibration.bench.bench_parameters`
(:func:`calibration.map_band.map_overrides`) under its model variant, with the band of
:func:`calibration.map_band.boundary_band`; nominal coefficients have no band.

Before anything is computed: the grid against ``max_map_points`` and ``max_speed_samples``, the axes' ranges and
the fixed conditions against the gear's envelope and the physical domain (:func:`check_map`, through
:func:`service.conditions.check_condition`). The computation runs under ``compute_time_budget_s``
(:mod:`service.compute_limit`); maps are cached per app, each picture rendered once.
"""

from __future__ import annotations

import json
import threading
from dataclasses import dataclass
from typing import Any

from calibration.errors import GearFileError
from calibration.gear import CONDITION_ENVELOPE, CONDITION_KEY, SCHEMA, Gear, Violation, envelope
from calibration.map_band import boundary_band, map_overrides
from calibration.maps import stability_map as grid_map
from calibration.parameters import parse_axis
from service.compute_limit import run_bounded
from service.conditions import USER_FIELD, check_condition
from service.errors import ServiceError
from service.plots.calibration import figure_bytes, plot_map_with_band
from service.prediction_cache import CalibrationStore, LoadedCalibration
from service.predictions import resolve_source

#: Largest grid of the band computation per axis [-] (the band is n_samples maps).
BAND_MAX_NODES = 81
Axis = tuple[str, float, float]
#: The renderings a map entry holds.
RENDERINGS = ("json", "png", "svg")


@dataclass(frozen=True)
class MapRequest:
    """A stability map to draw [SI units]: the gear, the axes ``NAME:LO:HI`` (``y`` None: L1 over the envelope),
    nodes per axis, the calibration (``latest``, an id, ``nominal``, or None: the latest succeeded one,
    else nominal), whether to compute outside the envelope, the fixed conditions that are not axes (None: the
    gear's), and whether to compute the Hopf curves and the band."""

    gear: str
    x: str = "speed:5:20"
    y: str | None = None
    nx: int = 61
    ny: int = 61
    calibration: str | None = None
    extrapolate: bool = False
    speed: float | None = None
    strut_outer_length: float | None = None
    load: float | None = None
    pressure: float | None = None
    curves: bool = True
    band: bool = True


def map_axes(gear: Gear, x: str, y: str | None) -> tuple[Axis, Axis]:
    """The parsed axes (canonical name, lo, hi); the default y is L1 over ``gear``'s envelope.

    Raises
    ------
    ServiceError
        ``invalid_request`` (field ``y``) when x is L1 and y is not given.
    """
    if y is not None:
        return parse_axis(x), parse_axis(y)
    ax = parse_axis(x)
    rng = envelope(gear)["strut_outer_length"]
    if ax[0] == "strut_outer_length":
        raise ServiceError("x is strut_outer_length: give y too (its default is strut_outer_length)", field="y")
    return ax, ("strut_outer_length", rng.lo, rng.hi)


def fixed_conditions(req: MapRequest, axes: tuple[Axis, Axis]) -> dict[str, float]:
    """The fixed conditions that are given.

    Raises
    ------
    ServiceError
        ``invalid_request`` for one that is also an axis (named as sent).
    """
    names = {a[0] for a in axes}
    out = {}
    for name in ("speed", "strut_outer_length", "load", "pressure"):
        value = getattr(req, name)
        if value is not None and name in names:
            raise ServiceError(f"{name} is an axis of the map; do not also fix it", field=name)
        if value is not None:
            out[name] = float(value)
    return out


def condition_ranges(x: Axis, y: Axis, fixed: dict[str, float]) -> tuple[dict[str, Any], dict[str, str]]:
    """The map's condition quantities as ranges for :func:`calibration.gear.check_condition`, and which request
    field each comes from (``x``, ``y`` or the fixed condition's name)."""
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


def check_map(gear: Gear, x: Axis, y: Axis, fixed: dict[str, float], extrapolate: bool) -> bool:
    """True when the map leaves the envelope and ``extrapolate`` allows it.

    Raises
    ------
    ServiceError
        ``invalid_request`` (field ``x``/``y``) for a gear-file axis beyond its schema bounds;
        ``outside_envelope`` (without ``extrapolate``) or ``outside_model_domain`` naming the axis or the fixed
        field (:func:`service.conditions.check_condition`).
    """
    for axis, (name, lo, hi) in (("x", x), ("y", y)):
        if name in SCHEMA and name not in CONDITION_KEY.values():  # a gear-file key: within its schema bounds
            try:
                gear.with_overrides(**{name: lo}).with_overrides(**{name: hi})
            except GearFileError as exc:
                raise ServiceError(f"axis {axis}: {exc}", field=axis) from None
    cond, origin = condition_ranges(x, y, fixed)

    def locate(v: Violation) -> tuple[str, str]:
        field = origin.get(v.field, USER_FIELD.get(v.field, v.field))
        return field, (f"axis {field}: " if field in ("x", "y") else "")

    return check_condition(gear, cond, extrapolate=extrapolate, locate=locate)


def build_map(gear: Gear, loaded: LoadedCalibration | None, version: int, x: Axis, y: Axis, nx: int, ny: int,
              fixed: dict[str, float], curves: bool, band: bool, n_samples: int, extrapolated: bool,
              fmt: str, entry: dict[str, Any] | None) -> dict[str, Any]:
    """The map entry (the map, its band, the rendered JSON and pictures) with ``fmt`` rendered: a pure
    computation, run in the worker process. A :class:`calibration.errors.ShimmyError` of the science layer
    passes."""
    if entry is None:
        overrides = map_overrides(loaded.result.values(), x, y) if loaded else {}
        variant = loaded.result.variant if loaded else None
        smap = grid_map(gear, x, y, nx=nx, ny=ny, curves=curves, variant=variant, **fixed, **overrides)
        bnd = None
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
        # back from the worker and into the cache as the map, the band and the rendered bytes)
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


def stability_map(store: CalibrationStore, req: MapRequest, fmt: str = "json",
                  cancel: threading.Event | None = None) -> bytes:
    """The map of ``req`` rendered as ``fmt`` (``json``, ``png`` or ``svg``) (blocking): checked, then computed
    under the time limit, or taken from the cache.

    Raises
    ------
    ServiceError
        ``map_too_large`` (``nx * ny`` above ``max_map_points``), ``too_many_speed_samples`` (a speed axis above
        ``max_speed_samples`` nodes), and those of :func:`map_axes`, :func:`fixed_conditions` and
        :func:`check_map`.
    NotFoundError
        An unknown gear or calibration (:func:`service.predictions.resolve_source`).
    BusyError
        ``over_budget``: the computation did not end within ``compute_time_budget_s``.
    """
    settings = store.settings
    if req.nx * req.ny > settings.max_map_points:
        raise ServiceError(f"nx * ny = {req.nx * req.ny} grid nodes: at most {settings.max_map_points} (setting "
                           "max_map_points)", code="map_too_large", field="nx")
    src = resolve_source(store, req.gear, req.calibration, remembered=False)
    gear, loaded = src.gear, src.loaded
    ax, ay = map_axes(gear, req.x, req.y)
    for axis, (name, _lo, _hi), n in (("x", ax, req.nx), ("y", ay, req.ny)):
        if name == "speed" and n > settings.max_speed_samples:
            raise ServiceError(f"n{axis} = {n} nodes along the speed axis: at most {settings.max_speed_samples} "
                               "(setting max_speed_samples)", code="too_many_speed_samples", field=f"n{axis}")
    fixed = fixed_conditions(req, (ax, ay))
    extrapolated = check_map(gear, ax, ay, fixed, req.extrapolate)  # before any computation
    key = (src.ident, req.gear, ax, ay, req.nx, req.ny, tuple(sorted(fixed.items())), req.curves, req.band,
           settings.map_band_samples, extrapolated)
    entry = store.maps.get(key)
    if entry is None or fmt not in entry["rendered"]:
        entry = run_bounded(build_map, gear, loaded, src.gear_version, ax, ay, req.nx, req.ny, fixed, req.curves,
                            req.band, settings.map_band_samples, extrapolated, fmt, entry,
                            budget_s=settings.compute_time_budget_s, what=f"the {req.nx} x {req.ny} stability map",
                            cancel=cancel)
        store.maps.put(key, entry)
    return entry["rendered"][fmt]

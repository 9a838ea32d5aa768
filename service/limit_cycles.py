"""Limit cycles past the shimmy boundary: the use case behind ``GET /limit-cycles`` -- every branch of periodic orbits
born at a Hopf point in a speed range (:func:`calibration.cycles.limit_cycles`), as JSON or a PNG bifurcation
diagram.

Coefficients as for the stability map (:mod:`service.maps`): a calibration's fitted values enter as in
:func:`calibration.bench.calibrated_overrides`, under its model variant, and give each branch the standard deviation
of its Hopf and fold speeds (:func:`calibration.cycles.diagram_band`) and every orbit the standard deviations of its
amplitudes and period (:func:`calibration.cycles.branch_band`, the linearisation of
:func:`calibration.cycles.amplitude_band`), shaded in the PNG; nominal coefficients have no band. Before anything is
computed, the strut length, load, pressure and the speed range are checked against the gear's envelope and the
physical domain (:func:`service.conditions.check_condition`). The whole diagram runs under ``compute_time_budget_s``
(:mod:`service.compute_limit`): each branch stops by itself at :data:`BUDGET_SHARE` of it, so that the answer
carries what was computed, and the band stops at :data:`BAND_SHARE` of it: of the time left to that point the Hopf
and fold speeds' band (:func:`calibration.cycles.diagram_band`) may use :data:`SPEEDS_BAND_SHARE` and the orbits'
band the rest, each shared among the branches; what is not reached has no band, and the branch's ``band`` entry says
"the band's share of the budget (... s) ran out". Answers are cached per calibration and request.
"""

from __future__ import annotations

import json
import threading
import time
from dataclasses import dataclass, replace
from typing import Any

from calibration.bench import calibrated_overrides
from calibration.cycles import NoHopfPointError, SingularJacobianError, branch_band, diagram_band, limit_cycles
from calibration.gear import Gear, Violation
from service.common import jsonable
from service.compute_limit import run_bounded
from service.conditions import USER_FIELD, check_condition
from service.errors import ServiceError
from service.plots.calibration import figure_bytes
from service.plots.cycles import plot_limit_cycles
from service.prediction_cache import CalibrationStore, LoadedCalibration
from service.predictions import resolve_source

#: Largest number of orbits per branch a request may ask for [-].
MAX_POINTS = 400
#: Share of the compute budget the branches may use before they stop by themselves [-].
BUDGET_SHARE = 0.8
#: Share of the compute budget by which the band must be done; later orbits get none [-].
BAND_SHARE = 0.9
#: Share of the band's time (to :data:`BAND_SHARE` of the budget) the Hopf and fold speeds' band may use [-].
SPEEDS_BAND_SHARE = 0.5
#: What the answer says about the uncertainty band.
BAND_NOTE = ("the orbits are computed at the coefficients' point values; with a calibration, each orbit's "
             "`amplitude_std`, `period_std` and `frequency_std` give the standard deviations of its amplitudes, "
             "period and frequency and `band` those of each branch's Hopf and fold speeds, from the calibration's "
             "covariance (linearised); within 2 `hopf_std` of a Hopf point or 2 `fold_std` of a fold, or where the "
             "standard deviation depends on the difference step, the linearised band does not hold: those orbits' "
             "stds are null and their `amplitude_note` says why")
#: The answer's ``band_note`` without a band: why.
NO_BAND = {"nominal": "nominal coefficients: no covariance, no band",
           "off": "band=false: no band asked for"}


@dataclass(frozen=True)
class CycleRequest:
    """The limit-cycle branches to compute [SI units]: the gear, the speed range [m/s], the fixed conditions
    (None: the gear's), the vibrometer spot z_m [m] (None: the gear's ``[bench]`` z_m), the orbits per branch, the
    calibration (as :class:`service.maps.MapRequest`), the amplitude drawn (``theta``, ``phi`` or
    ``velocity``), the band, extrapolation and the format (``json`` or ``png``)."""

    gear: str
    speed_min: float = 2.0
    speed_max: float = 120.0
    strut_outer_length: float | None = None
    load: float | None = None
    pressure: float | None = None
    z_m: float | None = None
    points: int = 100
    calibration: str | None = None
    output: str = "theta"
    band: bool = True
    extrapolate: bool = False
    format: str = "json"


def cycle_conditions(gear: Gear, req: CycleRequest) -> dict[str, float]:
    """The fixed conditions, as :func:`calibration.model.model_parameters` keywords (L1 always: the gear's when
    not given) [SI units]."""
    out: dict[str, float] = {"strut_outer_length": float(req.strut_outer_length or gear.params["L1"])}
    if req.load is not None:
        out["load"] = float(req.load)
    if req.pressure is not None:
        out.update(p_L=float(req.pressure), p_R=float(req.pressure))
    return out


def check_cycles(gear: Gear, req: CycleRequest, fixed: dict[str, float]) -> bool:
    """True when the request leaves the envelope and ``extrapolate`` allows it; else the errors of
    :func:`service.conditions.check_condition`, a speed named as the end of the range at fault (``speed_min``
    or ``speed_max``)."""

    def locate(v: Violation) -> tuple[str, str]:
        if v.field == "speed":
            return ("speed_min" if v.value == req.speed_min else "speed_max"), ""
        return USER_FIELD.get(v.field, v.field), ""

    cond: dict[str, Any] = {"speed": [req.speed_min, req.speed_max], **fixed}
    return check_condition(gear, cond, extrapolate=req.extrapolate, locate=locate)


def build_cycles(gear: Gear, loaded: LoadedCalibration | None, version: int, req: CycleRequest,
                 fixed: dict[str, float], extrapolated: bool, budget_s: float, entry: dict[str, Any] | None
                 ) -> dict[str, Any]:
    """The diagram's JSON document and the requested rendering (a pure computation, in the worker process).

    Raises
    ------
    ServiceError
        ``no_hopf_point`` when the range holds no Hopf point, ``singular_jacobian`` when no branch of the range
        can start (field ``speed_min``); a branch that cannot start while another does is an empty branch of the
        answer (stop reason ``singular_jacobian``).
    """
    if entry is None:
        t0 = time.perf_counter()
        overrides = calibrated_overrides(loaded.result.values()) if loaded else {}
        variant = loaded.result.variant if loaded else None
        seconds = BUDGET_SHARE * budget_s if budget_s > 0 else None
        banded = loaded is not None and req.band
        try:
            diagram = limit_cycles(gear, (req.speed_min, req.speed_max), variant=variant, z_m=req.z_m,
                                   max_points=req.points, max_seconds=seconds, keep_orbits=banded, **fixed,
                                   **overrides)
        except NoHopfPointError as exc:
            raise ServiceError(str(exc), code="no_hopf_point", field="speed_min") from None
        except SingularJacobianError as exc:
            raise ServiceError(str(exc), code="singular_jacobian", field="speed_min") from None
        band = orbit_bands = None
        if banded:
            def left() -> float | None:   # the band's time left [s], None: no budget
                return None if budget_s <= 0 else max(BAND_SHARE * budget_s - (time.perf_counter() - t0), 0.0)

            share = left()
            band = diagram_band(gear, loaded.result, diagram, z_m=req.z_m, max_points=req.points,
                                max_seconds=None if share is None else SPEEDS_BAND_SHARE * share, **fixed)
            orbit_bands = branch_band(gear, loaded.result, diagram, max_seconds=left(), **fixed)
            for entry_band, ob in zip(band, orbit_bands, strict=True):
                entry_band["amplitude_note"] = ob["note"]
            # the orbits' node values served their purpose: not cached, not sent back from the worker
            diagram = replace(diagram, branches=[replace(b, _orbits=[]) for b in diagram.branches])
        doc = jsonable(diagram.to_dict())
        _add_orbit_bands(doc, orbit_bands)
        doc["band_note"] = None if banded else NO_BAND["nominal" if loaded is None else "off"]
        doc.update({"calibration_id": loaded.id if loaded else None,
                    "calibration": str(loaded.id) if loaded else "nominal", "gear_version": version,
                    "variant": variant or gear.variant, "extrapolated": extrapolated,
                    "coefficients": ({k: float(v) for k, v in loaded.result.values().items()} if loaded
                                     else "nominal"), "band": band, "note": BAND_NOTE})
        entry = {"diagram": diagram, "doc": doc, "orbit_bands": orbit_bands, "rendered": {}}
    key = _rendering(req)
    if key not in entry["rendered"]:
        if req.format == "json":
            entry["rendered"][key] = json.dumps(entry["doc"], separators=(",", ":"), allow_nan=False).encode()
        else:
            cal_text = f"calibration {loaded.id}" if loaded else "nominal coefficients"
            title = (f"{gear.name} v{version} ({cal_text}): limit cycles, L1 = {fixed['strut_outer_length']:g} m"
                     + (" -- EXTRAPOLATED outside the gear's envelope" if extrapolated else ""))
            fig = plot_limit_cycles(entry["diagram"], req.output, title=title, band=entry["orbit_bands"])
            entry["rendered"][key] = figure_bytes(fig, "png")
    return entry


def _add_orbit_bands(doc: dict[str, Any], bands: list[dict[str, Any]] | None) -> None:
    """Every orbit of ``doc`` with its ``amplitude_std`` (per output), ``period_std``, ``frequency_std`` and
    ``amplitude_note`` from ``bands`` (:func:`calibration.cycles.branch_band`), or None each without a band."""
    for k, b in enumerate(doc["branches"]):
        for j, pt in enumerate(b["points"]):
            q = bands[k]["points"][j] if bands is not None else None
            pt.update(q if q is not None else {"amplitude_std": None, "period_std": None, "frequency_std": None,
                                               "amplitude_note": None})


def _rendering(req: CycleRequest) -> str:
    return "json" if req.format == "json" else f"png:{req.output}"


def limit_cycle_diagram(store: CalibrationStore, req: CycleRequest, cancel: threading.Event | None = None) -> bytes:
    """The branches of ``req`` as JSON or PNG bytes (blocking): checked, then computed under the time limit, or
    taken from the cache.

    Raises
    ------
    NotFoundError, ServiceError
        Of :func:`service.predictions.resolve_source`, :func:`check_cycles` and :func:`build_cycles`.
    BusyError
        ``over_budget``: the computation did not end within ``compute_time_budget_s``.
    """
    src = resolve_source(store, req.gear, req.calibration, remembered=False)
    gear, loaded = src.gear, src.loaded
    fixed = cycle_conditions(gear, req)
    extrapolated = check_cycles(gear, req, fixed)   # before any computation
    key = ("limit-cycles", src.ident, req.gear, req.speed_min, req.speed_max, tuple(sorted(fixed.items())), req.z_m,
           req.points, req.band, extrapolated)
    entry = store.maps.get(key)
    if entry is None or _rendering(req) not in entry["rendered"]:
        budget = store.settings.compute_time_budget_s
        entry = run_bounded(build_cycles, gear, loaded, src.gear_version, req, fixed, extrapolated, budget, entry,
                            budget_s=budget, what="the limit-cycle branches", cancel=cancel)
        store.maps.put(key, entry)
    return entry["rendered"][_rendering(req)]

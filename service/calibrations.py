"""Calibrations in the database: the request (:class:`CalibrationRequest`, the one model of what to fit), run
one on stored runs, persist it whole. Reading them back (one, the latest, a page, the detail, the picture of a
fit) is :mod:`service.calibration_queries`; its lookups are re-exported here.

The physics is :mod:`calibration.fit` / :mod:`calibration.predict`; this module only gathers the stored
runs and features, and writes one immutable ``calibrations`` row (with its ``calibration_runs``) in one
transaction after the fit has ended. Nothing is written while the fit runs, so a process that dies
mid-fit leaves no trace.
"""

from __future__ import annotations

import functools
import hashlib
import json
import time
from collections.abc import Callable, Sequence
from datetime import UTC, datetime
from typing import Annotated, Any, Literal

import numpy as np
from pydantic import (
    AfterValidator,
    BaseModel,
    BeforeValidator,
    ConfigDict,
    Field,
    SerializerFunctionWrapHandler,
    WithJsonSchema,
    model_serializer,
)
from pydantic_core import PydanticCustomError
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, selectinload

from calibration.bench import BenchRuns, Channel
from calibration.errors import ShimmyError
from calibration.features import ALGORITHM_VERSION, FEATURE_SLOTS
from calibration.fit import (
    DEFAULT_VARY,
    CalibrationError,
    CalibrationResult,
    MeasuredChannels,
    calibrate,
    default_vary,
    select_features,
)
from calibration.gear import SCHEMA, SWITCHES, Gear
from service import tables
from service.calibration_queries import get_calibration, latest_calibration, summary
from service.calibration_queries import result_of_row as result_of_row  # re-exported: the lookups' old home
from service.common import MAX_ID, code_version
from service.db import session_scope
from service.errors import ServiceError
from service.ingest.queries import current_features


def gear_of_row(row: tables.Gear) -> Gear:
    """The :class:`~calibration.gear.Gear` stored in a gears row (its exact file text; :func:`service.gears.load`)."""
    from service.gears import load

    return load(row)


#: Names a calibration may vary besides the gear-file keys and switches (``c_theta`` = C_theta + C_sh).
EXTRA_VARY = ("c_theta", "q")


def _check_vary(names: list[str]) -> list[str]:
    """The ``vary`` validator: known, fittable, distinct parameter names (at least one)."""
    allowed = (set(SCHEMA) | set(SWITCHES) | set(EXTRA_VARY)) - {"speed", "load", "L1"}
    for name in names:
        if name not in allowed:
            raise PydanticCustomError("vary", "cannot vary '{name}': expected k_lambda, c_theta, C_phi, q or a "
                                      "gear-file key", {"name": name})
    if len(set(names)) != len(names):
        raise PydanticCustomError("vary", "a parameter is named twice")
    return names


def _check_features(names: list[str]) -> list[str]:
    """The ``features`` validator: known groups or feature names (:func:`calibration.fit.select_features`)."""
    try:
        select_features(names)
    except CalibrationError as exc:
        raise PydanticCustomError("features", str(exc)) from None
    return names


def _runs(value: list[int] | None) -> list[int] | None:
    """Run ids sorted, without repeats (at least one); None for all runs."""
    if value is not None and not value:
        raise PydanticCustomError("runs", "give 'all' or at least one run id")
    return None if value is None else sorted(set(value))


RunIds = Annotated[list[Annotated[int, Field(ge=1, le=MAX_ID)]] | None, AfterValidator(_runs),
                   BeforeValidator(lambda v: None if v == "all" else v), WithJsonSchema(
    {"anyOf": [{"const": "all", "type": "string"}, {"type": "array", "minItems": 1,
                                                   "items": {"type": "integer", "minimum": 1, "maximum": MAX_ID}}]})]


class FitSettings(BaseModel):
    """How to fit (the part of a request a recalibration schedule sets; the defaults are written only here)."""

    model_config = ConfigDict(extra="forbid", populate_by_name=True, frozen=True)

    vary: Annotated[list[str], Field(min_length=1, max_length=12), AfterValidator(_check_vary)] | None = Field(
        None, description="parameters to fit: `k_lambda`, `c_theta` (C_θ + C_sh), `C_phi`, `q` or any gear-file "
        "key; default (null) every coefficient the features used identify (`calibration.fit.default_vary`: "
        "k_lambda, c_theta, q from main features, plus C_phi with bending features)")
    features: Annotated[list[str], Field(min_length=1, max_length=12), AfterValidator(_check_features)] | None = Field(
        None, description="features to fit: groups `main`, `bending`, `torsion` or names such as "
        "`bending.frequency`; default (null) every feature the stored channels hold")

    def vary_or_default(self, features: Sequence[str] | None = None) -> list[str]:
        """``vary``, or the default of the features used (:func:`calibration.fit.default_vary`; without them
        the single-channel default k_lambda, c_theta, q)."""
        if self.vary:
            return list(self.vary)
        return list(default_vary(features)) if features else list(DEFAULT_VARY)
    variant: Literal["paper", "printed", "physical"] = Field("paper", description="model variant")
    method: Literal["least_squares", "leastsq"] = Field(
        "least_squares", description="`least_squares` (trust-region reflective) or `leastsq`")
    use_zeta: bool = Field(True, description="include the peak damping feature ζ_d in the fit")


class CalibrationRequest(FitSettings):
    """What to calibrate: the body of ``POST /calibrations``, a job's payload, the CLI's ``calibrate``.

    ``runs`` ``"all"`` (or None) means every stored run of the gear's newest file version; it is held as None
    and run ids sorted, without repeats.
    """

    gear: str = Field(min_length=1, max_length=200, examples=["bench-uav"], description="gear name")
    runs: RunIds = Field("all", validate_default=True, examples=["all", [1, 2, 3, 4]],
                         description="`all` (every stored run of the gear's newest file version) or run ids")
    global_start: bool = Field(False, alias="global", description="differential-evolution start inside the bounds")
    posterior: bool = Field(False, description="also sample the posterior (emcee); slower")
    posterior_steps: int = Field(300, ge=20, le=5000, description="emcee steps per walker [-]")
    seed: int = Field(0, ge=0, le=MAX_ID, description="seed of the global start and the sampler")

    @model_serializer(mode="wrap")
    def _without_default_features(self, handler: SerializerFunctionWrapHandler) -> dict[str, Any]:
        """Dumps omit ``features`` when not given, so stored job payloads keep their earlier shape."""
        out = handler(self)
        if isinstance(out, dict) and out.get("features") is None:
            out.pop("features", None)
        return out

    def options(self) -> dict[str, Any]:
        """The options stored with the calibration (JSON; ``start``/``bounds`` stay in the shape earlier
        calibrations hashed, so that :func:`inputs_hash` of unchanged inputs is unchanged)."""
        out = {"use_zeta": self.use_zeta, "start": {}, "global_start": self.global_start, "bounds": {},
               "posterior_steps": self.posterior_steps if self.posterior else None}
        if self.features:
            out["features"] = list(self.features)
        return out


class RunSelectionError(ServiceError, CalibrationError):
    """The runs of a request cannot be selected (``field`` names the request field, ``code`` the error): a refused
    request, and a :class:`~calibration.fit.CalibrationError` as it always was."""

    def __init__(self, message: str, field: str = "runs", code: str = "invalid_request") -> None:
        super().__init__(message, code=code, field=field)


def select_runs(session: Session, req: CalibrationRequest, *, enough: bool = False
                ) -> tuple[tables.Gear, list[tables.Run]]:
    """The gear row and the stored runs ``req`` names (all runs of the gear's newest file version for None).

    With ``enough``, also at least ``len(vary) + 1`` runs (vary as given, else k_lambda, c_theta, q; the API
    checks it before making a job; a fit checks it on the usable runs).
    Raises :class:`RunSelectionError` naming the request field.
    """
    q = select(tables.Run).options(selectinload(tables.Run.features), selectinload(tables.Run.gear),
                                   selectinload(tables.Run.channels))
    if req.runs is not None:
        runs = list(session.scalars(q.where(tables.Run.id.in_(req.runs)).order_by(tables.Run.id)))
        missing = sorted(set(req.runs) - {r.id for r in runs})
        if missing:
            raise RunSelectionError(f"runs not found: {', '.join(map(str, missing))}")
        wrong = [r.id for r in runs if r.gear.name != req.gear]
        if wrong:
            raise RunSelectionError(f"runs {wrong} belong to another gear than {req.gear!r}")
        excluded = [r.id for r in runs if r.excluded_at is not None]  # service.exclusions
        if excluded:
            raise RunSelectionError(f"runs {excluded} are excluded from calibrations (include them again first)")
    else:
        runs = list(session.scalars(q.join(tables.Gear).where(tables.Gear.name == req.gear,
                                                              tables.Run.excluded_at.is_(None)).order_by(tables.Run.id)))
        if not runs:
            raise RunSelectionError(f"gear {req.gear!r} has no stored runs (none that is not "
                                    "excluded): upload some first", "gear", "no_runs")
        newest = max(r.gear.version for r in runs)
        runs = [r for r in runs if r.gear.version == newest]
    if len({r.gear_id for r in runs}) > 1:
        raise RunSelectionError("the runs were measured against different versions of the gear file; "
                                "calibrate one version at a time (name its runs)")
    n_vary = len(req.vary or DEFAULT_VARY)
    if enough and len(runs) < n_vary + 1:
        raise RunSelectionError(f"{len(runs)} runs cannot determine {n_vary} parameters: give at least "
                                f"{n_vary + 1} runs or vary fewer")
    return runs[0].gear, runs


def _usable(run: tables.Run) -> tables.Features | None:
    """The run's current features row if any of its lateral or torsion channels has a feature the fit can read
    (main, bending or torsion: :meth:`calibration.fit.MeasuredChannels.readable`), else None. A channel whose
    main peak is ``edge`` still lends its bending features; the row is the primary channel's, whatever its
    state (``calibration_runs.features_id``)."""
    feats = current_features(run)
    if feats is None:
        return None
    _, roles, main, bending = _run_channels(run, feats)
    measured = MeasuredChannels.from_features(roles, main, bending)
    return feats if bool(measured.readable().any()) else None


def inputs_hash(gear_row: tables.Gear, pairs: Sequence[tuple[int, int]], req: CalibrationRequest) -> str:
    """sha256 of everything a calibration's result depends on [hex]."""
    doc = {"gear": gear_row.sha256, "runs": [list(p) for p in pairs],
           "vary": list(req.vary) if req.vary else "default", "variant": req.variant,
           "method": req.method, "posterior": req.posterior, "seed": req.seed, "features": ALGORITHM_VERSION,
           "options": req.options(), "code": code_version()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


#: Errors of the science layer that mean the data cannot be calibrated (a diverging simulation raises
#: FloatingPointError, a singular covariance LinAlgError): recorded as a failed calibration, never retried.
DATA_ERRORS: tuple[type[Exception], ...] = (ShimmyError, ArithmeticError, np.linalg.LinAlgError)


def _skip_reason(session: Session, req: CalibrationRequest, digest: str) -> str | None:
    """Why a recalibration with inputs ``digest`` is pointless: the newest succeeded calibration, or a failed
    one after it, had exactly these inputs (a deterministic fit would give the same result)."""
    last = latest_calibration(session, req.gear, req.variant)
    if last is not None and last.inputs_sha256 == digest:
        return f"no new runs since calibration {last.id}"
    c = tables.Calibration
    failed = session.scalars(select(c).where(
        c.gear_name == req.gear, c.variant == req.variant, c.status == "failed", c.inputs_sha256 == digest,
        c.id > (last.id if last is not None else 0)).order_by(c.id.desc()).limit(1)).first()
    if failed is not None:
        return f"inputs unchanged since calibration {failed.id} failed: {failed.error}"
    return None


def run_calibration(engine: Engine, req: CalibrationRequest,
                    progress: Callable[[int, float], None] | None = None, *, trigger: str = "cli",
                    skip_if_unchanged: bool = False) -> int:
    """Calibrate ``req`` on the stored runs and persist the result; return the calibration id.

    ``trigger`` (who asked: ``cli`` or ``<source>/job/<id>``) is stored with it. With ``skip_if_unchanged``
    (scheduled recalibration), a gear whose newest succeeded calibration -- or a failed one after it -- had
    exactly the same inputs (runs and their features, gear file, varied set, variant, options, code version:
    :func:`inputs_hash`) gets a ``skipped`` row instead of a new fit. A fit that fails on its data
    (:data:`DATA_ERRORS`) is recorded as ``failed`` with the reason. Runs that cannot be selected raise
    :class:`RunSelectionError`; any other exception propagates and nothing is written.
    """
    started = datetime.now(UTC)
    t0 = time.perf_counter()
    with session_scope(engine) as session:
        gear_row, runs = select_runs(session, req)
        gear = gear_of_row(gear_row)
        usable = {r.id: _usable(r) for r in runs}
        used = [(r, usable[r.id]) for r in runs if usable[r.id] is not None]
        excluded = [r.id for r in runs if usable[r.id] is None]
        pairs = [(r.id, f.id) for r, f in used]
        digest = inputs_hash(gear_row, pairs, req)
        store = functools.partial(_store, engine, req, trigger, gear_row, pairs, digest, started=started, t0=t0)
        if skip_if_unchanged and (why := _skip_reason(session, req, digest)) is not None:
            return store("skipped", None, [why], None)
        runs_in, measured = bench_inputs(gear, used)
    notes = ([f"runs {excluded} excluded: none of their lateral or torsion channels has a feature that can be "
              "read (main, bending or torsion; edge peaks, no uncertainties)"] if excluded else [])
    try:
        chosen = select_features(req.features)
        present = measured.present()
        vary = req.vary_or_default([f for f in present if chosen is None or f in chosen])
        if len(used) < len(vary) + 1:
            raise CalibrationError(f"{len(used)} usable runs cannot determine {len(vary)} parameters")
        result = calibrate(gear, runs_in, measured, features=chosen,
                           vary=vary, variant=req.variant, method=req.method, use_zeta=req.use_zeta,
                           global_start=req.global_start, posterior=req.posterior,
                           posterior_steps=req.posterior_steps, seed=req.seed, progress=progress)
    except DATA_ERRORS as exc:
        why = str(exc) if isinstance(exc, ShimmyError) else f"{type(exc).__name__}: {exc}"
        return store("failed", None, notes, why)
    return store("succeeded", result, notes + list(result.warnings), None)


def _fitted_channels(run: tables.Run) -> list[tables.RunChannel]:
    """The run's channels the fit takes: every lateral and torsion channel (the primary always), whatever
    the state of its features (a feature that cannot be read is left out alone, by the fit)."""
    return [c for c in run.channels if c.primary or c.role in ("lateral", "torsion")]


def _run_channels(run: tables.Run, feats: tables.Features
                  ) -> tuple[list[Channel], list[str], list[dict | None], list[dict | None]]:
    """One run's fitted channels (:func:`_fitted_channels`) as :class:`~calibration.bench.Channel` with their
    roles, main features (the primary channel's from the run's ``features`` row) and bending features."""
    chans = _fitted_channels(run)
    if not chans:   # stored before channels: one lateral channel at z_m without bending features
        return [Channel("lateral", float(run.z_m), label=f"{run.id}/1")], ["lateral"], [feats.summary()], [None]
    spec, roles, main, bending = [], [], [], []
    for c in chans:
        spec.append(Channel(c.role, float(c.position), label=f"{run.id}/{c.number}"))
        roles.append(c.role)
        main.append(feats.summary() if c.primary else (c.features or {}).get("main"))
        bending.append((c.features or {}).get("bending") if c.role == "lateral" else None)
    return spec, roles, main, bending


def bench_inputs(gear: Gear, used: Sequence[tuple[tables.Run, tables.Features]]
                 ) -> tuple[BenchRuns, MeasuredChannels]:
    """The fit's inputs from stored runs: :class:`~calibration.bench.BenchRuns` with every lateral and torsion
    channel (lateral z_m phi', torsion r theta'; the primary lateral channel with the run's ``features`` row)
    and :class:`~calibration.fit.MeasuredChannels` from their stored features (main and bending), in the
    order of ``BenchRuns.channel_table()``. Features that cannot be read (an ``edge`` peak, no uncertainty,
    an unavailable bending peak) enter as missing, with their reason: the fit leaves each out alone. A run
    stored before channels (no channel rows) is one lateral channel at z_m without bending features --
    exactly the single-channel calibration.
    """
    records, roles, main, bending, corrs = [], [], [], [], []
    for run, feats in used:
        spec, r, m, b = _run_channels(run, feats)
        corrs.append(run_correlation(run, [c.number for c in _fitted_channels(run)] or [1]))
        roles += r
        main += m
        bending += b
        records.append({"strut_outer_length": run.strut_outer_length, "speed": run.speed, "load": run.load,
                        "p_L": run.p_L, "p_R": run.p_R, "z_m": run.z_m, "id": run.id, "channels": spec})
    return BenchRuns.from_records(gear, records), MeasuredChannels.from_features(roles, main, bending, corrs)


def run_correlation(run: tables.Run, numbers: Sequence[int]) -> np.ndarray:
    """The stored feature correlation of ``run`` (``runs.feature_correlation``) for its channels ``numbers``
    in that order: (6 c, 6 c), slots :data:`calibration.features.FEATURE_SLOTS` per channel, NaN where
    unknown (all NaN for a run stored before migration 0008: its features are weighed as independent)."""
    n = 6 * len(numbers)
    out = np.full((n, n), np.nan)
    stored = run.feature_correlation or {}
    index = {slot: i for i, slot in enumerate(stored.get("slots", []))}
    matrix = stored.get("matrix", [])
    pos = [index.get(f"{num}:{slot}") for num in numbers for slot in FEATURE_SLOTS]
    for a, ia in enumerate(pos):
        for b, ib in enumerate(pos):
            if ia is not None and ib is not None and matrix[ia][ib] is not None:
                out[a, b] = float(matrix[ia][ib])
    return out


def _store(engine: Engine, req: CalibrationRequest, trigger: str, gear_row: tables.Gear,
           pairs: Sequence[tuple[int, int]], digest: str, status: str, result: CalibrationResult | None,
           warnings: list[str], error: str | None, *, started: datetime, t0: float) -> int:
    d = result.to_dict() if result is not None else {}
    row = tables.Calibration(
        gear_id=gear_row.id, gear_name=gear_row.name, gear_sha256=gear_row.sha256, status=status,
        variant=req.variant, varied=list(d.get("parameters") or req.vary_or_default()),
        method=d.get("method", req.method), posterior=req.posterior,
        seed=req.seed, feature_algorithm=ALGORITHM_VERSION, options=req.options(), inputs_sha256=digest,
        parameters={k: {"value": v["value"], "stderr": v["stderr"]} for k, v in d.get("parameters", {}).items()},
        chisqr=d.get("chisqr"), redchi=d.get("redchi"), aic=d.get("aic"), bic=d.get("bic"), nfev=d.get("nfev"),
        result=d, warnings=warnings, error=error, code_version=code_version(),
        wall_time=time.perf_counter() - t0, trigger=trigger, started_at=started)
    row.runs = [tables.CalibrationRun(run_id=r, features_id=f) for r, f in pairs]
    with session_scope(engine, write=True) as session:
        session.add(row)
        session.flush()
        return int(row.id)


def compare_variants(engine: Engine, req: CalibrationRequest, variants: Sequence[str] = ("paper", "physical"),
                     progress: Callable[[str, int, float], None] | None = None) -> list[dict[str, Any]]:
    """Calibrate the same runs under each variant; the fits side by side (chi-square, AIC, BIC), best first.

    Each fit is persisted as its own calibration. ``delta_aic``/``delta_bic`` are relative to the best.
    """
    rows = []
    for v in variants:
        sub = req.model_copy(update={"variant": v})
        cb = (lambda n, c, _v=v: progress(_v, n, c)) if progress else None
        cid = run_calibration(engine, sub, cb)
        with session_scope(engine) as session:
            rows.append(summary(get_calibration(session, cid)))
    ok = [r for r in rows if r["status"] == "succeeded"]
    if ok:
        best_aic = min(r["aic"] for r in ok)
        best_bic = min(r["bic"] for r in ok)
        for r in ok:
            r["delta_aic"] = r["aic"] - best_aic
            r["delta_bic"] = r["bic"] - best_bic
    rows.sort(key=lambda r: (r["status"] != "succeeded", r.get("aic") if r.get("aic") is not None else np.inf))
    return rows

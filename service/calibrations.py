"""Calibrations in the database: run one on stored runs, persist it whole, find the latest, predict from it.

The physics is :mod:`calibration.fit` / :mod:`calibration.predict`; this module only gathers the stored
runs and features, and writes one immutable ``calibrations`` row (with its ``calibration_runs``) in one
transaction after the fit has ended. Nothing is written while the fit runs, so a process that dies
mid-fit leaves no trace.
"""

from __future__ import annotations

import hashlib
import json
import time
import tomllib
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from typing import Any

import numpy as np
from sqlalchemy import Engine, select
from sqlalchemy.orm import Session, selectinload

from calibration.bench import BenchRuns
from calibration.errors import ShimmyError
from calibration.fit import (
    DEFAULT_VARY,
    CalibrationError,
    CalibrationResult,
    MeasuredFeatures,
    ParameterEstimate,
    calibrate,
)
from calibration.gear import Gear, gear_from_dict
from calibration.spectrum import ALGORITHM_VERSION
from service import tables
from service.db import session_scope
from service.ingest.queries import current_features


def code_version() -> str:
    """The installed shimmylab version."""
    try:
        return version("shimmylab")
    except PackageNotFoundError:  # pragma: no cover - source tree without install
        return "0+unknown"


def gear_of_row(row: tables.Gear) -> Gear:
    """The :class:`~calibration.gear.Gear` stored in a gears row (its exact file text)."""
    return gear_from_dict(tomllib.loads(row.content), name=row.name, source=f"db:gear/{row.id}", text=row.content)


@dataclass(frozen=True)
class CalibrationRequest:
    """What to calibrate. ``runs`` None means every stored run of the gear (its newest file version)."""

    gear: str
    runs: Sequence[int] | None = None
    vary: Sequence[str] = DEFAULT_VARY
    variant: str = "paper"
    method: str = "least_squares"
    global_start: bool = False
    posterior: bool = False
    posterior_steps: int = 300
    seed: int = 0
    use_zeta: bool = True
    start: dict[str, float] | None = None
    bounds: dict[str, tuple[float, float]] | None = None
    trigger: str = "cli"

    def options(self) -> dict[str, Any]:
        """The options stored with the calibration (JSON)."""
        return {"use_zeta": self.use_zeta, "start": self.start or {}, "global_start": self.global_start,
                "bounds": {k: list(v) for k, v in (self.bounds or {}).items()},
                "posterior_steps": self.posterior_steps if self.posterior else None}


def _select_runs(session: Session, req: CalibrationRequest) -> tuple[tables.Gear, list[tables.Run]]:
    q = select(tables.Run).options(selectinload(tables.Run.features), selectinload(tables.Run.gear))
    if req.runs is not None:
        ids = sorted(set(int(i) for i in req.runs))
        runs = list(session.scalars(q.where(tables.Run.id.in_(ids)).order_by(tables.Run.id)))
        missing = sorted(set(ids) - {r.id for r in runs})
        if missing:
            raise CalibrationError(f"runs not found: {', '.join(map(str, missing))}")
        wrong = [r.id for r in runs if r.gear.name != req.gear]
        if wrong:
            raise CalibrationError(f"runs {wrong} belong to another gear than {req.gear!r}")
    else:
        runs = list(session.scalars(q.join(tables.Gear).where(tables.Gear.name == req.gear).order_by(tables.Run.id)))
        if not runs:
            raise CalibrationError(f"no stored runs of gear {req.gear!r}: ingest some first")
        newest = max(r.gear_id for r in runs)
        runs = [r for r in runs if r.gear_id == newest]
    gear_ids = {r.gear_id for r in runs}
    if len(gear_ids) > 1:
        raise CalibrationError("the runs were measured against different versions of the gear file; "
                               "calibrate one version at a time (pass --runs)")
    return runs[0].gear, runs


def _usable(run: tables.Run) -> tables.Features | None:
    feats = current_features(run)
    if feats is None or "edge" in (feats.flags or []) or feats.frequency_std is None or feats.amplitude_std is None:
        return None
    return feats


def inputs_hash(gear_row: tables.Gear, pairs: Sequence[tuple[int, int]], req: CalibrationRequest) -> str:
    """sha256 of everything a calibration's result depends on [hex]."""
    doc = {"gear": gear_row.sha256, "runs": [list(p) for p in pairs], "vary": list(req.vary), "variant": req.variant,
           "method": req.method, "posterior": req.posterior, "seed": req.seed, "features": ALGORITHM_VERSION,
           "options": req.options(), "code": code_version()}
    return hashlib.sha256(json.dumps(doc, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def run_calibration(engine: Engine, req: CalibrationRequest,
                    progress: Callable[[int, float], None] | None = None, *,
                    skip_if_unchanged: bool = False) -> int:
    """Calibrate ``req`` on the stored runs and persist the result; return the calibration id.

    With ``skip_if_unchanged`` (scheduled recalibration), a gear whose newest succeeded calibration had
    exactly the same inputs (runs and their features, gear file, varied set, variant, options, code
    version: :func:`inputs_hash`) gets a ``skipped`` row instead of a new fit. A fit that raises a
    :class:`~calibration.errors.ShimmyError` is recorded as ``failed`` with its message; any other
    exception propagates and nothing is written.
    """
    started = datetime.now(UTC)
    t0 = time.perf_counter()
    with session_scope(engine) as session:
        gear_row, runs = _select_runs(session, req)
        gear = gear_of_row(gear_row)
        used = [(r, f) for r in runs if (f := _usable(r)) is not None]
        excluded = [r.id for r in runs if _usable(r) is None]
        pairs = [(r.id, f.id) for r, f in used]
        digest = inputs_hash(gear_row, pairs, req)
        if skip_if_unchanged:
            last = latest_calibration(session, req.gear, req.variant)
            if last is not None and last.inputs_sha256 == digest:
                return _store(engine, req, gear_row.id, gear_row.name, gear_row.sha256, "skipped", pairs, digest,
                              None, [f"no new runs since calibration {last.id}"], None, started,
                              time.perf_counter() - t0)
        records = [{"strut_outer_length": r.strut_outer_length, "speed": r.speed, "load": r.load, "p_L": r.p_L,
                    "p_R": r.p_R, "z_m": r.z_m, "id": r.id} for r, _ in used]
        measured = [f.summary() for _, f in used]
    notes = [f"runs {excluded} excluded: no valid peak (edge) or no uncertainties"] if excluded else []
    try:
        if len(used) < len(req.vary) + 1:
            raise CalibrationError(f"{len(used)} usable runs cannot determine {len(req.vary)} parameters")
        result = calibrate(gear, BenchRuns.from_records(gear, records), MeasuredFeatures.from_features(measured),
                           vary=req.vary, start=req.start, bounds=req.bounds, variant=req.variant, method=req.method,
                           use_zeta=req.use_zeta, global_start=req.global_start, posterior=req.posterior,
                           posterior_steps=req.posterior_steps, seed=req.seed, progress=progress)
    except ShimmyError as exc:
        return _store(engine, req, gear_row.id, gear_row.name, gear_row.sha256, "failed", pairs, digest, None,
                      notes, str(exc), started, time.perf_counter() - t0)
    return _store(engine, req, gear_row.id, gear_row.name, gear_row.sha256, "succeeded", pairs, digest, result,
                  notes + list(result.warnings), None, started, time.perf_counter() - t0)


def _store(engine: Engine, req: CalibrationRequest, gear_id: int, gear_name: str, gear_sha: str, status: str,
           pairs: Sequence[tuple[int, int]], digest: str, result: CalibrationResult | None, warnings: list[str],
           error: str | None, started: datetime, wall: float) -> int:
    d = result.to_dict() if result is not None else {}
    row = tables.Calibration(
        gear_id=gear_id, gear_name=gear_name, gear_sha256=gear_sha, status=status, variant=req.variant,
        varied=list(req.vary), method=d.get("method", req.method), posterior=req.posterior, seed=req.seed,
        feature_algorithm=ALGORITHM_VERSION, options=req.options(), inputs_sha256=digest,
        parameters={k: {"value": v["value"], "stderr": v["stderr"]} for k, v in d.get("parameters", {}).items()},
        chisqr=d.get("chisqr"), redchi=d.get("redchi"), aic=d.get("aic"), bic=d.get("bic"), nfev=d.get("nfev"),
        result=d, warnings=warnings, error=error, code_version=code_version(), wall_time=wall, trigger=req.trigger,
        started_at=started)
    row.runs = [tables.CalibrationRun(run_id=r, features_id=f) for r, f in pairs]
    with session_scope(engine, write=True) as session:
        session.add(row)
        session.flush()
        return int(row.id)


def latest_calibration(session: Session, gear: str, variant: str | None = None) -> tables.Calibration | None:
    """The newest succeeded calibration of ``gear`` (by id) under ``variant``, or None.

    ``variant`` None means the default variant of the gear's newest stored file, so that the fits of
    other readings (e.g. from :func:`compare_variants`) do not silently become "latest".
    """
    c = tables.Calibration
    if variant is None:
        row = session.scalars(select(tables.Gear).where(tables.Gear.name == gear)
                              .order_by(tables.Gear.id.desc()).limit(1)).first()
        variant = gear_of_row(row).variant if row is not None else "paper"
    q = (select(c).where(c.gear_name == gear, c.status == "succeeded", c.variant == variant)
         .order_by(tables.Calibration.id.desc()).limit(1).options(selectinload(tables.Calibration.runs)))
    return session.scalars(q).first()


def get_calibration(session: Session, ident: int | str, gear: str | None = None) -> tables.Calibration:
    """A calibration by id, or ``latest`` (newest succeeded) of ``gear``; LookupError if there is none."""
    if str(ident) == "latest":
        if gear is None:
            raise LookupError("'latest' needs a gear")
        row = latest_calibration(session, gear)
        if row is None:
            raise LookupError(f"gear {gear!r} has no succeeded calibration yet")
        return row
    row = session.get(tables.Calibration, int(ident), options=[selectinload(tables.Calibration.runs)])
    if row is None:
        raise LookupError(f"calibration {ident} not found")
    if gear is not None and row.gear_name != gear:
        raise LookupError(f"calibration {ident} belongs to gear {row.gear_name!r}, not {gear!r}")
    return row


def result_of_row(row: tables.Calibration) -> CalibrationResult:
    """The stored :class:`~calibration.fit.CalibrationResult` of a succeeded calibration."""
    if row.status != "succeeded":
        raise LookupError(f"calibration {row.id} is {row.status}; predictions need a succeeded calibration")
    d = dict(row.result)
    d["parameters"] = {k: ParameterEstimate(**{**v, "stderr": v["stderr"]}) for k, v in d["parameters"].items()}
    for key in ("chisqr", "redchi", "aic", "bic"):
        d[key] = float("nan") if d.get(key) is None else d[key]
    return CalibrationResult(**d)


def summary(row: tables.Calibration) -> dict[str, Any]:
    """JSON description of a calibration row (what ``calibrations`` lists and the API returns)."""
    return {
        "id": row.id, "gear": row.gear_name, "status": row.status, "variant": row.variant, "varied": row.varied,
        "method": row.method, "posterior": row.posterior, "seed": row.seed, "runs": [cr.run_id for cr in row.runs],
        "feature_algorithm": row.feature_algorithm,
        "parameters": row.parameters, "redchi": row.redchi, "chisqr": row.chisqr, "aic": row.aic, "bic": row.bic,
        "nfev": row.nfev, "warnings": row.warnings, "error": row.error, "code_version": row.code_version,
        "wall_time": row.wall_time, "trigger": row.trigger, "created_at": row.created_at.isoformat(),
    }


def compare_variants(engine: Engine, req: CalibrationRequest, variants: Sequence[str] = ("paper", "physical"),
                     progress: Callable[[str, int, float], None] | None = None) -> list[dict[str, Any]]:
    """Calibrate the same runs under each variant; the fits side by side (chi-square, AIC, BIC), best first.

    Each fit is persisted as its own calibration. ``delta_aic``/``delta_bic`` are relative to the best.
    """
    rows = []
    for v in variants:
        sub = CalibrationRequest(**{**req.__dict__, "variant": v})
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

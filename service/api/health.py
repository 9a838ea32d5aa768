"""``GET /health`` (also ``/api/v1/health``): database reachable, migrations at head, job worker seen recently."""

from __future__ import annotations

import time
from datetime import timedelta
from typing import Any, Literal

from fastapi import APIRouter
from fastapi.concurrency import run_in_threadpool
from fastapi.responses import JSONResponse
from pydantic import BaseModel, Field
from sqlalchemy import Engine, func, select, text

from service import migrate
from service.api.deps import EngineDep, SettingsDep
from service.db import is_sqlite
from service.settings import Settings
from service.tables import Worker, utcnow

router = APIRouter(tags=["health"])
#: ``/health`` at the root too (load balancers, docker healthchecks).
root_router = router


class Check(BaseModel):
    """One health check."""

    ok: bool = Field(description="true when this check passed")
    detail: str = Field(description="what was found")


class Health(BaseModel):
    """Health of the service: 200 when every check passed, else 503."""

    status: Literal["ok", "unhealthy"] = Field(description="`ok` when every check passed")
    checks: dict[str, Check] = Field(description="`database`, `migrations`, `worker`")
    jobs: Literal["in-process", "worker"] = Field(
        description="where jobs run: `in-process` on SQLite, `worker` (procrastinate) on PostgreSQL")
    revision: str | None = Field(None, description="the database's migration revision")
    head: str | None = Field(None, description="the newest migration revision of the code")
    elapsed_ms: float = Field(description="time the checks took [ms]")


def check_health(engine: Engine, settings: Settings) -> Health:
    """Run the checks (blocking: call in a threadpool)."""
    t0 = time.perf_counter()
    checks: dict[str, Check] = {}
    in_process = is_sqlite(engine)
    rev: str | None = None
    target: str | None = None
    try:
        with engine.connect() as conn:
            conn.execute(text("SELECT 1"))
        checks["database"] = Check(ok=True, detail=f"{engine.dialect.name} reachable")
    except Exception as exc:  # noqa: BLE001 - any failure means unreachable
        checks["database"] = Check(ok=False, detail=f"{engine.dialect.name} unreachable: {type(exc).__name__}")
    if checks["database"].ok:
        try:
            rev, target = migrate.current(engine=engine), migrate.head()
            ok = rev == target
            behind = f"database at {rev or 'none'}, code needs {target}: run `shimmylab db upgrade`"
            checks["migrations"] = Check(ok=ok, detail=f"at head {target}" if ok else behind)
        except Exception as exc:  # noqa: BLE001
            checks["migrations"] = Check(ok=False, detail=f"cannot read the revision: {type(exc).__name__}")
    else:
        checks["migrations"] = Check(ok=False, detail="database unreachable")
    if in_process:
        checks["worker"] = Check(ok=True, detail="SQLite: jobs run in-process")
    elif not checks["migrations"].ok:
        checks["worker"] = Check(ok=False, detail="schema not at head")
    else:
        try:
            cutoff = utcnow() - timedelta(seconds=settings.worker_seen_within_s)
            with engine.connect() as conn:
                n = conn.execute(select(func.count()).select_from(Worker).where(Worker.seen_at >= cutoff)).scalar_one()
                last = conn.execute(select(func.max(Worker.seen_at))).scalar_one()
            checks["worker"] = Check(
                ok=n > 0, detail=(f"{n} worker(s) seen within {settings.worker_seen_within_s:g} s" if n else
                                  f"no worker seen within {settings.worker_seen_within_s:g} s (last: "
                                  f"{last.isoformat() if last else 'never'}); start `shimmylab worker`"))
        except Exception as exc:  # noqa: BLE001
            checks["worker"] = Check(ok=False, detail=f"cannot read the workers table: {type(exc).__name__}")
    healthy = all(c.ok for c in checks.values())
    return Health(status="ok" if healthy else "unhealthy", checks=checks, jobs="in-process" if in_process else "worker",
                  revision=rev, head=target, elapsed_ms=1e3 * (time.perf_counter() - t0))


@router.get("/health", response_model=Health, responses={503: {"model": Health, "description": "A check failed"}},
            summary="Service health")
async def health(engine: EngineDep, settings: SettingsDep) -> Any:
    """Database reachable, migrations at head, job worker seen recently (PostgreSQL) — 200 when all pass, else 503."""
    result = await run_in_threadpool(check_health, engine, settings)
    return JSONResponse(result.model_dump(), status_code=200 if result.status == "ok" else 503)

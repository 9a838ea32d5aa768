"""First start of the service (``shimmylab serve``): migrations, the bundled bench runs, a first calibration,
a first admin key -- each done only when it is missing, so a second start does nothing new.

- :func:`migrate_database`: the Alembic migrations up to head (always; a database at head is untouched).
- :func:`bootstrap_data`: on a database without runs, the bundled (synthetic) bench runs of ``data/bench``
  are ingested; when their gear has no calibration yet, a first calibration is made as a job
  (source ``bootstrap``), in the foreground, with its progress on stderr. An interrupted bootstrap
  calibration is resumed at the next start.
- :func:`ensure_admin_key`: an admin API key when no active one exists (its plain text is shown once).
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any, TextIO

from sqlalchemy import Engine, func, select

from service import migrate, tables
from service.auth import CreatedKey, create_key, list_keys
from service.db import session_scope
from service.jobs.execute import default_worker_name, run_calibration_job
from service.jobs.requests import ACTIVE, create_job, get_job
from service.settings import Settings, get_settings

#: The bundled bench dataset (synthetic; see its README): ``data/bench`` of the project, installed as package
#: data of the resource package ``shimmylab_data``.
BENCH_DIR = Path(str(resources.files("shimmylab_data") / "bench")).resolve()


@dataclass
class BootstrapReport:
    """What :func:`bootstrap_data` did.

    Attributes
    ----------
    ingested : int
        Runs ingested now [-] (0 when the database had runs).
    runs : int
        Runs in the database afterwards [-].
    gear : str | None
        Gear of the bundled runs.
    job_id, calibration_id : int | None
        The bootstrap calibration job and its calibration (None when none was needed).
    status : str | None
        That job's status.
    messages : list[str]
        One line per decision.
    """

    ingested: int = 0
    runs: int = 0
    gear: str | None = None
    job_id: int | None = None
    calibration_id: int | None = None
    status: str | None = None
    messages: list[str] = field(default_factory=list)


def migrate_database(engine: Engine) -> tuple[str | None, str]:
    """Apply the migrations; return (revision before, revision after)."""
    before = migrate.current(engine=engine)
    if before != migrate.head():
        migrate.upgrade(engine=engine)
    return before, str(migrate.current(engine=engine))


class _Printer:
    """Calibration progress on one stderr line (a new line every 2 s when stderr is not a terminal)."""

    def __init__(self, out: TextIO, prefix: str) -> None:
        self.out = out
        self.prefix = prefix
        self.tty = out.isatty()
        self.last = 0.0

    def __call__(self, n: int, chi2: float) -> None:
        now = time.monotonic()
        if now - self.last < (0.2 if self.tty else 2.0):
            return
        self.last = now
        msg = f"{self.prefix}{n} forward-model evaluations, chi-square {chi2:.4g}"
        self.out.write(f"\r{msg}   " if self.tty else msg + "\n")
        self.out.flush()

    def done(self) -> None:
        if self.tty:
            self.out.write("\n")
            self.out.flush()


def _manifest_gear(directory: Path) -> str:
    from service.ingest import read_manifest

    return str(read_manifest(directory)["gear"])


def bootstrap_data(engine: Engine, settings: Settings | None = None, *, bench_dir: Path = BENCH_DIR,
                   out: TextIO | None = None) -> BootstrapReport:
    """Ingest the bundled runs into an empty database and make a first calibration (module docstring)."""
    from service.gears import register_bundled
    from service.ingest import ingest_manifest

    settings = settings or get_settings()
    out = out or sys.stderr
    report = BootstrapReport()
    say = report.messages.append

    def log(msg: str) -> None:
        say(msg)
        out.write(f"[bootstrap] {msg}\n")
        out.flush()

    log("bundled gears: " + ", ".join(f"{n} v{v}" + (" (new)" if c else "") for n, v, c in register_bundled(engine)))
    with session_scope(engine) as session:
        n_runs = session.scalar(select(func.count()).select_from(tables.Run)) or 0
    report.gear = gear = _manifest_gear(bench_dir)
    if n_runs == 0:
        log(f"empty database: ingesting the bundled (synthetic) bench runs of {bench_dir}")
        seen: set[int] = set()

        def progress(label: str, index: int, total: int, _stage: str, _fraction: float) -> None:
            if index not in seen:
                seen.add(index)
                out.write(f"[bootstrap]   [{index + 1}/{total}] {label}\n")
                out.flush()

        outcomes = ingest_manifest(engine, bench_dir, settings=settings, progress=progress)
        failed = [o for o in outcomes if getattr(o, "error", None) is not None]
        report.ingested = len(outcomes) - len(failed)
        log(f"ingested {report.ingested} runs" + (f"; {len(failed)} failed: " + "; ".join(
            f"{o.label}: {o.error}" for o in failed) if failed else ""))
    else:
        log(f"{n_runs} runs stored: nothing ingested")
    with session_scope(engine) as session:
        report.runs = session.scalar(select(func.count()).select_from(tables.Run)) or 0
        has_runs = session.scalar(select(func.count()).select_from(tables.Run).join(tables.Gear)
                                  .where(tables.Gear.name == gear)) or 0
        cals = session.execute(select(tables.Calibration.id, tables.Calibration.status)
                               .where(tables.Calibration.gear_name == gear)
                               .order_by(tables.Calibration.id.desc())).all()
        active = session.execute(select(tables.Job.id, tables.Job.request).where(
            tables.Job.gear_name == gear, tables.Job.status.in_(ACTIVE)).order_by(tables.Job.id)).all()
    if not has_runs:
        log(f"no runs of {gear}: no calibration made")
        return report
    ok = [c for c in cals if c.status == "succeeded"]
    if ok:
        report.calibration_id = int(ok[0].id)
        log(f"{gear} has calibration {ok[0].id}: none made")
        return report
    if cals:
        log(f"{gear} has calibration {cals[0].id} ({cals[0].status}): none made automatically; "
            "POST /api/v1/calibrations or `shimmylab calibrate` to try again")
        return report
    resumable = [j for j in active if (j.request or {}).get("source") == "bootstrap"]
    if active and not resumable:
        log(f"{gear}: calibration job {active[0].id} is pending; the job runner will run it")
        report.job_id = int(active[0].id)
        return report
    if resumable:
        job_id = int(resumable[0].id)
        log(f"resuming the interrupted first calibration (job {job_id})")
    else:
        job_id = create_job(engine, {"gear": gear}, kind="calibration", source="bootstrap")
        log(f"first calibration of {gear} on {has_runs} runs (job {job_id}; about 10 s)")
    printer = _Printer(out, "[bootstrap]   calibrating: ")
    t0 = time.perf_counter()
    try:
        status = run_calibration_job(engine, job_id, worker=default_worker_name("bootstrap"), takeover=True,
                                     settings=settings, on_progress=printer)
    finally:
        printer.done()
    job = get_job(engine, job_id)
    report.job_id, report.status, report.calibration_id = job_id, status, job.calibration_id
    log(f"calibration {job.calibration_id} {status} in {time.perf_counter() - t0:.1f} s"
        + (f": {job.error}" if job.error else ""))
    return report


def ensure_admin_key(engine: Engine) -> CreatedKey | None:
    """A new admin key when no active admin key exists (returned once, with its plain text), else None."""
    if any(k.role == "admin" for k in list_keys(engine, include_revoked=False)):
        return None
    return create_key(engine, role="admin", name="first admin key (shimmylab serve)")


def describe(report: BootstrapReport) -> dict[str, Any]:
    """JSON form of a report."""
    return dict(report.__dict__)

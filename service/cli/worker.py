"""``shimmylab worker``: the procrastinate job worker (PostgreSQL) -- calibrations, schedules, recovery."""

from __future__ import annotations

import sys

import typer

from service.cli.app import app
from service.cli.data import URL_HELP, open_engine


@app.command()
def worker(
    url: str = typer.Option(None, "--url", help=URL_HELP),
    name: str = typer.Option(None, help="Worker name (default worker:<host>:<pid>)."),
    concurrency: int = typer.Option(None, min=1, help="Jobs at once; default SHIMMYLAB_WORKER_CONCURRENCY (2)."),
    log_level: str = typer.Option("info", help="Log level: warning, info, debug."),
) -> None:
    """Run calibration jobs from the queue (PostgreSQL), defer scheduled recalibrations, recover stalled jobs.

    Stops cleanly on SIGINT/SIGTERM (the running job finishes first; a killed worker's job is retried by
    another worker once its heartbeat is older than SHIMMYLAB_WORKER_STALLED_S). On SQLite there is no
    queue: jobs run inside `shimmylab serve`, and this command exits with status 2.
    """
    import asyncio
    import logging

    from service.db import is_sqlite
    from service.jobs.queue import run_worker
    from service.settings import get_settings

    engine = open_engine(url)
    if is_sqlite(engine):
        engine.dispose()
        typer.echo("this database is SQLite: jobs run in-process in `shimmylab serve`; a worker is only for "
                   "PostgreSQL (SHIMMYLAB_DATABASE_URL=postgresql://...)", err=True)
        # sys.exit, not typer.Exit: service.cli.app.run() drops typer.Exit's code (standalone_mode=False)
        sys.exit(2)
    settings = get_settings()
    if concurrency:
        settings = settings.model_copy(update={"worker_concurrency": concurrency})
    logging.basicConfig(level=getattr(logging, log_level.upper(), logging.INFO),
                        format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    def ready(worker_name: str) -> None:
        typer.echo(f"worker {worker_name} ready: queue shimmylab, concurrency {settings.worker_concurrency}, "
                   f"schedules every {settings.schedule_tick_s} s", err=True)

    try:
        asyncio.run(run_worker(engine, settings, name=name, on_ready=ready))
    finally:
        engine.dispose()

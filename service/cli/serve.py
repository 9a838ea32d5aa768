"""``shimmylab serve``: the REST API (migrations, first-start bootstrap, a first admin key, then uvicorn)."""

from __future__ import annotations

import sys

import typer

from service.cli.app import app
from service.cli.data import URL_HELP


def _shown(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


def proxy_options(forwarded_allow_ips: str) -> dict[str, object]:
    """uvicorn's options for the setting ``forwarded_allow_ips``: forwarded headers trusted from those proxies
    only, and not at all when it is empty (uvicorn's own default trusts them from 127.0.0.1, so every forged
    ``X-Forwarded-For`` from a local client would be a new client of the rate limits)."""
    allowed = forwarded_allow_ips.strip()
    return {"proxy_headers": bool(allowed), "forwarded_allow_ips": allowed or None}


@app.command()
def serve(
    host: str = typer.Option("127.0.0.1", help="Address to listen on (0.0.0.0: every interface)."),
    port: int = typer.Option(8000, min=1, max=65535, help="TCP port."),
    bootstrap: bool = typer.Option(True, "--bootstrap/--no-bootstrap",
                                   help="On a database without runs, ingest the bundled bench runs of data/bench "
                                        "and make a first calibration (progress on stderr)."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    log_level: str = typer.Option("info", help="uvicorn log level: critical, error, warning, info, debug."),
    warm: bool = typer.Option(True, "--warm-up/--no-warm-up",
                              help="Compile or load the prediction kernels in the background at start, so that the "
                                   "first prediction answers at once."),
) -> None:
    """Serve the REST API: migrations applied, the bundled runs calibrated on a first start, then uvicorn.

    Prints the docs URL and, when no admin API key exists yet, a first admin key (shown once). Jobs run
    in this process on SQLite; on PostgreSQL start `shimmylab worker` too. A second start does nothing new.
    """
    import uvicorn

    from service.app import create_app
    from service.bootstrap import bootstrap_data, ensure_admin_key, migrate_database
    from service.compute_limit import start_warm_up
    from service.db import is_sqlite, make_engine
    from service.settings import get_settings, normalise_database_url

    settings = get_settings()
    if url:
        settings = settings.model_copy(update={"database_url": normalise_database_url(url)})
    engine = make_engine(settings.database_url, settings=settings)
    try:
        before, after = migrate_database(engine)
        shown = _shown(settings.database_url)
        typer.echo(f"database {shown}: " + (f"migrated {before or 'empty'} -> {after}" if before != after
                                             else f"at revision {after}"), err=True)
        if bootstrap:
            bootstrap_data(engine, settings, out=sys.stderr)
        key = ensure_admin_key(engine)
        shown_host = "127.0.0.1" if host in ("0.0.0.0", "::", "") else host
        base = f"http://{shown_host}:{port}"
        typer.echo(f"shimmylab serving {base}  --  API docs: {base}/docs")
        if key is not None:
            typer.echo(f"first admin API key (shown once; keep it): {key.key}")
            typer.echo("  use it as `X-API-Key: <key>`; more keys: `shimmylab keys create --role uploader`")
        else:
            typer.echo("admin key exists. API keys: `shimmylab keys list`; a new one: "
                       "`shimmylab keys create --role admin|uploader|reader`")
        if not is_sqlite(engine):
            typer.echo("PostgreSQL: jobs run on `shimmylab worker` (start at least one)", err=True)
        sys.stdout.flush()
        if warm:
            start_warm_up(lambda line: typer.echo(line, err=True))
        uvicorn.run(create_app(settings, engine=engine), host=host, port=port, log_level=log_level,
                    **proxy_options(settings.forwarded_allow_ips))
    finally:
        engine.dispose()

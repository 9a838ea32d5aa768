"""API keys of the REST API (``keys``): create (the key is printed once), list, revoke."""

from __future__ import annotations

import typer

from service.cli import options as opt
from service.cli.app import app, emit, fail

keys_app = typer.Typer(name="keys", help="API keys of the REST API: roles reader < uploader < admin; only the "
                                         "sha256 of a key is stored.", no_args_is_help=True, rich_markup_mode=None)
app.add_typer(keys_app, name="keys")

URL_HELP = "Database URL; default SHIMMYLAB_DATABASE_URL or sqlite:///./var/shimmylab.db."


@keys_app.command("create")
def keys_create(
    role: str = typer.Option(..., "--role", help="reader (reads when they need a key), uploader (upload runs), "
                                                 "admin (everything)."),
    name: str = typer.Option(None, "--name", help="Who or what uses the key, e.g. 'bench PC 2'."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Create a key and print it ONCE (it cannot be shown again; only its hash is stored)."""
    from service.auth import ROLES, create_key
    from service.cli.data import open_engine

    if role not in ROLES:
        fail(f"--role {role!r}: expected one of {', '.join(ROLES)}")
    engine = open_engine(url)
    try:
        created = create_key(engine, role=role, name=name)
    finally:
        engine.dispose()
    info = created.info
    emit(created.to_dict(), json_out,
         f"{created.key}\n(key {info.id}, role {info.role}, name {info.name!r}: store it now, it is not shown again; "
         f"send it as `X-API-Key: {info.prefix}...`)")


@keys_app.command("list")
def keys_list(
    url: str = typer.Option(None, "--url", help=URL_HELP),
    active: bool = typer.Option(False, "--active", help="Only keys that are not revoked."),
    json_out: opt.Json = False,
) -> None:
    """List the keys (id, role, name, prefix, created, revoked); never the keys themselves."""
    from service.auth import list_keys
    from service.cli.data import open_engine

    engine = open_engine(url)
    try:
        keys = list_keys(engine, include_revoked=not active)
    finally:
        engine.dispose()
    lines = [f"{'id':>4}  {'role':<8}  {'prefix':<15}  {'created (UTC)':<19}  {'revoked':<19}  name"]
    for k in keys:
        revoked = k.revoked_at.strftime("%Y-%m-%d %H:%M:%S") if k.revoked_at else "-"
        created = k.created_at.strftime("%Y-%m-%d %H:%M:%S") if k.created_at else "-"
        lines.append(f"{k.id:>4}  {k.role:<8}  {k.prefix + '...':<15}  {created:<19}  {revoked:<19}  {k.name}")
    emit([k.to_dict() for k in keys], json_out, "\n".join(lines) if keys else "no API keys")


@keys_app.command("revoke")
def keys_revoke(
    key_id: int = typer.Argument(..., help="The key's id (see `shimmylab keys list`)."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Revoke a key: requests with it get 401 (within the API's key cache time, 5 s by default)."""
    from service.auth import revoke_key
    from service.cli.data import open_engine

    engine = open_engine(url)
    try:
        info = revoke_key(engine, key_id)
    except LookupError as exc:
        fail(str(exc))
    finally:
        engine.dispose()
    emit(info.to_dict(), json_out, f"revoked key {info.id} ({info.role}, {info.name!r}, {info.prefix}...)")

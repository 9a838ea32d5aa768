"""The gear registry on the command line (``gears``): add a gear file, list, show, and write a new template.

    shimmylab gears new --from bench-uav -o my-gear.toml --name my-gear   # a commented template
    shimmylab gears add my-gear.toml                                       # version 1 (or the existing one)
    shimmylab gears list
    shimmylab gears show my-gear [--version 1] [--content]

Gear files on disk stay usable by path in the other commands (``--gear ./my-gear.toml``); ``add`` stores one in
the database, where the REST API and the service find it by name (:mod:`service.gears`).
"""

from __future__ import annotations

from pathlib import Path

import typer

from service.cli import options as opt
from service.cli.app import app, emit, fail

gears_app = typer.Typer(name="gears", help="Gear files in the database: add (validated, versioned), list, show; "
                                           "new writes a commented template.", no_args_is_help=True,
                        rich_markup_mode=None)
app.add_typer(gears_app, name="gears")

URL_HELP = "Database URL; default SHIMMYLAB_DATABASE_URL or sqlite:///./var/shimmylab.db."


def _registry_call(url: str | None, fn):  # noqa: ANN001, ANN202 - a small local helper
    from service import gears
    from service.cli.data import open_engine
    from service.db import session_scope

    engine = open_engine(url)
    try:
        with session_scope(engine, write=True) as session:
            return fn(session)
    except gears.GearRegistryError as exc:
        fail(str(exc))
    finally:
        engine.dispose()


@gears_app.command("add")
def gears_add(
    file: Path = typer.Argument(..., help="The gear file (TOML)."),
    name: str = typer.Option(None, "--name", help="The gear's name when the file has no [gear] name "
                                                  "(default the file's stem)."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Validate and store a gear file: a new version, or the existing one when the content is the same."""
    from service import gears
    from service.settings import get_settings

    if not file.is_file():
        fail(f"gear file {str(file)!r} not found")
    text = file.read_bytes()

    def add(session):  # noqa: ANN001, ANN202
        row, created = gears.register(session, text, source="cli", name=name, default_name=file.stem,
                                      max_bytes=get_settings().max_gear_bytes, label=str(file))
        return {"name": row.name, "version": row.version, "sha256": row.sha256, "created": created}

    out = _registry_call(url, add)
    what = "registered as" if out["created"] else "already registered as"
    emit(out, json_out, f"{file}: {what} {out['name']} version {out['version']} (sha256 {out['sha256'][:12]}...)")


@gears_app.command("list")
def gears_list(
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """List the registered gears: name, latest version, number of versions, description."""
    from service import gears

    items = _registry_call(url, lambda s: [g.as_dict() for g in gears.list_gears(s)])
    lines = [f"{'name':<24}  {'latest':>6}  {'versions':>8}  description"]
    lines += [f"{g['name']:<24}  {g['latest_version']:>6}  {g['n_versions']:>8}  {g['description']}" for g in items]
    emit(items, json_out, "\n".join(lines) if items else "no gears registered (shimmylab gears add FILE)")


@gears_app.command("show")
def gears_show(
    name: str = typer.Argument(..., help="The gear's name."),
    version: int = typer.Option(None, "--version", min=1, help="A version (default the latest)."),
    content: bool = typer.Option(False, "--content", help="Print the TOML file itself."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """A gear: its versions, envelope, strut stiffness over the envelope's L1 range and nominal modes."""
    from service import gears

    info = _registry_call(url, lambda s: gears.show(s, name, version))
    if content and not json_out:
        typer.echo(info["content"], nl=False)
        return
    lines = [f"{info['name']} version {info['version']} of {info['latest_version']}: {info['description']}",
             f"  sha256 {info['sha256']}, variant {info['variant']}, registered by {info['source']} "
             f"at {info['created_at']}", "versions:"]
    lines += [f"  {v['version']:>4}  {v['sha256'][:12]}...  {v['created_at']}  {v['source']}  "
              f"({v['runs']} runs, {v['calibrations']} calibrations)" for v in info["versions"]]
    lines.append("envelope:")
    for key, r in info["envelope"].items():
        lo = f"({r['lo']:g}" if r["lo"] == 0 else f"[{r['lo']:g}"
        lines.append(f"  {key:<13} {lo}, {r['hi']:g}] {r['unit']:<4} {r['rule']}")
    d = info["derived"]
    lines.append("strut (Eqs. 19-20): L1 [m], K_phi [N/m], K_theta [N m/rad], H [m], I_phi [kg m^2]")
    lines += [f"  {p['strut_outer_length']:8.4g}  {p['K_phi']:12.5g}  {p['K_theta']:12.5g}  {p['H']:8.4g}  "
              f"{p['I_phi']:10.4g}" + ("  (nominal)" if p["nominal"] else "") for p in d["strut"]]
    c = d["nominal_condition"]
    m = d["nominal_modes"]
    lines.append(f"nominal modes at L1 = {c['strut_outer_length']:g} m, V = {c['speed']:g} m/s, F_z = {c['load']:g} N "
                 f"({d['variant']} variant, the file's own coefficients): {'stable' if m['stable'] else 'UNSTABLE'}")
    lines += [f"  {mode['label']:<10} {mode['frequency_hz']:10.4g} Hz  damping ratio {mode['damping_ratio']:+.4g}"
              for mode in m["modes"]]
    emit(info, json_out, "\n".join(lines))


@gears_app.command("new")
def gears_new(
    source: str = typer.Option(..., "--from", help="The gear to start from: a bundled name (bench-uav, paper-nlg) "
                                                   "or a path to a TOML file."),
    name: str = typer.Option("my-gear", "--name", help="The new gear's name."),
    output: Path = typer.Option(None, "-o", "--output", help="Write the template here (default: print it)."),
    force: bool = typer.Option(False, "--force", help="Overwrite an existing output file."),
) -> None:
    """Write a commented gear file with the values of --from: every key with its unit and meaning."""
    from calibration.gear import load_gear
    from service import gears

    try:
        text = gears.template(load_gear(source), name)
    except gears.GearRegistryError as exc:
        fail(str(exc))
    if output is None:
        typer.echo(text, nl=False)
        return
    if output.exists() and not force:
        fail(f"{output} exists; pass --force to overwrite it")
    output.write_text(text, encoding="utf-8")
    typer.echo(f"wrote {output} (gear {name!r}, the values of {source}); edit it, then `shimmylab gears add "
               f"{output}`", err=True)

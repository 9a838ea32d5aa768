"""Data commands: the database schema (``db``), record ingestion (``ingest``) and the run table (``runs``)."""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import typer

from service.cli import options as opt
from service.cli.app import app, emit, fail
from service.common import MAX_ID

db_app = typer.Typer(name="db", help="Database schema: apply, revert or show the Alembic migrations.",
                     no_args_is_help=True, rich_markup_mode=None)
app.add_typer(db_app, name="db")

URL_HELP = "Database URL; default SHIMMYLAB_DATABASE_URL or sqlite:///./var/shimmylab.db."


def _url(url: str | None) -> str:
    from service.settings import get_settings, normalise_database_url

    return normalise_database_url(url) if url else get_settings().database_url


def _shown(url: str) -> str:
    from sqlalchemy.engine import make_url

    return make_url(url).render_as_string(hide_password=True)


@db_app.command("upgrade")
def db_upgrade(
    revision: str = typer.Argument("head", help="Target revision (default: the newest)."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
) -> None:
    """Apply the migrations up to REVISION (default head)."""
    from service import migrate

    target = _url(url)
    before = migrate.current(target)
    migrate.upgrade(target, revision)
    after = migrate.current(target)
    typer.echo(f"{_shown(target)}: {before or 'empty'} -> {after}" if before != after
               else f"{_shown(target)}: already at {after}")


@db_app.command("downgrade")
def db_downgrade(
    revision: str = typer.Argument(..., help="Target revision: an id, -1 for one step, base to remove all."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
) -> None:
    """Revert the migrations down to REVISION."""
    from service import migrate

    target = _url(url)
    before = migrate.current(target)
    migrate.downgrade(target, revision)
    typer.echo(f"{_shown(target)}: {before or 'empty'} -> {migrate.current(target) or 'base'}")


@db_app.command("current")
def db_current(
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Show the database's revision and the newest one."""
    from service import migrate

    target = _url(url)
    rev, head = migrate.current(target), migrate.head()
    emit({"url": _shown(target), "current": rev, "head": head, "at_head": rev == head}, json_out,
         f"{_shown(target)}: {rev or 'empty (no migrations applied)'}"
         f"{' (head)' if rev == head else f'; head is {head}: run `shimmylab db upgrade`'}")


def open_engine(url: str | None) -> Any:
    from service.db import make_engine
    from service.migrate import ensure_schema

    engine = make_engine(_url(url))
    try:
        action = ensure_schema(engine)
    except RuntimeError as exc:
        engine.dispose()
        fail(str(exc))
    if action == "initialised":
        typer.echo(f"initialised the empty database {_shown(_url(url))} (migrations applied)", err=True)
    return engine


def stored_calibration(calibration: str, gear: str, url: str | None) -> tuple[Any, Any, int]:
    """The calibration ``latest`` of ``gear``, or the one of that id: its result
    (:class:`calibration.fit.CalibrationResult`), its stored gear (:class:`calibration.gear.Gear`) and its id; a
    one-line error when there is none."""
    from service import tables
    from service.calibrations import gear_of_row, get_calibration, result_of_row
    from service.db import session_scope

    engine = open_engine(url)
    with session_scope(engine) as session:
        try:
            row = get_calibration(session, calibration, gear)
            cal = result_of_row(row)
        except (LookupError, ValueError) as exc:
            fail(str(exc))
        return cal, gear_of_row(session.get(tables.Gear, row.gear_id)), row.id


class _Progress:
    """tqdm bar on stderr for one file (0-100 %), shown only for long files or when asked."""

    def __init__(self, show: bool, desc: str) -> None:
        self.bar = None
        self.desc = desc
        if show:
            from tqdm import tqdm

            self.bar = tqdm(total=100, desc=desc, file=sys.stderr, leave=False,
                            bar_format="{desc}: {percentage:3.0f}%|{bar}| {elapsed}")

    def __call__(self, stage: str, fraction: float) -> None:
        if self.bar is not None:
            self.bar.n = int(round(100 * fraction))
            self.bar.set_description_str(f"{self.desc} ({stage})", refresh=False)
            self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _show_progress(path: Path, flag: bool | None) -> bool:
    from service.settings import get_settings

    if flag is not None:
        return flag
    return path.is_file() and path.stat().st_size >= get_settings().progress_min_bytes


def _fmt_pm(value: float | None, std: float | None, fmt: str) -> str:
    if value is None:
        return "-"
    return f"{value:{fmt}} ± {std:{fmt}}" if std is not None else f"{value:{fmt}} ± ?"


def _describe_channels(summary: dict[str, Any]) -> str:
    """One line per channel of a multi-channel run (role, position, record, f_d, f_b)."""
    chans = summary.get("channels") or []
    if len(chans) < 2:
        return ""
    lines = [f"\n  channels ({summary.get('channel_rule') or 'explicit'}):"]
    for c in chans:
        m, b = (c["features"].get("main") or {}), (c["features"].get("bending") or {})
        pos = "-" if c["position"] is None else f"{c['position']:g} m"
        bend = (f", f_b = {_fmt_pm(b.get('frequency_hz'), b.get('frequency_std'), '.2f')} Hz" if b.get("available")
                else (f", bending unavailable ({b.get('reason')})" if b else ""))
        lines.append(f"    {c['number']}: record {c['record']} (node {c['node']}) {c['role']} at {pos}"
                     + (f", f_d = {_fmt_pm(m.get('frequency_hz'), m.get('frequency_std'), '.4f')} Hz" if m else "")
                     + bend)
    return "\n".join(lines)


def _describe(summary: dict[str, Any]) -> str:
    f = summary.get("features") or {}
    zeta = (f"ζ_d = {f['zeta']:.4f} ± {f['zeta_std']:.4f}" if f.get("zeta") is not None
            else "ζ_d unresolved")
    flags = ", ".join(summary.get("flags") or []) or "none"
    defaults = f"; defaults from the gear file: {', '.join(summary['defaults'])}" if summary.get("defaults") else ""
    return (f"{summary['gear']}: L1 = {summary['strut_outer_length']:g} m, V = {summary['speed']:g} m/s, "
            f"{summary['quantity']} [{summary['unit']}] at {summary['sampling_rate']:g} Hz, "
            f"{summary['duration']:.4g} s{defaults}\n"
            f"  f_d = {_fmt_pm(f.get('frequency_hz'), f.get('frequency_std'), '.4f')} Hz, "
            f"A_d = {_fmt_pm(f.get('amplitude'), f.get('amplitude_std'), '.4e')} m/s, {zeta}; flags: {flags}"
            + _describe_channels(summary))


@app.command()
def ingest(
    path: Path = typer.Argument(..., help="A record file (UFF 58/58b, CSV, TXT), or a directory with a "
                                          "manifest.json (e.g. data/bench) to ingest all its runs."),
    gear: str = typer.Option(None, help="Gear: a name under data/gears/ (e.g. bench-uav) or a TOML path."),
    strut_outer_length: float = typer.Option(None, "--strut-outer-length",
        help="Strut outer-cylinder free length L1 [m], > 0 (e.g. 0.17)."),
    speed: float = typer.Option(None, help="Flywheel surface speed V [m/s], > 0."),
    load: float = typer.Option(None, help="Total vertical load on both wheels F_z [N]; default the gear's."),
    p_l: float = typer.Option(None, "--p-l", help="Left tyre pressure / rated [-]; default the gear's."),
    p_r: float = typer.Option(None, "--p-r", help="Right tyre pressure / rated [-]; default the gear's."),
    z_m: float = typer.Option(None, "--z-m", help="Vibrometer spot below the clamp [m]; default the gear's "
                                                  "[bench] z_m if it has one."),
    record: int = typer.Option(None, "--record", help="Record number (1-based) in a multi-record UFF file."),
    node: int = typer.Option(None, "--node", help="Select the UFF record by response node (with --direction)."),
    direction: str = typer.Option(None, "--direction", help="UFF response direction: -6..6 or +X, -Y, ..."),
    sampling_rate: float = typer.Option(None, "--sampling-rate", help="Sampling rate [Hz]: needed for a one-column "
                                        "text file; for UFF it replaces the header's 6-digit value when consistent."),
    unit: str = typer.Option(None, "--unit", help="Unit of the values if the file does not say (m/s, mm/s, µm, "
                                                  "m/s2, g, ...)."),
    start_time: str = typer.Option(None, "--start-time", help="Start of the record, ISO 8601."),
    operator: str = typer.Option(None, "--operator", help="Who measured (free text)."),
    notes: str = typer.Option(None, "--notes", help="Notes (free text)."),
    label: str = typer.Option(None, "--label", help="Short label of the run, e.g. H1-V05."),
    channel: list[str] = typer.Option(None, "--channel", help="RECORD:ROLE:POSITION or pPOINT:ROLE:POSITION, "
                                      "repeatable: map a record (dataset 58 number as --list shows it, or value "
                                      "column of a CSV), or a scan point's vibrometer time record (p7 = point 7), "
                                      "to lateral (position z_m below the clamp [m]), torsion (r from the steering "
                                      "axis [m]) or other; e.g. --channel 1:lateral:0.08 --channel 2:torsion:0.05, "
                                      "or --channel p7:lateral:0.08. Default: one record, or the file's geometry."),
    rim_radius: float = typer.Option(None, "--rim-radius", help="Flywheel rim radius R_fw [m], 0.05-5; default the "
                                     "gear's [bench] rim_radius, else unknown."),
    mains_frequency: float = typer.Option(None, "--mains-frequency", help="Mains frequency [Hz] (50 or 60); "
                                          "default the gear's [bench] mains_frequency, else "
                                          "SHIMMYLAB_MAINS_FREQUENCY (50)."),
    list_only: bool = typer.Option(False, "--list", help="List the file's records (number, scan point, label, "
                                   "signal kind, quantity, samples) and stop: nothing is stored."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    progress: bool = typer.Option(None, "--progress/--no-progress", help="Progress bar on stderr; default for "
                                                                         "files over 8 MiB."),
    json_out: opt.Json = False,
) -> None:
    """Ingest a bench record (or a directory's manifest): validate, compute features, store the run."""
    from service.ingest import RunMetadata, validate_metadata
    from service.ingest import ingest as ingest_file

    if not path.exists():
        fail(f"{path}: no such file or directory")
    if list_only:
        _list_records(path, json_out)
        return
    if path.is_dir():
        given = {"--gear": gear, "--strut-outer-length": strut_outer_length, "--speed": speed, "--load": load,
                 "--p-l": p_l, "--p-r": p_r, "--z-m": z_m, "--record": record, "--node": node, "--direction": direction,
                 "--sampling-rate": sampling_rate, "--unit": unit, "--start-time": start_time, "--label": label,
                 "--channel": channel or None, "--rim-radius": rim_radius, "--mains-frequency": mains_frequency}
        extra = [k for k, v in given.items() if v is not None]
        if extra:
            fail(f"{path} is a directory: its manifest.json gives the metadata; drop {', '.join(extra)}")
        _ingest_directory(path, url, progress, json_out)
        return
    required = (("--gear", gear), ("--strut-outer-length", strut_outer_length), ("--speed", speed))
    missing = [name for name, value in required if value is None]
    if missing:
        fail(f"{path.name}: give {', '.join(missing)} (the run's gear, strut length L1 [m] and speed [m/s])")
    from service.ingest.channels import parse_channel_option, parse_channels

    specs = parse_channels([parse_channel_option(c, i) for i, c in enumerate(channel)]) if channel else None
    meta = RunMetadata(gear=gear, strut_outer_length=strut_outer_length, speed=speed, load=load, p_L=p_l, p_R=p_r,
                       z_m=z_m, record=record, node=node, direction=direction, sampling_rate=sampling_rate, unit=unit,
                       start_time=start_time, operator=operator, notes=notes, label=label,
                       channels=list(specs) if specs else None, rim_radius=rim_radius,
                       mains_frequency=mains_frequency)
    validate_metadata(meta)  # metadata errors before the database is touched
    engine = open_engine(url)
    bar = _Progress(_show_progress(path, progress), path.name)
    try:
        result = ingest_file(engine, path, meta, progress=bar)
    finally:
        bar.close()
        engine.dispose()
    what = "created" if result.created else "existing (same bytes and metadata ingested before):"
    emit(result.to_dict(), json_out, f"{what} run {result.run_id} -- {_describe(result.summary)}")


def _list_records(path: Path, json_out: bool) -> None:
    """``ingest --list``: the records of a UFF file as a table (or JSON), touching no database."""
    from service.ingest import IngestError, list_records
    from service.ingest.record import detect_format
    from service.ingest.uff import format_listing

    if path.is_dir():
        fail(f"{path} is a directory: --list takes one record file")
    try:
        if detect_format(path) != "uff":
            fail(f"{path.name} is a text file: its records are its value columns (record 1 = the first after the "
                 "time column)")
        infos = list_records(path)
    except IngestError as exc:
        fail(str(exc))
    points = sorted({i.node for i in infos if i.kind == "response"})
    emit([i.to_dict() for i in infos], json_out,
         f"{path.name}: {len(infos)} record(s), {len(points)} scan point(s) with a vibrometer time record\n"
         + format_listing(infos)
         + "\nmap them with --channel RECORD:ROLE:POSITION or pPOINT:ROLE:POSITION (e.g. p1:lateral:0.08)")


def _ingest_directory(path: Path, url: str | None, progress: bool | None, json_out: bool) -> None:
    from service.ingest import ingest_manifest
    from service.ingest.manifest import manifest_entries

    entries = manifest_entries(path)  # fails early on a bad manifest
    show = progress if progress is not None else True
    engine = open_engine(url)
    state: dict[str, Any] = {"bar": None, "label": None}

    def cb(label: str, index: int, total: int, stage: str, fraction: float) -> None:
        if not show:
            return
        if state["label"] != label:
            if state["bar"] is not None:
                state["bar"].close()
            state["bar"], state["label"] = _Progress(True, f"[{index + 1}/{total}] {label}"), label
        state["bar"](stage, fraction)

    try:
        outcomes = ingest_manifest(engine, path, progress=cb)
    finally:
        if state["bar"] is not None:
            state["bar"].close()
        engine.dispose()
    lines = []
    for o in outcomes:
        if o.error is not None:
            lines.append(f"  {o.label}: REFUSED ({o.error.code}): {o.error}")
        else:
            r = o.result
            f = (r.summary.get("features") or {})
            lines.append(f"  {o.label}: {'created' if r.created else 'existing'} run {r.run_id}, "
                         f"f_d = {_fmt_pm(f.get('frequency_hz'), f.get('frequency_std'), '.3f')} Hz, "
                         f"A_d = {_fmt_pm(f.get('amplitude'), f.get('amplitude_std'), '.3e')} m/s"
                         + (f", flags: {', '.join(r.summary['flags'])}" if r.summary.get("flags") else ""))
    n_new = sum(1 for o in outcomes if o.result is not None and o.result.created)
    n_old = sum(1 for o in outcomes if o.result is not None and not o.result.created)
    n_bad = sum(1 for o in outcomes if o.error is not None)
    head = f"{path}: {len(entries)} runs in the manifest: {n_new} created, {n_old} existing, {n_bad} refused"
    emit({"directory": str(path), "created": n_new, "existing": n_old, "refused": n_bad,
          "runs": [o.to_dict() for o in outcomes]}, json_out, "\n".join([head, *lines]))
    if n_bad:
        raise typer.Exit(2)


runs_app = typer.Typer(name="runs", help="The stored runs: list them (`shimmylab runs`), exclude a run from new "
                       "calibrations or include it again.", invoke_without_command=True,
                       rich_markup_mode=None)
app.add_typer(runs_app, name="runs")


@runs_app.callback()
def runs(
    ctx: typer.Context,
    gear: str = typer.Option(None, help="Only runs of this gear name."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """The stored runs: id, gear, L1, V, f_d ± u, A_d ± u, flags (``EXCLUDED`` for an excluded run)."""
    if ctx.invoked_subcommand is not None:
        return
    from sqlalchemy.orm import Session

    from service.ingest import list_runs

    engine = open_engine(url)
    try:
        with Session(engine) as session, session.begin():
            rows = list_runs(session)
    finally:
        engine.dispose()
    if gear:
        rows = [r for r in rows if r["gear"] == gear]
    lines = [f"{'id':>4}  {'label':<10}  {'gear':<12}  {'L1 [m]':>6}  {'V [m/s]':>7}  {'f_d ± u [Hz]':>18}  "
             f"{'A_d ± u [m/s]':>22}  flags"]
    for r in rows:
        f = r.get("features") or {}
        lines.append(f"{r['run_id']:>4}  {(r['label'] or '-'):<10}  {r['gear']:<12}  {r['strut_outer_length']:>6.3f}  "
                     f"{r['speed']:>7.2f}  {_fmt_pm(f.get('frequency_hz'), f.get('frequency_std'), '.3f'):>18}  "
                     f"{_fmt_pm(f.get('amplitude'), f.get('amplitude_std'), '.3e'):>22}  "
                     f"{', '.join(r['flags']) or '-'}"
                     + (f"  EXCLUDED ({r['exclusion']['reason']})" if r.get("excluded") else ""))
    if not rows:
        lines.append("  (no runs: `shimmylab ingest FILE ...` or `shimmylab ingest data/bench`)")
    emit(rows, json_out, "\n".join(lines))


def _exclusion(run_id: int, url: str | None, json_out: bool, exclude: bool, reason: str | None) -> None:
    from service.exclusions import ExclusionError, exclude_run, include_run

    engine = open_engine(url)
    try:
        summary = (exclude_run(engine, run_id, reason or "", by="cli") if exclude
                   else include_run(engine, run_id, by="cli", reason=reason))
    except (ExclusionError, ValueError) as exc:
        fail(str(exc))
    finally:
        engine.dispose()
    text = (f"run {run_id} excluded from new calibrations: {summary['exclusion']['reason']}" if exclude
            else f"run {run_id} included again")
    emit(summary, json_out, text)


@runs_app.command("exclude")
def runs_exclude(
    run_id: int = typer.Argument(..., min=1, max=MAX_ID, help="Run id."),
    reason: str = typer.Option(..., "--reason", help="Why the run is excluded (recorded with who and when)."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Exclude a run from new calibrations (it is kept; earlier calibrations still name it)."""
    _exclusion(run_id, url, json_out, True, reason)


@runs_app.command("include")
def runs_include(
    run_id: int = typer.Argument(..., min=1, max=MAX_ID, help="Run id."),
    reason: str = typer.Option(None, "--reason", help="Why (optional; recorded in the exclusion log)."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Include an excluded run again in new calibrations."""
    _exclusion(run_id, url, json_out, False, reason)

"""The typer application and what every command shares: gear loading, overrides, output, errors."""

from __future__ import annotations

import json
import sys
from typing import Any

import typer

from calibration.errors import ShimmyError
from calibration.gear import SCHEMA, SWITCHES, VARIANTS, Gear, load_gear

app = typer.Typer(
    name="shimmylab",
    help="Landing-gear shimmy: stability of the 4-DOF dual-wheel model, bench data and calibration. "
         "SI units on the command line (m, N, m/s, Pa, rad).",
    no_args_is_help=True,
    rich_markup_mode=None,  # plain help text: rich markup would eat the units in brackets ([m], [m/s])
    add_completion=False,
    pretty_exceptions_enable=False,
)

class CliError(Exception):
    """A user error: printed as one line, exit code 2."""


def fail(message: str) -> None:
    """Raise a one-line user error."""
    raise CliError(message)


def parse_sets(items: list[str] | None) -> dict[str, float]:
    """``["KEY=VALUE", ...]`` -> ``{KEY: float}``, with one-line errors for bad keys or values."""
    out: dict[str, float] = {}
    for item in items or []:
        if "=" not in item:
            fail(f"--set {item!r}: expected KEY=VALUE")
        key, _, raw = item.partition("=")
        key = key.strip()
        if key not in SCHEMA and key not in SWITCHES and key not in ("K_theta", "K_phi"):
            fail(f"--set: unknown key {key!r}; expected a gear-file key or switch: "
                 f"{', '.join([*SCHEMA, *SWITCHES])}")
        try:
            out[key] = float(raw)
        except ValueError:
            fail(f"--set {key}={raw!r}: expected a number")
    return out


def gear_and_overrides(gear: str, sets: list[str] | None, variant: str | None) -> tuple[Gear, dict[str, float]]:
    """Load the gear, check the variant name and parse ``--set`` overrides."""
    if variant is not None and variant not in VARIANTS:
        fail(f"--variant {variant!r}: expected one of {', '.join(VARIANTS)}")
    g = load_gear(gear)
    overrides = parse_sets(sets)
    gear_keys = {k: v for k, v in overrides.items() if k in SCHEMA or k in SWITCHES}
    if gear_keys:
        g = g.with_overrides(**gear_keys)
    return g, {k: v for k, v in overrides.items() if k not in gear_keys}


def emit(payload: Any, as_json: bool, human: str) -> None:
    """Print JSON (machine-readable) or the human-readable text."""
    if as_json:
        typer.echo(json.dumps(payload, indent=None, allow_nan=False))
    else:
        typer.echo(human)


def run() -> None:
    """Run the app, turning user errors into one line on stderr and a non-zero exit."""
    try:
        rc = app(standalone_mode=False)  # returns the code of a typer.Exit
    except (CliError, ShimmyError) as exc:
        typer.echo(f"error: {exc}", err=True)
        sys.exit(2)
    except typer.Exit as exc:
        sys.exit(exc.exit_code)
    except typer.Abort:
        typer.echo("aborted", err=True)
        sys.exit(130)
    except Exception as exc:  # usage errors (bad option values, unknown options)
        if hasattr(exc, "format_message") and isinstance(exc, typer.TyperException):
            typer.echo(f"error: {exc.format_message()}", err=True)
            sys.exit(getattr(exc, "exit_code", 2) or 2)
        raise
    sys.exit(rc if isinstance(rc, int) else 0)

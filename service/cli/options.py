"""The options that several commands share, declared once: ``from service.cli import options as opt``, then
``gear: opt.Gear = "paper-nlg"``, ``speed: opt.Speed = None``, ``json_out: opt.Json = False``."""

from __future__ import annotations

from typing import Annotated

import typer

GEAR_HELP = "Gear: a name under data/gears/ (e.g. paper-nlg, bench-uav) or a path to a TOML file."
SET_HELP = "Override any gear-file key or switch, KEY=VALUE (repeatable), e.g. --set p_L=0.9 --set k_lambda=0.5."

#: The gear (the default is the command's), its overrides and the model variant.
Gear = Annotated[str, typer.Option(help=GEAR_HELP)]
Set = Annotated[list[str] | None, typer.Option("--set", help=SET_HELP)]
Variant = Annotated[str | None, typer.Option(help="Model variant: paper, printed or physical; default the gear's.")]
#: The operating condition, each defaulting to the gear's.
Speed = Annotated[float | None, typer.Option(help="Rolling speed V [m/s], > 0; default the gear's nominal.")]
Load = Annotated[float | None, typer.Option(help="Total vertical load on the gear F_z [N]; default the gear's.")]
StrutOuterLength = Annotated[float | None, typer.Option(
    "--strut-outer-length", help="Strut outer-cylinder length L1 [m]; default the gear's.")]
#: ``--json``: print the machine-readable answer instead of the text.
Json = Annotated[bool, typer.Option("--json", help="Machine-readable output.")]

"""Bifurcation-analysis commands: ``critical-speeds``, ``hopf`` and ``map``.

SI units on the command line; the plane axes are given as ``NAME:LO:HI`` with NAME one of speed, load,
strut_outer_length (alias l1), pressure (both tyres) or any gear-file key/switch (C_sh, p_L, k_lambda, K_theta,
...); names and aliases: :mod:`calibration.parameters`.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Annotated

import typer

from service.cli import options as opt
from service.cli.app import app, emit, fail, gear_and_overrides

AXIS_HELP = ("NAME:LO:HI, NAME one of speed [m/s], load [N], strut_outer_length or l1 [m], pressure [-] "
             "(both tyres) or a gear-file key/switch (C_sh, p_L, k_lambda, K_theta, ...).")


def _range(text: str, option: str) -> tuple[float, float]:
    from calibration.parameters import ParameterError, parse_range

    try:
        return parse_range(text)
    except ParameterError as exc:
        fail(f"{option} {exc}")
        raise


def _axis(text: str, option: str) -> tuple[str, float, float]:
    from calibration.parameters import ParameterError, parse_axis

    try:
        return parse_axis(text)
    except ParameterError as exc:
        fail(f"{option} {exc}")
        raise


def _plane_axes(x: str, y: str) -> tuple[tuple[str, float, float], tuple[str, float, float]]:
    """The axes ``--x`` and ``--y`` of a parameter plane: two different parameters."""
    ax, ay = _axis(x, "--x"), _axis(y, "--y")
    if ax[0] == ay[0]:
        fail(f"--x and --y: expected two different parameters, got {ax[0]} twice")
    return ax, ay


def _conditions(speed: float | None, load: float | None, strut_outer_length: float | None, extra: dict,
                axes: tuple[str, ...], sets: list[str] | None) -> dict:
    given = {"speed": speed, "load": load, "strut_outer_length": strut_outer_length}
    for name, value in given.items():
        if value is not None and name in axes:
            flag = {"speed": "--speed", "load": "--load", "strut_outer_length": "--strut-outer-length"}[name]
            fail(f"{flag}: {name} is a plane axis; do not also fix it")
    set_keys = {item.partition("=")[0].strip() for item in sets or []}
    for name in axes:
        clash = set_keys & ({"p_L", "p_R"} if name == "pressure" else {name})
        if clash:
            fail(f"--set {sorted(clash)[0]}: {name} is a plane axis; do not also set it")
    out = {k: v for k, v in given.items() if v is not None and k not in axes}
    out.update(extra)
    return out


def _fmt_value(name: str, v: float) -> str:
    from calibration.parameters import parameter_unit

    if name == "load":
        return f"{v / 1e3:.4g} kN"
    return f"{v:.6g} {parameter_unit(name)}".rstrip(" -")


#: The axes of a parameter plane (``hopf``, ``map``) and the conditions held fixed when they are not an axis.
XAxisOption = Annotated[str, typer.Option("--x", help="x axis, " + AXIS_HELP)]
YAxisOption = Annotated[str, typer.Option("--y", help="y axis, " + AXIS_HELP)]
FixedSpeedOption = Annotated[float | None, typer.Option(help="Fixed speed V [m/s] when it is not an axis.")]
FixedLoadOption = Annotated[float | None, typer.Option(help="Fixed load F_z [N] when it is not an axis.")]
FixedStrutOuterLengthOption = Annotated[float | None, typer.Option(
    "--strut-outer-length", help="Fixed strut outer-cylinder length L1 [m] when it is not an axis.")]


@app.command("critical-speeds")
def critical_speeds_cmd(
    gear: opt.Gear = "paper-nlg",
    variant: opt.Variant = None,
    load: opt.Load = None,
    strut_outer_length: opt.StrutOuterLength = None,
    speed_range: str = typer.Option("1:250", "--speed-range", help="Speeds to search, LO:HI [m/s], LO > 0."),
    samples: int = typer.Option(400, help="Initial samples of the speed range (refined where needed)."),
    set_: opt.Set = None,
    json_out: opt.Json = False,
) -> None:
    """Critical shimmy speeds: every speed where a shimmy mode crosses the imaginary axis (Hopf points).

    Roots of Re(lambda) of the tracked pair to 1e-10 m/s, with the mode label, frequency, direction and
    the first Lyapunov coefficient (sub-/supercritical onset).
    """
    from calibration.hopf import critical_speeds

    lo, hi = _range(speed_range, "--speed-range")
    if lo <= 0:
        fail(f"--speed-range {speed_range!r}: speeds must be > 0 m/s (the model is singular at V = 0)")
    if samples < 8:
        fail(f"--samples {samples}: expected at least 8")
    g, extra = gear_and_overrides(gear, set_, variant)
    cond = _conditions(None, load, strut_outer_length, extra, ("speed",), set_)
    found = critical_speeds(g, (lo, hi), variant=variant, samples=samples, **cond)
    payload = {"gear": g.name, "variant": variant or g.variant, "speed_range": [lo, hi],
               "crossings": [c.to_dict() for c in found]}
    fixed = ", ".join(f"{'L1' if k == 'strut_outer_length' else k} = {_fmt_value(k, v)}" for k, v in cond.items())
    lines = [f"{g.name} [{variant or g.variant}]: critical speeds in {lo:g}..{hi:g} m/s"
             + (f" ({fixed})" if fixed else "")]
    if not found:
        lines.append("  no shimmy mode crosses the imaginary axis in this range")
    else:
        lines.append("     V [m/s]        f [Hz]   mode        direction       l1          onset")
        for c in found:
            l1v = "" if c.first_lyapunov is None else f"{c.first_lyapunov:+.3e}"
            lines.append(f"  {c.speed:14.8f}  {c.frequency_hz:7.3f}   {c.label:10s}  {c.direction:14s}  {l1v:10s}  "
                         f"{c.criticality or ''}")
    emit(payload, json_out, "\n".join(lines))


def _diagram_text(title: str, curves: list, double: list, names: tuple[str, str]) -> list[str]:
    lines = [title]
    if not curves:
        lines.append("  no Hopf curve in the box")
    for i, c in enumerate(curves):
        x0, x1 = c.points[:, 0].min(), c.points[:, 0].max()
        y0, y1 = c.points[:, 1].min(), c.points[:, 1].max()
        lines.append(f"  curve {i}: {c.label:9s} {'closed' if c.closed else 'open  '}  {len(c.points):4d} points  "
                     f"{names[0]} {_fmt_value(names[0], x0)}..{_fmt_value(names[0], x1)}, "
                     f"{names[1]} {_fmt_value(names[1], y0)}..{_fmt_value(names[1], y1)}, "
                     f"f {c.frequency_hz.min():.3f}..{c.frequency_hz.max():.3f} Hz, "
                     f"torsional over {100 * c.torsional_arc_fraction:.0f} % of its length")
    for d in double:
        lines.append(f"  double Hopf at {names[0]} = {_fmt_value(names[0], d.point[0])}, "
                     f"{names[1]} = {_fmt_value(names[1], d.point[1])} "
                     f"(f = {d.omega[0] / (2 * math.pi):.3f} and {d.omega[1] / (2 * math.pi):.3f} Hz)")
    return lines


@app.command()
def hopf(
    gear: opt.Gear = "paper-nlg",
    variant: opt.Variant = None,
    x: XAxisOption = "speed:2:200",
    y: YAxisOption = "load:10000:600000",
    speed: FixedSpeedOption = None,
    load: FixedLoadOption = None,
    strut_outer_length: FixedStrutOuterLengthOption = None,
    max_step: float = typer.Option(0.01, "--max-step", help="Resolution: largest chord between curve points, "
                                                            "as a fraction of the box."),
    scan: int = typer.Option(31, help="Nodes per axis of the seeding scan."),
    set_: opt.Set = None,
    json_out: opt.Json = False,
    png: Path = typer.Option(None, "--png", help="Write the picture (curves on the stability map) as PNG."),
    svg: Path = typer.Option(None, "--svg", help="Write the picture as SVG."),
) -> None:
    """Two-parameter Hopf curves and double-Hopf points in a box, by pseudo-arclength continuation."""
    from calibration.hopf import hopf_curves
    from calibration.maps import stability_map

    ax, ay = _plane_axes(x, y)
    if not 0 < max_step <= 0.25:
        fail(f"--max-step {max_step:g}: expected a box fraction in (0, 0.25]")
    if scan < 3:
        fail(f"--scan {scan}: expected at least 3")
    g, extra = gear_and_overrides(gear, set_, variant)
    cond = _conditions(speed, load, strut_outer_length, extra, (ax[0], ay[0]), set_)
    diagram = hopf_curves(g, ax, ay, variant=variant, max_step=max_step, scan=scan, **cond)
    if png is not None or svg is not None:
        from service.plots.maps import plot_stability_map

        smap = stability_map(g, ax, ay, nx=161, ny=161, curves=False, variant=variant, **cond)
        smap = type(smap)(smap.names, smap.x, smap.y, smap.classification, smap.least_damping,
                          smap.least_damped_frequency_hz, diagram, smap.gear, smap.variant, smap.fixed)
        plot_stability_map(smap, png=png, svg=svg)
    title = (f"{g.name} [{diagram.variant}]: Hopf curves, {ax[0]} x {ay[0]}"
             f" ({diagram.stats['points']} points in {diagram.stats['seconds']:.2f} s)")
    emit(diagram.to_dict(), json_out, "\n".join(_diagram_text(title, diagram.curves, diagram.double_hopf,
                                                               diagram.names)))


@app.command("map")
def map_cmd(
    gear: opt.Gear = "paper-nlg",
    variant: opt.Variant = None,
    x: XAxisOption = "speed:2:200",
    y: YAxisOption = "load:10000:600000",
    nx: int = typer.Option(121, "--nx", help="Grid nodes along x."),
    ny: int = typer.Option(121, "--ny", help="Grid nodes along y."),
    speed: FixedSpeedOption = None,
    load: FixedLoadOption = None,
    strut_outer_length: FixedStrutOuterLengthOption = None,
    curves: bool = typer.Option(True, "--curves/--no-curves", help="Also compute the Hopf curves."),
    set_: opt.Set = None,
    json_out: opt.Json = False,
    png: Path = typer.Option(None, "--png", help="Write the map picture as PNG."),
    svg: Path = typer.Option(None, "--svg", help="Write the map picture as SVG."),
) -> None:
    """Stability map: stable / torsional / lateral / both on a grid, with Hopf curves and double-Hopf points."""
    from calibration.maps import CLASSES, stability_map

    ax, ay = _plane_axes(x, y)
    if nx < 2 or ny < 2 or nx * ny > 4_000_000:
        fail(f"--nx {nx} --ny {ny}: expected at least 2 nodes per axis and at most 4,000,000 in all")
    g, extra = gear_and_overrides(gear, set_, variant)
    cond = _conditions(speed, load, strut_outer_length, extra, (ax[0], ay[0]), set_)
    smap = stability_map(g, ax, ay, nx=nx, ny=ny, curves=curves, variant=variant, **cond)
    if png is not None or svg is not None:
        from service.plots.maps import plot_stability_map

        plot_stability_map(smap, png=png, svg=svg)
    lines = [f"{g.name} [{smap.variant}]: stability map {ax[0]} x {ay[0]} on {nx} x {ny} nodes"]
    lines += [f"  {CLASSES[k]:17s} {100 * smap.fraction(k):6.2f} % of the box" for k in CLASSES]
    if smap.diagram is not None:
        lines += _diagram_text("  Hopf curves:", smap.diagram.curves, smap.diagram.double_hopf, smap.names)[1:]
    emit(smap.to_dict(), json_out, "\n".join(lines))

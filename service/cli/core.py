"""Science-core commands: strut stiffness, modes, and the stability summary."""

from __future__ import annotations

import typer

from calibration.gear import strut_stiffness
from calibration.model import model_parameters
from calibration.stability import modes as compute_modes
from service.cli import options as opt
from service.cli.app import app, emit, gear_and_overrides


@app.command()
def stiffness(
    gear: opt.Gear = "paper-nlg",
    strut_outer_length: opt.StrutOuterLength = None,
    json_out: opt.Json = False,
) -> None:
    """Strut stiffness K_phi, K_theta at an outer-cylinder length (Eqs. 19-20)."""
    g, _ = gear_and_overrides(gear, None, None)
    length = g.params["L1"] if strut_outer_length is None else strut_outer_length
    if not length > 0:
        from service.cli.app import fail

        fail(f"--strut-outer-length {length}: expected a length > 0 m")
    k_phi, k_theta = strut_stiffness(g, length)
    payload = {"strut_outer_length": length, "k_phi": float(k_phi), "k_theta": float(k_theta)}
    emit(payload, json_out, f"{g.name}: L1 = {length:g} m\n"
                            f"  K_phi   = {float(k_phi):,.1f} N/m (used as N m/rad)   Eq. (19)\n"
                            f"  K_theta = {float(k_theta):,.1f} N m/rad              Eq. (20)")


def _format_modes(title: str, result: dict) -> str:
    lines = [title, f"  verdict: {'STABLE' if result['stable'] else 'UNSTABLE'} (straight rolling)"]
    lines.append("  shimmy modes:  f [Hz]   damping ratio   torsional fraction   label")
    for m in result["modes"]:
        flag = "  <- unstable" if m["eigenvalue"][0] > 0 else ""
        lines.append(f"               {m['frequency_hz']:7.3f}   {m['damping_ratio']:+13.5f}   "
                     f"{m['torsional_fraction']:18.3f}   {m['label']}{flag}")
    lines.append("  eigenvalues [1/s]: " + ", ".join(f"{re:+.4g}{im:+.4g}j" for re, im in result["eigenvalues"]))
    return "\n".join(lines)


@app.command()
def modes(
    gear: opt.Gear = "paper-nlg",
    variant: opt.Variant = None,
    speed: opt.Speed = None,
    load: opt.Load = None,
    strut_outer_length: opt.StrutOuterLength = None,
    set_: opt.Set = None,
    json_out: opt.Json = False,
) -> None:
    """Eigenvalues, shimmy modes and the stability verdict at straight rolling (MODEL.md section 7)."""
    g, extra = gear_and_overrides(gear, set_, variant)
    params = model_parameters(g, speed=speed, load=load, strut_outer_length=strut_outer_length, variant=variant,
                              **extra)
    result = compute_modes(params).point()
    v = params["V"].item()
    fz = params["F_z"].item()
    length = g.params["L1"] if strut_outer_length is None else strut_outer_length
    title = (f"{g.name} [{variant or g.variant}]: V = {v:g} m/s, F_z = {fz:g} N, L1 = {length:g} m")
    emit(result, json_out, _format_modes(title, result))


@app.command("paper-check")
def paper_check(
    gear: opt.Gear = "paper-nlg",
) -> None:
    """Stability summary of a bundled gear at the paper's check points (V [m/s], F_z [N], L1 [m]): the verdict and
    the least-damped mode at each."""
    from calibration.gear import bundled_gears

    g, _ = gear_and_overrides(gear, None, None)
    typer.echo(f"shimmylab -- bundled gears: {', '.join(bundled_gears())}")
    typer.echo(f"{g.name}: {g.description}\n")
    points = [(50.0, 50e3, 1.688), (50.0, 70e3, 1.688), (50.0, 100e3, 1.688), (50.0, 200e3, 1.688),
              (148.0, 160e3, 1.6), (148.0, 160e3, 1.3), (100.0, 160e3, 1.4), (200.0, 160e3, 1.3)]
    import numpy as np

    V, F, L = (np.array(c) for c in zip(*points, strict=True))
    m = compute_modes(model_parameters(g, speed=V, load=F, strut_outer_length=L))
    typer.echo("   V [m/s]   F_z [kN]   L1 [m]   verdict    least-damped mode")
    for i, (v, f, length) in enumerate(points):
        j = int(np.nanargmin(m.damping_ratio[i]))
        from calibration.stability import LABELS

        typer.echo(f"   {v:7.1f}   {f / 1e3:8.1f}   {length:6.3f}   {'stable  ' if m.stable[i] else 'UNSTABLE'}   "
                   f"{LABELS[int(m.label[i, j])]:9s} {m.frequency_hz[i, j]:6.2f} Hz, "
                   f"zeta = {m.damping_ratio[i, j]:+.4f}")

"""``shimmylab limit-cycles``: the limit-cycle branches of the model past the shimmy boundary.

Every branch of periodic orbits born at a Hopf point in a speed range (:func:`calibration.cycles.limit_cycles`):
per orbit the speed [m/s], frequency [Hz], amplitudes of theta and phi [mrad] and of the vibrometer velocity
z_m phi' [mm/s], stability; the folds of cycles and the hysteresis interval of a subcritical Hopf point; where
and why each branch stopped. ``--png`` writes the bifurcation diagram. The gear file's (nominal) coefficients, or
with ``--calibration`` a stored calibration's, whose covariance gives every orbit the standard deviation of its
amplitudes (:func:`calibration.cycles.branch_band`), printed beside them and shaded in the PNG (not near a Hopf
point or a fold, where the linearised band does not hold); ``--calibration`` takes the calibration's stored gear,
coefficients and variant as they are, so it refuses ``--set`` and a differing ``--variant``.
"""

from __future__ import annotations

import math
from pathlib import Path

import typer

from service.cli import options as opt
from service.cli.analysis import _conditions, _range
from service.cli.app import app, emit, fail, gear_and_overrides
from service.cli.data import URL_HELP, stored_calibration


@app.command("limit-cycles")
def limit_cycles_cmd(
    gear: opt.Gear = "paper-nlg",
    variant: opt.Variant = None,
    load: opt.Load = None,
    strut_outer_length: opt.StrutOuterLength = None,
    speed_range: str = typer.Option("2:120", "--speed-range", help="Speeds of the branches, LO:HI [m/s], LO > 0."),
    points: int = typer.Option(100, help="Orbits per branch at most."),
    z_m: float = typer.Option(None, "--z-m", help="Vibrometer spot below the clamp [m] for the velocity amplitude; "
                              "default the gear's [bench] z_m."),
    every: int = typer.Option(10, help="Print every N-th orbit of a branch (the last one always)."),
    set_: opt.Set = None,
    extrapolate: bool = typer.Option(False, "--extrapolate", help="Compute even outside the gear's envelope (the "
                                     "answer is marked extrapolated); default: refused, as the REST API does."),
    png: Path = typer.Option(None, "--png", help="Write the bifurcation diagram (theta amplitude) to this PNG."),
    calibration: str = typer.Option(None, "--calibration", help="'latest' or a calibration id of the gear: its "
                                    "fitted coefficients and variant, and the band of every orbit's amplitudes from "
                                    "its covariance; default the gear file's coefficients, no band."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: bool = typer.Option(False, "--json", help="Machine-readable output (every orbit)."),
) -> None:
    """Limit-cycle branches from every Hopf point in the speed range: amplitude, frequency, stability, folds and
    the hysteresis speed (orthogonal collocation with pseudo-arclength continuation, Floquet multipliers).

    The speed range and the conditions are checked against the gear's envelope and the model's physical domain
    first, as by the REST API (outside the envelope only with --extrapolate)."""
    from calibration.cycles import limit_cycles
    from service.conditions import check_condition

    lo, hi = _range(speed_range, "--speed-range")
    if lo <= 0:
        fail(f"--speed-range {speed_range!r}: speeds must be > 0 m/s (the model is singular at V = 0)")
    if not 2 <= points <= 10000:
        fail(f"--points {points}: expected 2..10000")
    if every < 1:
        fail(f"--every {every}: expected >= 1")
    if z_m is not None and not (math.isfinite(z_m) and z_m > 0):
        fail(f"--z-m {z_m}: expected a finite distance > 0 m")
    if png is not None and not png.parent.is_dir():     # before the branches are computed
        fail(f"--png {str(png)!r}: the directory {str(png.parent)!r} does not exist")
    if calibration is not None and set_:
        fail("--set cannot be combined with --calibration: the calibration's stored gear and fitted coefficients "
             "are used as they are, and the band belongs to them (drop --set, or drop --calibration for the gear "
             "file's coefficients)")
    g, extra = gear_and_overrides(gear, set_, variant)
    cond = _conditions(None, load, strut_outer_length, extra, ("speed",), set_)
    extrapolated = check_condition(g, {**cond, "speed": [lo, hi]}, extrapolate=extrapolate, option="--extrapolate")
    cal = None
    if calibration is not None:
        cal, g, _ = stored_calibration(calibration, gear, url)
        if variant is not None and variant != cal.variant:
            fail(f"--variant {variant} differs from the variant {cal.variant} of calibration {calibration}: its "
                 "coefficients and band belong to that model (drop --variant)")
        variant = cal.variant
    from calibration.bench import calibrated_overrides

    over = calibrated_overrides(cal.values()) if cal is not None else {}
    diagram = limit_cycles(g, (lo, hi), variant=variant, z_m=z_m, max_points=points, keep_orbits=cal is not None,
                           **cond, **over)
    bands = None
    if cal is not None:
        from dataclasses import replace

        from calibration.cycles import branch_band

        bands = branch_band(g, cal, diagram, **cond)
        diagram = replace(diagram, branches=[replace(b, _orbits=[]) for b in diagram.branches])
    source = f"calibration {calibration}" if cal is not None else "nominal coefficients"
    lines = [f"{g.name} [{variant or g.variant}] ({source}): limit cycles in {lo:g}..{hi:g} m/s"
             + (" -- EXTRAPOLATED outside the gear's envelope" if extrapolated else "")]
    for i, b in enumerate(diagram.branches):
        h = b.hopf
        lines.append(f"  branch from the {h.label} Hopf point at {h.parameter:.6f} m/s "
                     f"({h.omega / 6.283185307179586:.3f} Hz, l1 = {h.l1:+.3e}, {h.criticality}): "
                     f"{len(b.points)} orbits, stopped: {b.stop_message}")
        vel = "velocity" in b.outputs
        band = bands[i] if bands is not None else None
        lines.append("       V [m/s]    f [Hz]  theta [mrad]  phi [mrad]" + ("  v [mm/s]" if vel else "") + "  stable"
                     + ("  std theta [mrad]  std phi [mrad]" + ("  std v [mm/s]" if vel else "") if band else ""))
        for k, pt in enumerate(b.points):
            if k % every and k != len(b.points) - 1:
                continue
            a = pt.amplitudes
            line = (f"    {pt.parameter:10.4f}  {1 / pt.period:8.4f}  {1e3 * a['theta']:12.4f}  "
                    f"{1e3 * a['phi']:10.4f}" + (f"  {1e3 * a['velocity']:8.3f}" if vel else "")
                    + f"  {'yes' if pt.stable else 'no':>6s}")
            if band:
                sd = (band["points"][k] or {}).get("amplitude_std")
                line += (f"  {1e3 * sd['theta']:16.4f}  {1e3 * sd['phi']:14.4f}"
                         + (f"  {1e3 * sd['velocity']:12.3f}" if vel else "")) if sd else "  (no band)"
            lines.append(line)
        if band and band["note"]:
            lines.append(f"    band: {band['note']}")
        for e in b.events:
            lines.append(f"    {e.kind.replace('_', ' ')} at {e.parameter:.6f} m/s "
                         f"(theta {1e3 * e.point.amplitudes['theta']:.4f} mrad)")
        if b.hysteresis is not None:
            lines.append(f"    hysteresis interval [{b.hysteresis[0]:.6f}, {b.hysteresis[1]:.6f}] m/s: shimmy once "
                         f"started persists across the Hopf point up to the fold")
    if png is not None:
        from service.plots.calibration import figure_bytes
        from service.plots.cycles import plot_limit_cycles

        try:
            fig = plot_limit_cycles(diagram, "theta", title=f"{g.name} ({source}): limit cycles", band=bands)
            png.write_bytes(figure_bytes(fig, "png"))
        except OSError as exc:
            fail(f"--png {str(png)!r}: cannot write the diagram ({exc.strerror or exc})")
        lines.append(f"diagram written to {png}")
    doc = diagram.to_dict()
    for k, b in enumerate(doc["branches"]):
        for j, pt in enumerate(b["points"]):
            q = bands[k]["points"][j] if bands is not None else None
            pt.update(q or {"amplitude_std": None, "period_std": None, "frequency_std": None})
    doc.update(extrapolated=extrapolated, calibration=calibration or "nominal",
               band_notes=[bd["note"] for bd in bands] if bands is not None else None)
    emit(doc, json_out, "\n".join(lines))

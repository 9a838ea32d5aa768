"""``shimmylab simulate``: a nonlinear time history, its outcome, spectra and convergence."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import typer

from calibration.model import STATE, model_parameters
from calibration.stability import modes as compute_modes
from service.cli import options as opt
from service.cli.app import app, emit, fail, gear_and_overrides
from service.common import finite_or_none

_UNITS = ("rad", "rad/s", "rad", "rad/s", "m", "m")


def _parse_x0(text: str | None) -> tuple[float, ...]:
    from calibration.simulate import DEFAULT_X0

    if text is None:
        return DEFAULT_X0
    try:
        values = tuple(float(v) for v in text.replace(";", ",").split(","))
    except ValueError:
        fail(f"--x0 {text!r}: expected six numbers a,b,c,d,e,f (theta [rad], theta_dot [rad/s], phi [rad], "
             "phi_dot [rad/s], Delta_L [m], Delta_R [m])")
    if len(values) != 6 or not all(math.isfinite(v) for v in values):
        fail(f"--x0 {text!r}: expected six finite numbers (theta, theta_dot, phi, phi_dot, Delta_L, Delta_R), "
             f"got {len(values)}")
    return values


def write_history_csv(path: Path, t: np.ndarray, x: np.ndarray) -> None:
    """Write a time history as CSV: ``t [s]`` and the six states in SI units (17 significant digits)."""
    header = ",".join(["t [s]", *(f"{n} [{u}]" for n, u in zip(STATE, _UNITS, strict=True))])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savetxt(path, np.column_stack([t, x]), fmt="%.17g", delimiter=",", header=header, comments="")


@app.command()
def simulate(
    gear: opt.Gear = "paper-nlg",
    variant: opt.Variant = None,
    speed: opt.Speed = None,
    load: opt.Load = None,
    strut_outer_length: opt.StrutOuterLength = None,
    duration: float = typer.Option(10.0, help="Simulated time [s]."),
    x0: str = typer.Option(None, "--x0", help="Initial state a,b,c,d,e,f = theta [rad], theta_dot [rad/s], "
                                              "phi [rad], phi_dot [rad/s], Delta_L [m], Delta_R [m]; default "
                                              "the paper's 0,0,0,0,0.01,0.01."),
    step: float = typer.Option(None, help="ETD2 step [s]; default min(0.5 ms, 0.4/max|eigenvalue|), shortened "
                                          "to divide the duration."),
    transient: float = typer.Option(None, help="Time discarded before classifying the motion [s]; default half "
                                               "the duration."),
    set_: opt.Set = None,
    csv: Path = typer.Option(None, "--csv", help="Write the time history (t and the six states, SI) as CSV."),
    png: Path = typer.Option(None, "--png", help="Write the time-history picture (with spectra) as PNG."),
    svg: Path = typer.Option(None, "--svg", help="Write the time-history picture (with spectra) as SVG."),
    json_out: opt.Json = False,
) -> None:
    """Nonlinear time history (ETD2): converging / diverging / limit cycle, per-DOF amplitude and frequency,
    spectral peaks of each DOF and the convergence time of theta."""
    from calibration.simulate import DOFS, classify, convergence, spectra
    from calibration.simulate import simulate as run_simulation

    if not (math.isfinite(duration) and duration > 0):
        fail(f"--duration {duration}: expected a simulated time > 0 s")
    if step is not None and not (math.isfinite(step) and 0 < step <= duration):
        fail(f"--step {step}: expected a time step > 0 s and at most the duration")
    if transient is not None and not (0 <= transient < duration):
        fail(f"--transient {transient}: expected 0 <= transient < duration = {duration} s")
    initial = _parse_x0(x0)
    g, extra = gear_and_overrides(gear, set_, variant)
    history = run_simulation(g, duration, initial, step, speed=speed, load=load,
                             strut_outer_length=strut_outer_length, variant=variant, **extra)
    osc = classify(history, transient=transient)
    spec = spectra(history) if history.t.size >= 16 else None
    conv = convergence(history, "theta")
    lin = compute_modes(model_parameters(g, speed=speed, load=load, strut_outer_length=strut_outer_length,
                                         variant=variant, **extra)).point()
    cond = history.condition
    payload = {
        "gear": history.gear, "variant": history.variant,
        "condition": {"speed": cond["speed"], "load": cond["load"], "strut_outer_length": cond["strut_outer_length"]},
        "x0": list(history.x0), "duration": history.duration, "step": history.step, "completed": history.completed,
        "linear": {"stable": lin["stable"], "max_real": max(e[0] for e in lin["eigenvalues"]),
                   "modes": lin["modes"]},
        **osc.to_dict(),
        "spectral_peaks": spec.to_dict() if spec is not None else {},
        "convergence": conv.to_dict(),
    }
    if csv is not None:
        write_history_csv(csv, history.t, history.x)
    for path in (png, svg):
        if path is not None:
            from service.plots.timehistory import plot_time_histories, save_figure

            save_figure(plot_time_histories(history, spectrum=True), path)
    lines = [f"{history.gear} [{history.variant}]: V = {cond['speed']:g} m/s, F_z = {cond['load']:g} N, "
             f"L1 = {cond['strut_outer_length']:g} m; {history.duration:g} s, ETD2 h = {history.step * 1e3:.3g} ms"
             + ("" if history.completed else f" (STOPPED at t = {history.t[-1]:.3g} s: diverged)"),
             f"  linearisation at straight rolling: {'stable' if lin['stable'] else 'UNSTABLE'} "
             f"(max Re lambda = {payload['linear']['max_real']:+.4g} 1/s)",
             f"  outcome after t = {osc.window[0]:.3g} s: {osc.outcome.upper()} ({osc.reason})",
             "  DOF        amplitude        frequency [Hz]   spectral peaks [Hz]"]
    for name in DOFS:
        d = osc.dofs[name]
        unit = "rad" if name in ("theta", "phi") else "m"
        peaks = ", ".join(f"{p.frequency_hz:.3f}" for p in spec.peaks[name]) if spec is not None else ""
        amp = f"{d.amplitude:.4e} {unit}" if finite_or_none(d.amplitude) is not None else "-"
        fq = f"{d.frequency_hz:9.4f}" if finite_or_none(d.frequency_hz) is not None else "        -"
        lines.append(f"  {name:8s} {amp:>16s}   {fq}        {peaks}")
    if conv.converged:
        lines.append(f"  theta envelope below {conv.fraction:.0%} of its maximum after {conv.convergence_time:.3f} s; "
                     f"envelope decay rate {conv.decay_rate:.4f} 1/s")
    elif finite_or_none(conv.decay_rate) is not None:
        lines.append(f"  theta envelope not below {conv.fraction:.0%} of its maximum within the record; "
                     f"envelope decay rate {conv.decay_rate:+.4f} 1/s")
    for label, path in (("csv", csv), ("png", png), ("svg", svg)):
        if path is not None:
            lines.append(f"  wrote {label}: {path}")
    emit(payload, json_out, "\n".join(lines))

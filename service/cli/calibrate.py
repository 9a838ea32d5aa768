"""Calibration commands: calibrate, calibrations, predict, compare-variants."""

from __future__ import annotations

import sys
from typing import Any

import typer

from service.cli import options as opt
from service.cli.app import app, emit, fail
from service.cli.data import URL_HELP, open_engine, stored_calibration


def _request(gear: str, runs: str, vary: str, variant: str, method: str, global_start: bool, posterior: bool,
             steps: int, seed: int, no_zeta: bool, features: str = "") -> Any:
    from pydantic import ValidationError

    from calibration.gear import load_gear
    from service.calibrations import CalibrationRequest

    load_gear(gear)  # a clear error for an unknown gear
    try:
        ids = None if runs == "all" else [int(x) for x in runs.split(",") if x.strip()]
    except ValueError:
        fail(f"--runs {runs!r}: expected 'all' or comma-separated run ids, e.g. 1,2,5")
    names = [v.strip() for v in vary.split(",") if v.strip()]
    feats = [v.strip() for v in features.split(",") if v.strip()]
    try:
        return CalibrationRequest(gear=gear, runs=ids, vary=names or None, features=feats or None, variant=variant,
                                  method=method, global_start=global_start, posterior=posterior,
                                  posterior_steps=steps, seed=seed, use_zeta=not no_zeta)
    except ValidationError as exc:
        err = exc.errors()[0]
        name = str(err["loc"][0]) if err["loc"] else ""
        fail(f"--{ {'posterior_steps': 'steps'}.get(name, name)} {err.get('input')!r}: {err['msg']}")


class _Progress:
    """Evaluations and chi-square on stderr, on one line."""

    def __init__(self, prefix: str = "") -> None:
        self.prefix = prefix
        self.tty = sys.stderr.isatty()

    def __call__(self, n: int, chi2: float) -> None:
        msg = f"\r{self.prefix}calibrating: {n} forward-model evaluations, chi-square {chi2:.4g}   "
        if self.tty:
            sys.stderr.write(msg)
        elif n < 10 or n % 10 == 0:   # a log: the first ten (an analytic-Jacobian fit takes 5-30), then every 10th
            sys.stderr.write(msg.strip("\r") + "\n")
        sys.stderr.flush()

    def done(self) -> None:
        if self.tty:
            sys.stderr.write("\n")


def _format_calibration(s: dict) -> str:
    lines = [f"calibration {s['id']} of {s['gear']} [{s['variant']}]: {s['status']} "
             f"({len(s['runs'])} runs, {s['method']}, {s['wall_time']:.1f} s)"]
    if s["status"] == "succeeded":
        for name, p in s["parameters"].items():
            se = p["stderr"]
            rel = f" ({100 * se / p['value']:.1f} %)" if se and p["value"] else ""
            lines.append(f"  {name:10s} = {p['value']:.5g} +- {se:.2g}{rel}" if se is not None else
                         f"  {name:10s} = {p['value']:.5g} (no standard error)")
        jac = f" and {s['njev']} Jacobians" if s.get("njev") else ""
        lines.append(f"  reduced chi-square {s['redchi']:.3f}, AIC {s['aic']:.2f}, BIC {s['bic']:.2f}, "
                     f"{s['nfev']} evaluations{jac}")
        if s.get("fit_statistics"):
            lines.append(f"  {s['fit_statistics']['statement']}")
    if s.get("error"):
        lines.append(f"  error: {s['error']}")
    for w in s["warnings"]:
        lines.append(f"  warning: {w}")
    return "\n".join(lines)


@app.command()
def calibrate(
    gear: opt.Gear = "bench-uav",
    runs: str = typer.Option("all", help="'all' (every stored run of the gear) or run ids, e.g. 1,2,5."),
    vary: str = typer.Option("", help="Parameters to fit: k_lambda, c_theta, C_phi, q or any gear-file key, "
                             "comma-separated; default every coefficient the features used identify (k_lambda, "
                             "c_theta, q from the main features, plus C_phi with bending features)."),
    features: str = typer.Option("", help="Features to fit, comma-separated: groups main, bending, torsion or names "
                                 "such as bending.frequency; default every feature the stored channels hold."),
    variant: str = typer.Option("paper", help="Model variant."),
    method: str = typer.Option("least_squares", help="least_squares or leastsq."),
    global_start: bool = typer.Option(False, "--global", help="Differential-evolution start inside the bounds."),
    posterior: bool = typer.Option(False, "--posterior", help="Sample the posterior with emcee (progress bar)."),
    steps: int = typer.Option(300, help="emcee steps per walker (with --posterior)."),
    seed: int = typer.Option(0, help="Seed of the global start and the sampler."),
    no_zeta: bool = typer.Option(False, "--no-zeta", help="Fit f_d and A_d only (leave out zeta_d)."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Fit tyre and damping coefficients to the stored bench features; persist the calibration."""
    from service.calibrations import get_calibration, run_calibration, summary
    from service.db import session_scope

    req = _request(gear, runs, vary, variant, method, global_start, posterior, steps, seed, no_zeta, features)
    engine = open_engine(url)
    progress = _Progress()
    try:
        cid = run_calibration(engine, req, progress)
    except LookupError as exc:
        fail(str(exc))
    finally:
        progress.done()
    with session_scope(engine) as session:
        s = summary(get_calibration(session, cid))
    payload = {"id": s["id"], "status": s["status"], "parameters": s["parameters"], "redchi": s["redchi"],
               "aic": s["aic"], "bic": s["bic"], "warnings": s["warnings"], "error": s["error"], "runs": s["runs"]}
    emit(payload, json_out, _format_calibration(s))
    if s["status"] == "failed":
        raise typer.Exit(1)


@app.command()
def calibrations(
    gear: str = typer.Option(None, help="Only this gear."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """List the stored calibrations, newest first."""
    from sqlalchemy import select
    from sqlalchemy.orm import selectinload

    from service import tables
    from service.calibrations import summary
    from service.db import session_scope

    engine = open_engine(url)
    with session_scope(engine) as session:
        q = select(tables.Calibration).options(selectinload(tables.Calibration.runs)).order_by(
            tables.Calibration.id.desc())
        if gear:
            q = q.where(tables.Calibration.gear_name == gear)
        rows = [summary(r) for r in session.scalars(q)]
    if json_out:
        emit(rows, True, "")
        return
    if not rows:
        typer.echo("no calibrations yet: run `shimmylab calibrate`")
        return
    typer.echo("   id  gear        variant   status     runs  red.chi2  parameters")
    for s in rows:
        params = ", ".join(f"{k}={v['value']:.4g}" for k, v in s["parameters"].items())
        red = f"{s['redchi']:8.3f}" if s["redchi"] is not None else "       -"
        typer.echo(f"{s['id']:5d}  {s['gear']:10s}  {s['variant']:8s}  {s['status']:9s}  {len(s['runs']):4d}  "
                   f"{red}  {params}")


@app.command()
def predict(
    gear: opt.Gear = "bench-uav",
    strut_outer_length: float = typer.Option(..., "--strut-outer-length", help="Strut outer-cylinder length L1 [m]."),
    speed: float = typer.Option(..., help="Speed V [m/s], > 0."),
    load: float = typer.Option(None, help="Total vertical load F_z [N]; default the gear's."),
    pressure: float = typer.Option(None, help="Tyre pressure ratio, both tyres [-]; default the gear's."),
    calibration: str = typer.Option("latest", help="'latest' or a calibration id."),
    speed_range: str = typer.Option(None, help="LO:HI speeds searched for critical speeds [m/s]; "
                                    "default 0.25x to 4x --speed."),
    uncertainty: str = typer.Option("linearised", help="linearised or samples."),
    extrapolate: bool = typer.Option(False, "--extrapolate", help="Predict even outside the gear's envelope (the "
                                     "answer is marked extrapolated); default: refused, as the REST API does."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Stability, modes, critical speeds and bench features at a (new) strut length, with uncertainty.

    The condition is checked against the gear's envelope and the model's physical domain first, as by the REST
    API (outside the envelope only with --extrapolate)."""
    from calibration.predict import Condition
    from calibration.predict import predict as run_predict
    from service.conditions import check_condition

    if not speed > 0 or not strut_outer_length > 0:
        fail("--speed and --strut-outer-length must be > 0")
    rng = None
    if speed_range:
        try:
            lo, hi = (float(x) for x in speed_range.split(":"))
        except ValueError:
            fail(f"--speed-range {speed_range!r}: expected LO:HI in m/s, e.g. 1:40")
        if not 0 < lo < hi:
            fail("--speed-range: expected 0 < LO < HI")
        rng = (lo, hi)
    cal, g, cid = stored_calibration(calibration, gear, url)
    extrapolated = check_condition(g, {"strut_outer_length": strut_outer_length, "speed": speed, "load": load,
                                       "p_L": pressure, "p_R": pressure}, extrapolate=extrapolate,
                                   searched=rng or (), option="--extrapolate")
    out = run_predict(g, cal, Condition(strut_outer_length, speed, load, pressure, pressure), speed_range=rng,
                      uncertainty=uncertainty)
    out = {"calibration_id": cid, "extrapolated": extrapolated, **out}
    emit(out, json_out, _format_prediction(g.name, strut_outer_length, speed, out))


def _format_prediction(gear: str, strut_outer_length: float, speed: float, out: dict) -> str:
    outside = " -- EXTRAPOLATED outside the gear's envelope" if out.get("extrapolated") else ""
    lines = [f"{gear}, L1 = {strut_outer_length:g} m, V = {speed:g} m/s (calibration {out['calibration_id']})"
             f"{outside}:",
             f"  {'STABLE' if out['stable'] else 'UNSTABLE'}; probability of stability "
             f"{100 * out['probability_stable']:.1f} % ({out['n_samples']} samples)"]
    for m in out["modes"]:
        lines.append(f"  mode {m['label']:9s} {m['frequency_hz']:8.3f} Hz, damping ratio {m['damping_ratio']:+.4f}")
    lo, hi = out["speed_range"]
    if not out["critical_speeds"]:
        lines.append(f"  no critical speed in {lo:g}-{hi:g} m/s")
    for c in out["critical_speeds"]:
        ci = c.get("ci95")
        band = f", 95 % [{ci[0]:.3f}, {ci[1]:.3f}]" if ci else ""
        std = f" +- {c['std']:.3f}" if c.get("std") is not None else ""
        lines.append(f"  critical speed {c['speed']:.3f}{std} m/s{band} ({c['label']}, {c['direction']})")
    p = out.get("predicted")
    if p:
        fs = f" +- {p['frequency_std']:.3f}" if p["frequency_std"] is not None else ""
        a_s = f" +- {p['amplitude_std']:.2e}" if p["amplitude_std"] is not None else ""
        lines.append(f"  predicted bench features: f_d = {p['frequency_hz']:.3f}{fs} Hz, "
                     f"A_d = {p['amplitude']:.3e}{a_s} m/s")
    return "\n".join(lines)


@app.command("compare-variants")
def compare_variants_cmd(
    gear: opt.Gear = "bench-uav",
    variants: str = typer.Option("paper,physical", help="Variants to compare, comma-separated."),
    runs: str = typer.Option("all", help="'all' or run ids."),
    vary: str = typer.Option("k_lambda,c_theta,q", help="Parameters to fit."),
    url: str = typer.Option(None, "--url", help=URL_HELP),
    json_out: opt.Json = False,
) -> None:
    """Which reading of the paper do the data support? The same runs calibrated under each variant."""
    from service.calibrations import compare_variants

    names = [v.strip() for v in variants.split(",") if v.strip()]
    req = _request(gear, runs, vary, names[0] if names else "paper", "least_squares", False, False, 300, 0, False)
    engine = open_engine(url)

    def progress(v: str, n: int, chi2: float) -> None:
        sys.stderr.write(f"\r[{v}] {n} evaluations, chi-square {chi2:.4g}   ")
        sys.stderr.flush()

    rows = compare_variants(engine, req, names, progress)
    sys.stderr.write("\n")
    if json_out:
        emit({"fits": rows}, True, "")
        return
    typer.echo(f"{gear}: the same {len(rows[0]['runs'])} runs under each variant (best first)")
    typer.echo("  variant    status     chi2      red.chi2   AIC       dAIC     BIC       dBIC    calibration")
    for r in rows:
        if r["status"] != "succeeded":
            typer.echo(f"  {r['variant']:9s}  {r['status']:9s}  {r['error']}")
            continue
        typer.echo(f"  {r['variant']:9s}  {r['status']:9s}  {r['chisqr']:8.2f}  {r['redchi']:8.3f}  {r['aic']:8.2f}  "
                   f"{r['delta_aic']:7.2f}  {r['bic']:8.2f}  {r['delta_bic']:7.2f}  {r['id']}")

"""``shimmylab bench synth``: regenerate the synthetic bench dataset (BENCH.md section 7)."""

from __future__ import annotations

import math
import sys
import time
from pathlib import Path

import typer

from calibration.artefacts import Artefacts
from calibration.errors import ConditionError
from service.bench_data import (
    DEFAULT_DURATION,
    DEFAULT_FS,
    DEFAULT_SEED,
    PSV_RIM_RADIUS,
    SCAN_NODES,
    SCAN_SEED,
    write_bench_dataset,
    write_scan_dataset,
)
from service.cli.app import app, emit, fail

bench_app = typer.Typer(name="bench", help="Flywheel-bench data: the synthetic dataset with a known truth.",
                        no_args_is_help=True, rich_markup_mode=None)
app.add_typer(bench_app, name="bench")


def _floats(text: str, option: str) -> tuple[float, ...]:
    try:
        return tuple(float(v) for v in text.split(",") if v.strip())
    except ValueError:
        fail(f"{option} {text!r}: expected comma-separated numbers")
        raise  # pragma: no cover (fail exits)


@bench_app.command("synth")
def synth(
    out: Path = typer.Option(..., "--out", help="Output directory (created; files of the same names replaced)."),
    seed: int | None = typer.Option(None, help="Base seed; run seeds derive from it (see manifest.json). Default "
                                               f"{DEFAULT_SEED} (single-channel set) or {SCAN_SEED} (scan set)."),
    fs: int = typer.Option(DEFAULT_FS, "--fs", help="Sampling rate [Hz], an integer (25000 for full-size records)."),
    duration: float = typer.Option(DEFAULT_DURATION, help="Record length [s] (180 for full-size records)."),
    gear: str = typer.Option("bench-uav", help="Bench gear (its calibrated values are the truth)."),
    csv_example: bool = typer.Option(True, "--csv-example/--no-csv-example",
                                     help="Also write run H1-V05 as a CSV example."),
    progress: bool = typer.Option(True, "--progress/--no-progress", help="Progress bar on stderr."),
    json_out: bool = typer.Option(False, "--json", help="Machine-readable output (the manifest)."),
    channels: str = typer.Option("lateral", "--channels",
                                 help="Comma-separated roles: 'lateral' (the single-channel set) or e.g. "
                                      "'lateral,torsion': one noise path per run, every channel with its own "
                                      "noise, one UFF file per run with a geometry dataset 15."),
    layout: str = typer.Option("dataset15", "--layout", help="File layout of a scan set (--channels with torsion): "
                               "'dataset15' (a clamp-frame geometry dataset 15, one dataset 58 per channel) or 'psv' "
                               "(as a PSV-500 exports it: 151, 164, 2411 in the scanning head's frame, 82, then per "
                               "scan point 'Vib  Velocity', 'Ref1  Voltage' (a tacho) and 'Vib  AP Velocity^2'; "
                               "map by point, e.g. --channel p1:lateral:0.08)."),
    rim_radius: float = typer.Option(PSV_RIM_RADIUS, "--rim-radius", help="Flywheel rim radius R_fw [m] of the "
                                     "psv layout's tacho (one pulse per revolution) and of the rim orders."),
    rim_runout: str = typer.Option("", "--rim-runout", help="Artefact: the rim's lateral runout e_k per order "
                                   "k = 1, 2, ... in m, comma-separated (e.g. 1e-4,5e-5); lines at k V/(2 pi R_fw)."),
    wheel_runout: str = typer.Option("", "--wheel-runout", help="Artefact: each wheel's runout e_k per order in m, "
                                     "comma-separated; lines at k V/(2 pi R)."),
    mains: str = typer.Option("", "--mains", help="Artefact: mains pick-up amplitudes of the fundamental and its "
                              "harmonics in m/s, comma-separated (e.g. 3e-5,1e-5)."),
    mains_frequency: float = typer.Option(50.0, "--mains-frequency", help="Mains frequency in Hz (50 or 60)."),
    offset: float = typer.Option(0.0, "--offset", help="Artefact: decoder DC offset in m/s."),
    drift: float = typer.Option(0.0, "--drift", help="Artefact: decoder drift in m/s per s."),
    dropout_rate: float = typer.Option(0.0, "--dropout-rate", help="Artefact: speckle drop-outs per second "
                                       "(bursts and holds of 1-10 ms)."),
    speed_wander: float = typer.Option(0.0, "--speed-wander", help="Artefact: RMS relative wander of the "
                                       "flywheel speed (e.g. 0.002); moves the rotation orders and the tacho."),
    tacho_speed_bias: float = typer.Option(0.0, "--tacho-speed-bias", help="Artefact: the true flywheel speed "
                                           "is the stated one times (1 + bias)."),
    sequential: bool = typer.Option(False, "--sequential/--simultaneous", help="Scan points one after another "
                                    "(each its own noise path and tacho, as a PSV measures) or all at once."),
    artefact_seed: int | None = typer.Option(None, "--artefact-seed", help="Seed of the artefacts' own random "
                                             "numbers (phases, drop-out times); default each run's seed."),
) -> None:
    """Write the 12 SYNTHETIC bench runs (H1-H3 x 5/10/15/20 m/s) as UFF 58b files with manifest.json."""
    roles = tuple(c.strip() for c in channels.split(",") if c.strip())
    bad = [r for r in roles if r not in SCAN_NODES]
    if bad or not roles or len(set(roles)) != len(roles):
        fail(f"--channels {channels!r}: expected distinct roles from {', '.join(SCAN_NODES)}")
    if layout not in ("dataset15", "psv"):
        fail(f"--layout {layout!r}: expected dataset15 or psv")
    if not (math.isfinite(rim_radius) and 0.05 <= rim_radius < 5.0):
        fail(f"--rim-radius {rim_radius}: expected a radius in [0.05, 5) m")
    if fs <= 0:
        fail(f"--fs {fs}: expected a positive integer sampling rate [Hz]")
    if not (math.isfinite(duration) and duration >= 1.0):
        fail(f"--duration {duration}: expected a record length >= 1 s (BENCH.md section 5.1 needs >= 30 s)")
    try:
        art = Artefacts(rim_radius=rim_radius, rim_runout=_floats(rim_runout, "--rim-runout"),
                        wheel_runout=_floats(wheel_runout, "--wheel-runout"), mains_frequency=mains_frequency,
                        mains=_floats(mains, "--mains"), offset=offset, drift=drift, dropout_rate=dropout_rate,
                        speed_wander=speed_wander, tacho=layout == "psv", tacho_speed_bias=tacho_speed_bias,
                        seed=artefact_seed)
    except ConditionError as exc:
        fail(f"artefacts: {exc}")
    if art.active and roles == ("lateral",) and layout != "psv":
        fail("the artefact options apply to a scan set: give --channels lateral,torsion or --layout psv")
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=12, unit="run", file=sys.stderr, desc="bench synth", leave=True)

    def step(done: int, total: int, run: str) -> None:
        if bar is not None:
            bar.set_postfix_str(run)
            bar.update(1)

    t0 = time.perf_counter()
    try:
        if roles == ("lateral",) and layout != "psv":
            seed = DEFAULT_SEED if seed is None else seed
            manifest = write_bench_dataset(out, seed=seed, fs=fs, duration=duration, gear=gear,
                                           csv_example=csv_example, progress=step)
        else:
            seed = SCAN_SEED if seed is None else seed
            manifest = write_scan_dataset(out, seed=seed, fs=fs, duration=duration, gear=gear, channels=roles,
                                          layout=layout, rim_radius=rim_radius,
                                          artefacts=art if art.active else None, simultaneous=not sequential,
                                          progress=step)
    finally:
        if bar is not None:
            bar.close()
    elapsed = time.perf_counter() - t0
    size = sum(p.stat().st_size for p in Path(out).iterdir() if p.is_file())
    files = [r["file"] for r in manifest["runs"]] + [e["file"] for e in manifest["examples"]]
    emit(manifest, json_out,
         f"wrote {len(manifest['runs'])} SYNTHETIC runs ({duration:g} s at {fs} Hz, seed {seed}) to {out} in "
         f"{elapsed:.1f} s: {', '.join(files)} + manifest.json ({size / 1e6:.1f} MB)\n"
         f"truth: " + ", ".join(f"{k} = {v:g}" for k, v in manifest["truth"].items()))

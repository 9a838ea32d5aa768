"""The bundled single-channel SYNTHETIC set: 12 runs (H1-H3 x 5-20 m/s) as UFF 58b files, one of them also as
CSV, and their ``manifest.json`` with the truth (:func:`write_bench_dataset`; ``shimmylab bench synth``).
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from calibration.gear import Gear, load_gear
from service.bench_data.files import UFF_DIRECTION, UFF_NODE, sha256_file, write_csv, write_json, write_uff58b
from service.bench_data.grid import (
    DEFAULT_DURATION,
    DEFAULT_FS,
    DEFAULT_SEED,
    MANIFEST_NAME,
    WARNING,
    run_seeds,
    run_table,
)

#: The run written additionally as a CSV example.
CSV_EXAMPLE = "H1-V05"


def write_bench_dataset(out_dir: str | Path, *, seed: int = DEFAULT_SEED, fs: int = DEFAULT_FS,
                        duration: float = DEFAULT_DURATION, gear: Gear | str = "bench-uav",
                        csv_example: bool = True,
                        progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Generate the 12 synthetic bench runs into ``out_dir`` and write their manifest.

    Parameters
    ----------
    out_dir : str or Path
        Directory (created if missing); existing files of the same names are replaced.
    seed : int
        Base seed; the run seeds are :func:`run_seeds`.
    fs : int
        Sampling rate [Hz] (integer).
    duration : float
        Record length [s].
    gear : Gear or str
        The bench gear; its calibrated values are the truth.
    csv_example : bool
        Also write :data:`CSV_EXAMPLE` as CSV (listed under ``examples`` in the manifest).
    progress : callable, optional
        ``progress(done, total, run_id)`` after each run.

    Returns
    -------
    dict
        The manifest (as written to ``manifest.json``).
    """
    g = load_gear(gear) if isinstance(gear, str) else gear
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    from calibration.synth import GENERATOR_VERSION, nominal_truth, synth_record

    truth = nominal_truth(g)
    table = run_table()
    seeds = run_seeds(seed, len(table))
    runs: list[dict[str, Any]] = []
    examples: list[dict[str, Any]] = []
    for i, ((rid, setting, length, speed), run_seed) in enumerate(zip(table, seeds, strict=True)):
        samples, meta = synth_record(g, length, speed, fs=fs, duration=duration, seed=run_seed, truth=truth)
        base = {
            "id": rid, "setting": setting, "strut_outer_length": length, "speed": speed, "load": meta["load"],
            "p_L": meta["p_L"], "p_R": meta["p_R"], "z_m": meta["z_m"], "fs": float(fs), "duration": float(duration),
            "n_samples": int(samples.size), "quantity": "velocity", "unit": "m/s", "seed": run_seed,
            "noise_rms": meta["noise_rms"], "start": meta["start"],
        }
        uff_name = f"{rid}.uff"
        id2 = (f"SYNTHETIC {rid}: L1={length:g} m V={speed:g} m/s Fz={meta['load']:g} N z_m={meta['z_m']:g} m "
               f"seed={run_seed}")
        write_uff58b(out / uff_name, samples, fs, id1=f"shimmylab synthetic bench record {rid} (not measured)",
                     id2=id2)
        runs.append({**base, "file": uff_name, "format": "uff58b", "node": UFF_NODE, "direction": UFF_DIRECTION,
                     "sha256": sha256_file(out / uff_name)})
        if csv_example and rid == CSV_EXAMPLE:
            csv_name = f"{rid}.csv"
            write_csv(out / csv_name, samples, fs)
            examples.append({**base, "file": csv_name, "format": "csv", "same_samples_as": uff_name,
                             "sha256": sha256_file(out / csv_name)})
        if progress is not None:
            progress(i + 1, len(table), rid)
    manifest: dict[str, Any] = {
        "synthetic": True,
        "warning": WARNING,
        "generator": {"module": "calibration.synth", "version": GENERATOR_VERSION, "seed": int(seed),
                      "run_seeds": "numpy.random.SeedSequence(seed).generate_state(12, dtype=uint32), in run order",
                      "fs": float(fs), "duration": float(duration), "integrator": "ETD2, h = 0.2 ms",
                      "spec": "BENCH.md section 7",
                      "command": f"shimmylab bench synth --out {out.as_posix()} --seed {seed} --fs {fs} "
                                 f"--duration {duration:g}"},
        "gear": g.name,
        "gear_sha256": g.sha256,
        "variant": "paper",
        "truth": truth.as_dict(),
        "noise_asd": float(g.bench.get("noise_asd", 0.0)),
        "runs": runs,
        "examples": examples,
    }
    write_json(out / MANIFEST_NAME, manifest)
    return manifest

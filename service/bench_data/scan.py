"""The bundled multi-channel SYNTHETIC scan set (``scan/``): 12 runs with a lateral and a torsion spot, written as
a clamp-frame geometry dataset 15 and one dataset 58b per channel, or in the PSV-500 export layout
(:func:`write_scan_dataset`; ``shimmylab bench synth --channels ...``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from calibration._numbers import plain
from calibration.artefacts import Artefacts
from calibration.gear import Gear, load_gear
from service.bench_data.files import UFF_DIRECTION, sha256_file, write_json, write_uff_sets
from service.bench_data.grid import DEFAULT_DURATION, DEFAULT_FS, MANIFEST_NAME, WARNING, run_seeds, run_table
from service.bench_data.psv import ScanPoint, tacho_signal, write_psv_scan

#: Folder of the bundled SYNTHETIC scan set, beside the single-channel set.
SCAN_DIR = "scan"
#: Default base seed of the scan set (not the single-channel set's).
SCAN_SEED = 20261016
#: Lateral spot below the clamp [m] and torsion spot radius from the steering axis [m] (BENCH.md 3, 9.3).
SCAN_Z_M = 0.08
SCAN_RADIUS = 0.05
#: Default flywheel rim radius of the synthetic tacho of the PSV layout [m] (BENCH.md 11.1: 0.25-0.6 m).
PSV_RIM_RADIUS = 0.4
#: UFF nodes of the two spots (dataset 15 point numbers).
SCAN_NODES = {"lateral": 1, "torsion": 2}


def scan_geometry(strut_outer_length: float, z_m: float = SCAN_Z_M, radius: float = SCAN_RADIUS) -> dict[str, Any]:
    """Point coordinates of the scan spots [m], origin at the clamp pivot O on the steering (strut) axis,
    x forward, y lateral, z up: the lateral spot on the strut axis at z = -z_m, the torsion spot at radius r
    forward of the axis at the lower end of the outer cylinder (z = -L1); both measure +Y velocity.

    Parameters
    ----------
    strut_outer_length : float
        L1 [m].
    z_m : float
        Lateral spot below the clamp [m].
    radius : float
        Torsion spot distance from the steering axis [m].
    """
    return {"lateral": (0.0, 0.0, -float(z_m)), "torsion": (float(radius), 0.0, -float(strut_outer_length))}


def write_uff_scan(path: str | Path, samples: np.ndarray, fs: float, geometry: dict[str, tuple[float, float, float]],
                   roles: list[str], *, id1: str = "NONE", id2: str = "NONE") -> None:
    """Write a multi-channel velocity run [m/s] as ONE UFF file: a geometry dataset 15 with the spots'
    coordinates [m], then one binary dataset 58 (double precision) per channel (node per role, direction +Y).

    Parameters
    ----------
    path : str or Path
        Destination (written to a temporary name, then renamed).
    samples : numpy.ndarray
        (n, m) samples [m/s], one column per channel.
    fs : float
        Sampling rate [Hz].
    geometry : dict
        role -> (x, y, z) [m].
    roles : list of str
        Role of each column.
    id1, id2 : str
        UFF ID lines.
    """

    nodes = [SCAN_NODES[r] for r in roles]
    xyz = np.array([geometry[r] for r in roles], dtype=float)
    sets: list[dict[str, Any]] = [{"type": 15, "node_nums": np.array(nodes, dtype=float),
                                   "def_cs": np.zeros(len(nodes)), "disp_cs": np.zeros(len(nodes)),
                                   "color": np.ones(len(nodes)), "x": xyz[:, 0], "y": xyz[:, 1], "z": xyz[:, 2]}]
    for j, role in enumerate(roles):
        data = np.ascontiguousarray(samples[:, j], dtype=np.float64)
        sets.append({
            "type": 58, "binary": 1, "func_type": 1, "id1": id1[:80], "id2": id2[:80], "id3": f"{role} spot"[:80],
            "id4": "NONE", "id5": "NONE", "rsp_ent_name": "VIBROMETER", "rsp_node": nodes[j],
            "rsp_dir": UFF_DIRECTION, "ref_ent_name": "NONE", "ref_node": 0, "ref_dir": 0, "abscissa_spacing": 1,
            "abscissa_spec_data_type": 17, "abscissa_axis_lab": "Time", "abscissa_axis_units_lab": "s",
            "ordinate_spec_data_type": 11, "ordinate_axis_lab": "Velocity", "ordinate_axis_units_lab": "m/s",
            "orddenom_spec_data_type": 0, "z_axis_spec_data_type": 0,
            "data": data, "x": np.arange(data.size) / float(fs)})
    write_uff_sets(path, sets)


def write_scan_dataset(out_dir: str | Path, *, seed: int = SCAN_SEED, fs: int = DEFAULT_FS,
                       duration: float = DEFAULT_DURATION, gear: Gear | str = "bench-uav",
                       channels: tuple[str, ...] = ("lateral", "torsion"), layout: str = "dataset15",
                       rim_radius: float = PSV_RIM_RADIUS, artefacts: Artefacts | None = None,
                       simultaneous: bool = True,
                       progress: Callable[[int, int, str], None] | None = None) -> dict[str, Any]:
    """Generate the 12 SYNTHETIC scan runs (one noise path per run, every channel with its own noise,
    :func:`calibration.synth.synth_run`) as one UFF file per run with a geometry dataset 15, and a manifest.

    Parameters
    ----------
    out_dir : str or Path
        Directory (created if missing).
    seed : int
        Base seed; run seeds are :func:`run_seeds`.
    fs : int
        Sampling rate [Hz].
    duration : float
        Record length [s].
    gear : Gear or str
        The bench gear; its calibrated values are the truth.
    channels : tuple of str
        Roles to write, from ``lateral`` (z_m = 0.08 m) and ``torsion`` (r = 0.05 m).
    layout : str
        ``dataset15`` (a clamp-frame geometry dataset 15, then one dataset 58 per channel) or ``psv`` (the layout
        of a PSV-500 export, :func:`write_psv_scan`: scan points 1, 2, ... in the scanning head's frame, each with
        its velocity record, a tacho reference record and an auto-power spectrum; the mapping is in the manifest).
    rim_radius : float
        Flywheel rim radius R_fw [m] of the tacho (one pulse per revolution, V / (2π R_fw)) in the ``psv`` layout.
    artefacts : Artefacts, optional
        Bench artefacts (:class:`calibration.artefacts.Artefacts`: rotation orders, mains, offset, drift,
        drop-outs, speed wander, tacho) added to every run; its ``seed`` None gives each run its own
        realisation. The same call without them writes the clean twin: the same noise paths, sample for
        sample. Each run's manifest entry then lists what was added (``artefacts``) and the bench's
        ``rim_radius`` and ``mains_frequency``.
    simultaneous : bool
        True: every channel of a run sees one noise path (a multi-channel system); False: each channel is
        its own stretch of time, as a scanning vibrometer measures its points one after another.
    progress : callable, optional
        ``progress(done, total, run_id)``.

    Returns
    -------
    dict
        The manifest.
    """
    from calibration.synth import GENERATOR_VERSION, nominal_truth, synth_run

    if layout not in ("dataset15", "psv"):
        raise ValueError(f"layout {layout!r}: expected dataset15 or psv")
    g = load_gear(gear) if isinstance(gear, str) else gear
    unknown = [c for c in channels if c not in SCAN_NODES]
    if unknown or not channels:
        raise ValueError(f"channels {list(channels)}: expected roles from {', '.join(SCAN_NODES)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    truth = nominal_truth(g)
    table = run_table()
    seeds = run_seeds(seed, len(table))
    positions = {"lateral": SCAN_Z_M, "torsion": SCAN_RADIUS}
    runs: list[dict[str, Any]] = []
    for i, ((rid, setting, length, speed), run_seed) in enumerate(zip(table, seeds, strict=True)):
        art = None
        if artefacts is not None and artefacts.active:
            art = dataclasses.replace(artefacts, rim_radius=artefacts.rim_radius or rim_radius,
                                      tacho=artefacts.tacho or layout == "psv")
        y, meta = synth_run(g, length, speed, channels=[(c, positions[c]) for c in channels], fs=fs,
                            duration=duration, seed=run_seed, truth=truth, artefacts=art, simultaneous=simultaneous)
        geom = scan_geometry(length)
        name = f"{rid}.uff"
        id2 = f"SYNTHETIC {rid}: L1={length:g} m V={speed:g} m/s Fz={meta['load']:g} N seed={run_seed}"
        if layout == "psv":
            tacho = meta.get("tacho")
            if tacho is None:
                tacho = tacho_signal(y.shape[0], fs, speed / (2 * np.pi * rim_radius))
            refs = [tacho if tacho.ndim == 1 else tacho[:, j] for j in range(len(channels))]
            write_psv_scan(out / name, [ScanPoint(j + 1, y[:, j], refs[j]) for j in range(len(channels))], fs,
                           description=f"shimmylab SYNTHETIC scan run {rid} (not measured)", id2=id2)
        else:
            write_uff_scan(out / name, y, fs, geom, list(channels),
                           id1=f"shimmylab SYNTHETIC scan run {rid} (not measured)", id2=id2)
        per_point = 3 if layout == "psv" else 1
        runs.append({
            "id": rid, "setting": setting, "strut_outer_length": length, "speed": speed, "load": meta["load"],
            "p_L": meta["p_L"], "p_R": meta["p_R"], "fs": float(fs), "duration": float(duration),
            "n_samples": int(y.shape[0]), "quantity": "velocity", "unit": "m/s", "seed": run_seed,
            "noise_rms": meta["noise_rms"], "file": name, "format": "uff58b",
            # records numbered as the API numbers them: the datasets 58 only (the geometry dataset 15 is none)
            "channels": [{"record": j + 1, "dataset": 58, "node": SCAN_NODES[c], "direction": UFF_DIRECTION,
                          "role": c, "position": positions[c], "coordinates": list(geom[c])}
                         for j, c in enumerate(channels)] if layout != "psv" else
                        [{"point": j + 1, "record": per_point * j + 1, "node": j + 1, "direction": UFF_DIRECTION,
                          "role": c, "position": positions[c], "reference_record": per_point * j + 2}
                         for j, c in enumerate(channels)],
            "sha256": sha256_file(out / name)})
        if art is not None:
            runs[-1].update({"rim_radius": art.rim_radius, "mains_frequency": art.mains_frequency,
                             "artefacts": plain(meta["artefacts"])})
        if progress is not None:
            progress(i + 1, len(table), rid)
    manifest: dict[str, Any] = {
        "synthetic": True,
        "warning": WARNING,
        "kind": ("scan: one UFF file per run, a geometry dataset 15 and one dataset 58 per channel (records 1, 2, "
                 "...: the datasets 58, numbered as the API numbers them)"
                 if layout != "psv" else "scan in the PSV-500 export layout: 151, 164, 2411 (scanning head's frame), "
                 "82, then per point Vib  Velocity, Ref1  Voltage (tacho) and Vib  AP Velocity^2; map by point"),
        "generator": {"module": "calibration.synth.synth_run", "version": GENERATOR_VERSION, "seed": int(seed),
                      "run_seeds": "numpy.random.SeedSequence(seed).generate_state(12, dtype=uint32), in run order",
                      "fs": float(fs), "duration": float(duration), "integrator": "ETD2, h = 0.2 ms",
                      "spec": "BENCH.md sections 7 and 9.3 (one noise path, independent noise per channel)",
                      "command": f"shimmylab bench synth --out {out.as_posix()} --seed {seed} --fs {fs} "
                                 f"--duration {duration:g} --channels {','.join(channels)}"
                                 + (f" --layout psv --rim-radius {rim_radius:g}" if layout == "psv" else "")
                                 + (" (+ the artefact options; without them: the clean twin)" if artefacts is not None
                                    and artefacts.active else "")},
        "geometry": {"origin": "clamp pivot O on the steering axis", "axes": "x forward, y lateral, z up [m]",
                     "lateral": "on the strut axis at z = -z_m (v = z_m phi')",
                     "torsion": "at radius r forward of the steering axis, z = -L1 (v = r theta')"},
        "gear": g.name, "gear_sha256": g.sha256, "variant": "paper", "truth": truth.as_dict(),
        "noise_asd": float(g.bench.get("noise_asd", 0.0)), "runs": runs, "examples": [],
    }
    write_json(out / MANIFEST_NAME, manifest)
    return manifest

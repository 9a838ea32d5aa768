"""The bundled synthetic bench dataset: writing it (UFF 58b, a CSV example, manifest.json).

The records come from :func:`calibration.synth.synth_record` (BENCH.md section 7): the bench gear
``bench-uav``, variant ``paper``, the paper's 3 x 4 grid H1-H3 (L1 = 0.17 / 0.14 / 0.11 m) x 5 / 10 / 15 /
20 m/s, with the gear file's calibrated values as the known truth. They are SYNTHETIC, not measured.

File formats:

- one UFF dataset 58b per run (binary, little-endian float64 ordinates, even abscissa; function type 1 =
  time response; ordinate specific data type 11 = velocity, unit label ``m/s``; response node 1,
  direction +2 = +Y, lateral). Known pyuff traps avoided: each file is written fresh with
  ``write_sets(mode='add')`` to a new temporary path and then renamed into place (``mode='overwrite'``
  breaks binary files), and only double precision is written (pyuff's single-precision 58b is broken).
  The header's sampling interval has 6 significant digits, so the exact ``fs`` is in the manifest.
- one run additionally as a CSV example: a header line ``time [s],velocity [m/s]``, then t = j / fs and
  the sample (17 significant digits, lossless for float64). It is listed under ``examples`` in the
  manifest, not under ``runs``, so that ingesting the directory gives the 12 runs once.
- ``manifest.json``: the generator, the truth, and per run its condition, file, format, seed and sha256.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from calibration.artefacts import Artefacts
from calibration.gear import Gear, load_gear

#: Strut settings of the bench (paper section 4, Figure 11): name -> outer-cylinder length L1 [m].
SETTINGS: dict[str, float] = {"H1": 0.17, "H2": 0.14, "H3": 0.11}
#: Flywheel speeds of the bench [m/s].
SPEEDS: tuple[float, ...] = (5.0, 10.0, 15.0, 20.0)
#: Default base seed of the bundled dataset.
DEFAULT_SEED = 20260414
#: Default sampling rate [Hz] and record length [s] of the bundled dataset (kept small for the repo).
DEFAULT_FS = 2000
DEFAULT_DURATION = 60.0
#: The run written additionally as a CSV example.
CSV_EXAMPLE = "H1-V05"
#: UFF response node and direction (+Y: the lateral vibrometer spot).
UFF_NODE = 1
UFF_DIRECTION = 2
MANIFEST_NAME = "manifest.json"
WARNING = ("SYNTHETIC data, not measured: simulated bench records of the invented bench gear 'bench-uav' "
           "(BENCH.md) with a known truth, for testing ingestion and calibration. Do not use them as evidence "
           "about a real landing gear.")


def run_id(setting: str, speed: float) -> str:
    """Run name, e.g. ``H1-V05`` for H1 at 5 m/s."""
    return f"{setting}-V{int(round(speed)):02d}"


def run_table() -> list[tuple[str, str, float, float]]:
    """(id, setting, L1 [m], V [m/s]) of the 12 runs in manifest order."""
    return [(run_id(s, v), s, length, v) for s, length in SETTINGS.items() for v in SPEEDS]


def run_seeds(seed: int, n: int) -> list[int]:
    """Per-run seeds: ``numpy.random.SeedSequence(seed).generate_state(n)`` (independent streams)."""
    return [int(s) for s in np.random.SeedSequence(seed).generate_state(n, dtype=np.uint32)]


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file's bytes."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_uff_sets(path: str | Path, sets: Sequence[dict[str, Any]]) -> None:
    """Write UFF datasets (pyuff dictionaries) as one file, atomically: to a temporary name, then renamed, so
    that a reader never sees a half-written file."""
    import pyuff

    dest = Path(path)
    tmp = dest.with_name(f".{dest.name}.partial")
    if tmp.exists():
        tmp.unlink()
    try:
        pyuff.UFF(str(tmp)).write_sets(list(sets), mode="add")
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            tmp.unlink()


def write_uff58b(path: str | Path, samples: np.ndarray, fs: float, *, id1: str = "NONE", id2: str = "NONE",
                 node: int = UFF_NODE, direction: int = UFF_DIRECTION) -> None:
    """Write one velocity record [m/s] as a binary UFF dataset 58 (double precision) to a NEW file.

    The file is written to a temporary name beside ``path`` with pyuff's ``write_sets(mode='add')``
    (never 'overwrite', which corrupts binary files) and then renamed over ``path``.

    Parameters
    ----------
    path : str or Path
        Destination.
    samples : numpy.ndarray
        (n,) float64 samples [m/s].
    fs : float
        Sampling rate [Hz] (the header keeps 1/fs to 6 significant digits).
    id1, id2 : str
        UFF ID lines 1-2 (at most 80 characters).
    node, direction : int
        Response node and direction (record 6).
    """

    data = np.ascontiguousarray(samples, dtype=np.float64)
    dset = {
        "type": 58, "binary": 1, "func_type": 1, "id1": id1[:80], "id2": id2[:80], "id3": "NONE",
        "id4": "NONE", "id5": "NONE", "rsp_ent_name": "VIBROMETER", "rsp_node": int(node), "rsp_dir": int(direction),
        "ref_ent_name": "NONE", "ref_node": 0, "ref_dir": 0, "abscissa_spacing": 1,
        "abscissa_spec_data_type": 17, "abscissa_axis_lab": "Time", "abscissa_axis_units_lab": "s",
        "ordinate_spec_data_type": 11, "ordinate_axis_lab": "Velocity", "ordinate_axis_units_lab": "m/s",
        "orddenom_spec_data_type": 0, "z_axis_spec_data_type": 0,
        "data": data, "x": np.arange(data.size) / float(fs),
    }
    write_uff_sets(path, [dset])


def write_csv(path: str | Path, samples: np.ndarray, fs: float) -> None:
    """Write a record as CSV: header ``time [s],velocity [m/s]``, then t = j/fs and v [m/s].

    t is printed with 12 significant digits (exact for j / fs with fs = 2000 or 25000 Hz), v with 17
    (lossless for float64).
    """
    dest = Path(path)
    tmp = dest.with_name(f".{dest.name}.partial")
    t = np.arange(samples.size) / float(fs)
    try:
        np.savetxt(tmp, np.column_stack([t, samples]), fmt=("%.12g", "%.17g"), delimiter=",",
                   header="time [s],velocity [m/s]", comments="")
        os.replace(tmp, dest)
    finally:
        if tmp.exists():
            tmp.unlink()


def _write_json(path: Path, payload: Any) -> None:
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)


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
    _write_json(out / MANIFEST_NAME, manifest)
    return manifest


# ------------------------------------------------------------------------------------------ scan runs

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


def _jsonable(value: Any) -> Any:
    """``value`` with numpy scalars and arrays as plain JSON numbers and lists."""
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_jsonable(v) for v in value]
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    if isinstance(value, np.generic):
        return value.item()
    return value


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
                             "artefacts": _jsonable(meta["artefacts"])})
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
    _write_json(out / MANIFEST_NAME, manifest)
    return manifest


# ------------------------------------------------------------------ PSV-500 scan export layout (BENCH.md 11.3)

#: ID line 1 of the records of a Polytec PSV export, as PSV writes them (two blanks after the channel name).
PSV_VIB_ID1 = "Vib  Velocity"
PSV_REF_ID1 = "Ref1  Voltage"
PSV_AP_ID1 = "Vib  AP Velocity^2"
#: UFF function type of an auto-power spectrum (``auto spectrum``) and the frequency abscissa type.
UFF_AUTO_SPECTRUM = 2
UFF_ABSCISSA_FREQUENCY = 18
#: Fixed dates of the header (151), so that the same content gives the same bytes.
_PSV_DATE, _PSV_TIME = "14-Apr-26", "09:30:00"


@dataclass(frozen=True)
class ScanPoint:
    """One scan point of a PSV export: its number, its vibrometer time record and its reference record.

    Attributes
    ----------
    node : int
        Scan point number (the node of dataset 2411 and of every dataset 58 of the point).
    velocity : numpy.ndarray
        (n,) vibrometer velocity [m/s].
    reference : numpy.ndarray or None
        (n,) reference channel [V] (a tacho), or None for a point without one.
    xy : tuple of float or None
        Position in the scanning head's 2-D frame [m] (video alignment); default a grid.
    """

    node: int
    velocity: np.ndarray
    reference: np.ndarray | None = None
    xy: tuple[float, float] | None = None


def tacho_signal(n: int, fs: float, revolution_frequency: float, *, amplitude: float = 5.0, duty: float = 0.05,
                 phase: float = 0.0) -> np.ndarray:
    """A once-per-revolution tacho pulse train [V]: ``amplitude`` during the first ``duty`` of each revolution.

    Parameters
    ----------
    n : int
        Number of samples.
    fs : float
        Sampling rate [Hz].
    revolution_frequency : float
        Flywheel revolutions per second [Hz] (V / (2π R_fw)).
    amplitude : float
        Pulse height [V].
    duty : float
        Pulse length as a fraction of a revolution [-].
    phase : float
        Revolutions already turned at t = 0 [-].
    """
    turns = phase + revolution_frequency * np.arange(n) / float(fs)
    return np.where(np.mod(turns, 1.0) < duty, float(amplitude), 0.0)


def _auto_power(x: np.ndarray, fs: float) -> tuple[np.ndarray, np.ndarray]:
    """(frequency [Hz], linear auto-power spectrum [(m/s)^2]) of ``x`` [m/s]: Welch, Hann, 1 s segments."""
    import scipy.signal

    nperseg = int(min(x.size, round(fs)))
    return scipy.signal.welch(x, fs=fs, nperseg=nperseg, scaling="spectrum", detrend="constant")


def _psv_58(data: np.ndarray, x: np.ndarray, *, node: int, id1: str, id2: str, entity: str, binary: bool,
            func_type: int = 1, abscissa: tuple[int, str, str] = (17, "Time", "s"),
            ordinate: tuple[int, str, str] = (11, "Velocity", "m/s")) -> dict[str, Any]:
    return {
        "type": 58, "binary": int(binary), "func_type": func_type, "id1": id1[:80], "id2": id2[:80],
        "id3": f"{_PSV_DATE} {_PSV_TIME}", "id4": f"Point {node}"[:80], "id5": "NONE",
        "rsp_ent_name": entity[:10], "rsp_node": int(node), "rsp_dir": UFF_DIRECTION, "ref_ent_name": "NONE",
        "ref_node": 0, "ref_dir": 0, "abscissa_spacing": 1, "abscissa_spec_data_type": abscissa[0],
        "abscissa_axis_lab": abscissa[1], "abscissa_axis_units_lab": abscissa[2],
        "ordinate_spec_data_type": ordinate[0], "ordinate_axis_lab": ordinate[1],
        "ordinate_axis_units_lab": ordinate[2], "orddenom_spec_data_type": 0, "z_axis_spec_data_type": 0,
        "data": np.ascontiguousarray(data, dtype=np.float64), "x": np.asarray(x, dtype=np.float64)}


def write_psv_scan(path: str | Path, points: Sequence[ScanPoint], fs: float, *, spectra: bool = True,
                   trace_lines: bool = True, binary: bool = True, description: str = "SYNTHETIC PSV scan export",
                   id2: str = "NONE") -> None:
    """Write a scan as a Polytec PSV-500 exports it: ONE UFF file holding, in this order, a header (151),
    units (164, SI), the scan points (2411) in the scanning head's 2-D frame (z = 0; origin and axes those of
    the video alignment, NOT the clamp frame of the geometry rule), trace lines (82) joining the points, then
    per point: the vibrometer time record (58, ID line 1 ``Vib  Velocity``, velocity [m/s]), the reference
    channel's time record (``Ref1  Voltage`` [V], when the point has one) and the vibrometer's auto-power
    spectrum (``Vib  AP Velocity^2`` [(m/s)^2], function type 2 = auto spectrum over a frequency abscissa).

    Parameters
    ----------
    path : str or Path
        Destination (written to a temporary name beside it, then renamed).
    points : sequence of ScanPoint
        The scan points, in scan order.
    fs : float
        Sampling rate of the time records [Hz] (the header keeps 1/fs to 6 significant digits).
    spectra : bool
        Write each point's auto-power spectrum.
    trace_lines : bool
        Write a dataset 82 joining the points in scan order.
    binary : bool
        Time records and spectra as binary 58b (double precision), else ASCII 58.
    description : str
        The header's model description.
    id2 : str
        ID line 2 of every dataset 58.
    """

    if not points:
        raise ValueError("a scan needs at least one point")
    nodes = [int(p.node) for p in points]
    if len(set(nodes)) != len(nodes) or min(nodes) < 1:
        raise ValueError(f"scan point numbers {nodes}: expected distinct numbers >= 1")
    # Default head-frame positions: a 4-column grid, 21 mm apart, origin at the video image's corner [m].
    xy = np.array([p.xy if p.xy is not None else (0.0123 + 0.021 * (k % 4), 0.2871 - 0.021 * (k // 4))
                   for k, p in enumerate(points)], dtype=float)
    sets: list[dict[str, Any]] = [
        {"type": 151, "model_name": Path(path).stem[:80], "description": description[:80],
         "db_app": "PSV 10.1 (synthetic: shimmylab)", "date_db_created": _PSV_DATE, "time_db_created": _PSV_TIME,
         "version_db1": "0", "version_db2": "0", "file_type": "0", "date_db_saved": _PSV_DATE,
         "time_db_saved": _PSV_TIME, "program": "shimmylab.bench_data.write_psv_scan",
         "date_file_written": _PSV_DATE, "time_file_written": _PSV_TIME},
        {"type": 164, "units_code": 1, "units_description": "SI", "temp_mode": 2, "length": 1.0, "force": 1.0,
         "temp": 1.0, "temp_offset": 273.15},
        {"type": 2411, "node_nums": np.array(nodes, dtype=int), "def_cs": np.zeros(len(nodes), dtype=int),
         "disp_cs": np.zeros(len(nodes), dtype=int), "color": np.full(len(nodes), 8, dtype=int),
         "x": xy[:, 0], "y": xy[:, 1], "z": np.zeros(len(nodes))},
    ]
    if trace_lines and len(nodes) > 1:
        sets.append({"type": 82, "trace_num": 1, "n_nodes": len(nodes), "color": 8, "id": "scan grid",
                     "nodes": np.array(nodes, dtype=float)})
    for p in points:
        v = np.asarray(p.velocity, dtype=np.float64)
        t = np.arange(v.size) / float(fs)
        sets.append(_psv_58(v, t, node=p.node, id1=PSV_VIB_ID1, id2=id2, entity="Vib", binary=binary))
        if p.reference is not None:
            ref = np.asarray(p.reference, dtype=np.float64)
            sets.append(_psv_58(ref, np.arange(ref.size) / float(fs), node=p.node, id1=PSV_REF_ID1, id2=id2,
                                entity="Ref1", binary=binary, ordinate=(0, "Voltage", "V")))
        if spectra:
            f, ap = _auto_power(v, fs)
            sets.append(_psv_58(ap, f, node=p.node, id1=PSV_AP_ID1, id2=id2, entity="Vib", binary=binary,
                                func_type=UFF_AUTO_SPECTRUM, abscissa=(UFF_ABSCISSA_FREQUENCY, "Frequency", "Hz"),
                                ordinate=(11, "Velocity^2", "(m/s)^2")))
    write_uff_sets(path, sets)

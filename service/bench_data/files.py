"""Writing bench record files, each atomically (a temporary name beside the destination, then renamed): UFF
datasets through pyuff (one velocity record as a binary dataset 58b, or any list of datasets), a record as CSV,
a manifest as JSON, and the sha256 of a written file.

pyuff traps avoided: every file is written fresh with ``write_sets(mode='add')`` to a new temporary path
(``mode='overwrite'`` breaks binary files), and only double precision is written (pyuff's single-precision 58b
is broken).
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

#: UFF response node and direction (+Y: the lateral vibrometer spot).
UFF_NODE = 1
UFF_DIRECTION = 2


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


def write_json(path: Path, payload: Any) -> None:
    tmp = path.with_name(f".{path.name}.partial")
    tmp.write_text(json.dumps(payload, indent=2) + "\n", encoding="utf-8")
    os.replace(tmp, path)

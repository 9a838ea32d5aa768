"""Test records: a synthetic bench-like signal and writers for UFF 58/58b (through pyuff), CSV and TXT.

pyuff traps avoided here: files are always written fresh in ``mode='add'`` (``'overwrite'`` breaks binary
files) and 58b is written in double precision (single-precision writing is broken); a single-precision 58b
file is made by :func:`write_58b_single` by hand.
"""

from __future__ import annotations

import struct
from pathlib import Path

import numpy as np
import pyuff
import scipy.signal

FS = 1000.0      # Hz
DURATION = 35.0  # s: 6 Welch segments of 10 s
F0 = 10.0        # Hz, resonance of the synthetic record


def velocity(seed: int = 1, fs: float = FS, duration: float = DURATION, f0: float = F0, zeta: float = 0.03,
             level: float = 1e-4, noise: float = 1e-6) -> np.ndarray:
    """A lightly damped resonance at f0 driven by white noise, plus white measurement noise [m/s]."""
    rng = np.random.default_rng(seed)
    n = int(round(fs * duration))
    w = 2 * np.pi * f0
    b, a = scipy.signal.bilinear([level * w, 0.0], [1.0, 2 * zeta * w, w * w], fs)
    return scipy.signal.lfilter(b, a, rng.standard_normal(n)) + noise * rng.standard_normal(n)


def dataset(data: np.ndarray, fs: float = FS, *, binary: bool = True, node: int = 1, direction: int = 2,
            func_type: int = 1, spec_type: int = 11, unit: str = "m/s", id1: str = "test record",
            even: bool = True, x: np.ndarray | None = None) -> dict:
    """A pyuff dataset-58 dictionary."""
    t = np.arange(data.size) / fs if x is None else x
    return pyuff.prepare_58(
        binary=int(binary), func_type=func_type, rsp_node=node, rsp_dir=direction, ref_node=0, ref_dir=0,
        data=np.asarray(data, dtype=float), x=t, id1=id1, abscissa_spacing=1 if even else 0,
        abscissa_spec_data_type=17, abscissa_axis_units_lab="s", ordinate_spec_data_type=spec_type,
        ordinate_axis_units_lab=unit, orddenom_spec_data_type=0, z_axis_spec_data_type=0)


def write_uff(path: Path, datasets: list[dict]) -> Path:
    """Write datasets to a new file (mode 'add' on a file that does not exist yet)."""
    path = Path(path)
    if path.exists():
        path.unlink()
    pyuff.UFF(str(path)).write_sets(datasets, mode="add")
    return path


def write_58b_single(path: Path, data: np.ndarray, fs: float = FS, unit: str = "m/s") -> Path:
    """A single-precision 58b file, written by patching a pyuff double-precision file's header and body."""
    tmp = write_uff(Path(str(path) + ".f8"), [dataset(data, fs, binary=True, unit=unit)])
    raw = tmp.read_bytes()
    tmp.unlink()
    lines = raw.splitlines(keepends=True)
    n = data.size
    # Line 2: 58b header with byte count; line 9 (record 7): ordinate data type 4 -> 2.
    lines[1] = lines[1].replace(f"{n * 8:12d}".encode(), f"{n * 4:12d}".encode(), 1)
    assert lines[8][:10] == b"         4"
    lines[8] = b"         2" + lines[8][10:]
    header = b"".join(lines[:13])
    body = struct.pack(f"<{n}f", *np.asarray(data, dtype=np.float32))
    Path(path).write_bytes(header + body + b"    -1\n")
    return Path(path)


def write_58b_with(path: Path, data: np.ndarray, index: int, value: float, fs: float = FS) -> Path:
    """A 58b file with ``value`` (NaN, inf) at sample ``index``, patched into the body: pyuff itself writes NaN as 0
    and inf as the largest double (``np.nan_to_num``), so such a file comes from another writer."""
    path = write_uff(path, [dataset(data, fs, binary=True)])
    raw = bytearray(path.read_bytes())
    header_len = len(b"".join(bytes(raw).splitlines(keepends=True)[:13]))
    raw[header_len + 8 * index: header_len + 8 * (index + 1)] = struct.pack("<d", value)
    path.write_bytes(bytes(raw))
    return path


def write_csv(path: Path, data: np.ndarray, fs: float = FS, *, header: str = "time [s],velocity [m/s]",
              times: np.ndarray | None = None, sep: str = ",") -> Path:
    """CSV with a time and a value column; values written with repr (lossless)."""
    t = np.arange(data.size) / fs if times is None else times
    lines = [header] if header else []
    lines += [f"{ti!r}{sep}{vi!r}" for ti, vi in zip(t.tolist(), np.asarray(data).tolist(), strict=True)]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)


def write_txt(path: Path, data: np.ndarray, *, header: str | None = "# velocity [m/s]") -> Path:
    """One value column (the sampling rate must be given separately)."""
    lines = [header] if header else []
    lines += [repr(v) for v in np.asarray(data).tolist()]
    Path(path).write_text("\n".join(lines) + "\n")
    return Path(path)

"""The layout of a Polytec PSV-500 scan export (BENCH.md 11.3): one UFF file with a header (151), units (164),
the scan points (2411) in the scanning head's frame, trace lines (82) and, per point, the vibrometer time record,
the reference (tacho) time record and the auto-power spectrum (:func:`write_psv_scan`), and a tacho pulse train
(:func:`tacho_signal`).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.bench_data.files import UFF_DIRECTION, write_uff_sets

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

"""Delimited-text records (CSV/TXT): one value column (the sampling rate must be given) or a time column [s]
and a value column, separated by commas, semicolons, tabs or blanks; ``#`` comments and header lines are
skipped. The unit comes from the value column's header (``velocity [mm/s]``, ``v (m/s)``) or from the caller.
"""

from __future__ import annotations

import contextlib
import math
import re
from pathlib import Path
from typing import Any

import numpy as np

from service.ingest.errors import InvalidContentError, InvalidMetadataError, RecordSelectionError
from service.ingest.record import Record, resolve_sampling_rate
from service.ingest.units import TIME_UNITS, accepted_units, parse_given_unit, parse_unit

_UNIT_IN_NAME = re.compile(r"^(?P<name>.*?)\s*[\[(](?P<unit>[^\])]*)[\])]\s*$")


def _split_name_unit(name: str) -> tuple[str, str | None]:
    m = _UNIT_IN_NAME.match(name.strip())
    if m:
        return m.group("name").strip(), m.group("unit").strip() or None
    return name.strip(), None


def _is_number(s: str, decimal: str) -> bool:
    s = s.strip()
    if decimal == ",":
        s = s.replace(",", ".")
    try:
        float(s)
    except ValueError:
        return False
    return True


def _sniff_text(path: Path) -> tuple[str | None, str, list[str], int]:
    """(separator or None for blanks, decimal mark, header fields, number of lines before the data)."""
    with open(path, "rb") as fh:
        head = fh.read(65536)
    text = head.decode("utf-8-sig", errors="replace")
    lines = text.splitlines()
    if len(head) == 65536 and lines:
        lines = lines[:-1]  # possibly cut
    data_lines = [ln for ln in lines if ln.strip() and not ln.lstrip().startswith(("#", "%", "//"))]
    if not data_lines:
        raise InvalidContentError(f"{path.name}: the file holds no data lines", code="empty")
    sample = data_lines[-min(len(data_lines), 20):]
    sep: str | None = None
    for cand in ("\t", ";", ","):
        counts = {ln.count(cand) for ln in sample}
        if len(counts) == 1 and counts.pop() > 0:
            sep = cand
            break
    decimal = "."
    if sep == ";" and any("," in ln and "." not in ln for ln in sample):
        decimal = ","

    def fields(line: str) -> list[str]:
        if sep:
            return [f.strip() for f in line.split(sep)]
        # Blank-separated: keep "velocity [mm/s]" together.
        line = re.sub(r"[\[(][^\])]*[\])]", lambda m: m.group(0).replace(" ", ""), line)
        return re.sub(r"\s+(?=[\[(])", "", line).split()

    n_before = 0
    header: list[str] = []
    for ln in lines:
        stripped = ln.strip()
        if not stripped or stripped.startswith(("#", "%", "//")):
            n_before += 1
            if stripped.startswith("#") and not header:
                candidate = fields(stripped.lstrip("#").strip())
                if candidate and not all(_is_number(f, decimal) for f in candidate if f):
                    header = candidate
            continue
        f = fields(ln)
        if all(_is_number(x, decimal) for x in f if x) and any(x for x in f):
            break
        header = f
        n_before += 1
    return sep, decimal, header, n_before


def read_text(path: str | Path, *, fs: float | None = None, unit: str | None = None,
              column: int | None = None) -> Record:
    """Read a CSV/TXT record: a time [s] and a value column, or one value column with ``fs`` given.

    Parameters
    ----------
    path : str or Path
        The file.
    fs : float, optional
        Sampling rate [Hz]: required for one value column; with a time column it must agree with it.
    unit : str, optional
        Unit of the values, when the header does not state it (must agree when it does).
    column : int, optional
        1-based value column after the time column, for a table with a time column and several value columns
        (a multi-channel run); a table with more than two columns needs it.

    Raises
    ------
    InvalidContentError, InvalidMetadataError
        See :mod:`service.ingest.errors`.
    """
    import pandas as pd

    p = Path(path)
    sep, decimal, header, n_before = _sniff_text(p)
    try:
        frame = pd.read_csv(p, sep=sep if sep else r"\s+", header=None, skiprows=n_before, comment="#",
                            decimal=decimal, float_precision="round_trip", skip_blank_lines=True,
                            engine="c", dtype=np.float64, encoding="utf-8-sig")
    except ValueError as exc:
        raise InvalidContentError(f"{p.name}: not a numeric table: {exc}", code="corrupt") from None
    except pd.errors.ParserError as exc:
        raise InvalidContentError(f"{p.name}: malformed table: {exc}", code="corrupt") from None
    except pd.errors.EmptyDataError:
        raise InvalidContentError(f"{p.name}: the file holds no data lines", code="empty") from None
    # A trailing separator gives an empty last column.
    while frame.shape[1] > 1 and frame.iloc[:, -1].isna().all() and (len(header) < frame.shape[1]
                                                                       or not header[frame.shape[1] - 1]):
        frame = frame.iloc[:, :-1]
    names = list(header[:frame.shape[1]]) + [""] * max(0, frame.shape[1] - len(header))
    if frame.shape[0] == 0:
        raise InvalidContentError(f"{p.name}: the file holds no data lines", code="empty")
    n_values = frame.shape[1] - 1 if frame.shape[1] > 1 else 1
    if column is not None and frame.shape[1] > 2:
        if not 1 <= column <= n_values:
            raise RecordSelectionError(f"{p.name}: value column {column} does not exist: the file has a time column "
                                       f"and {n_values} value column(s)", code="record_selection", field="record")
        frame = frame.iloc[:, [0, column]]
        names = [names[0], names[column]]
    elif column not in (None, 1):
        raise RecordSelectionError(f"{p.name} holds one value column: record {column} does not exist",
                                   code="record_selection", field="record")
    if frame.shape[1] > 2:
        shown = ", ".join(n or f"column {i + 1}" for i, n in enumerate(names))
        raise InvalidContentError(
            f"{p.name}: {frame.shape[1]} columns ({shown}); expected a time and a value column, or one value column "
            "(with the sampling rate given); for several channels map the value columns 1-"
            f"{frame.shape[1] - 1} to roles (channels / --channel RECORD:ROLE:POSITION)", code="columns")
    value_name, file_unit = _split_name_unit(names[-1]) if names[-1] else ("", None)
    if file_unit is None and value_name:
        with contextlib.suppress(InvalidContentError):
            parse_unit(value_name)
            file_unit, value_name = value_name, ""
    if unit:
        parse_given_unit(unit)  # an unknown unit is the `unit` field's fault, not the file's
    if unit and file_unit:
        if parse_unit(unit) != parse_unit(file_unit):
            raise InvalidMetadataError(f"unit {unit!r} given, but the file's header says {file_unit!r}",
                                       code="unit", field="unit")
    label = unit or file_unit
    if not label:
        raise InvalidMetadataError(
            f"{p.name}: the header does not state the unit of the values: give the unit (one of "
            f"{', '.join(accepted_units())})", code="unit", field="unit")
    quantity, scale = parse_unit(label)
    values = np.ascontiguousarray(frame.iloc[:, -1].to_numpy(dtype=np.float64), dtype="<f8")
    fmt = "txt" if p.suffix.lower() == ".txt" else "csv"
    details: dict[str, Any] = {"columns": names, "separator": sep or "blanks", "decimal": decimal}
    if frame.shape[1] == 1:
        if fs is None:
            raise InvalidMetadataError(
                f"{p.name} has one value column and no time column: give the sampling rate [Hz]",
                code="fs_missing", field="sampling_rate")
        if not (math.isfinite(fs) and fs > 0):
            raise InvalidMetadataError(f"sampling rate {fs!r} Hz: expected a number > 0", code="fs",
                                       field="sampling_rate")
        details["sampling_rate_source"] = "given"
        return Record(samples=values, sampling_rate=float(fs), quantity=quantity, unit=label, si_scale=scale,
                      format=fmt, details=details)
    t_name, t_unit = _split_name_unit(names[0]) if names[0] else ("", None)
    t_scale = TIME_UNITS.get((t_unit or "s").lower().replace("µ", "u"))
    if t_scale is None:
        raise InvalidContentError(f"{p.name}: time column unit {t_unit!r} not understood; expected s or ms",
                                  code="columns")
    t = frame.iloc[:, 0].to_numpy(dtype=np.float64) * t_scale
    if not np.all(np.isfinite(t)):
        bad = int(np.flatnonzero(~np.isfinite(t))[0])
        raise InvalidContentError(f"{p.name}: time column holds a missing or non-finite value at data row {bad + 1}",
                                  code="non_finite")
    from service.ingest.validate import check_even_spacing

    resolution = float(np.max(np.abs(t))) * 1e-15 if t.size else 0.0
    dt = check_even_spacing(t, abs_tol=resolution)
    fs_value, fs_source = resolve_sampling_rate(dt, fs, rel_precision=1e-9, what="the file's time column")
    details["sampling_rate_source"] = fs_source
    return Record(samples=values, sampling_rate=fs_value, quantity=quantity, unit=label, si_scale=scale,
                  format=fmt, number=column or 1, n_records=n_values, time_offset=float(t[0]), details=details)

"""UFF dataset 58 (ASCII) and 58b (binary) files read through pyuff: their records listed, one record read.

The code tables, :class:`RecordInfo`, the listing table and the record selection are in
:mod:`service.ingest.uff_listing` (importable from here too); this module opens the file, checks it, and
reads the headers and one record's values, quantity and sampling rate.

A file may hold several datasets 58; they are numbered 1, 2, ... in file order (other dataset types are
skipped). Without a selector a file with several records is refused with a listing; select with
``record=N`` or ``node=..., direction=...``. Known pyuff traps handled here:

- the header's sampling interval has 6 significant digits (``%13.5e``): a given sampling rate that agrees
  with it is stored instead, and without one a rate within that precision of an integer is snapped to the
  integer (PSV-500 rates are integers in Hz);
- a binary file that pyuff cannot read, or that yields fewer values than its header announces, is retried
  once after :func:`pyuff.fix_58b` (written to a temporary file, never beside the original);
- pyuff does not check that a file is complete: a file that does not end with the ``    -1`` delimiter, or
  whose value count differs from the header's, is refused as truncated;
- pyuff ignores a 58b header's byte count (record 1 field 6): a count that disagrees with the values the
  header describes (whose count matched the file) is read by the value count, and the record says so
  (``details["read_leniently"]``, the run's flag ``read_leniently``), as does a file read after ``fix_58b``;
- pyuff writes NaN as 0 and inf as the largest double (``np.nan_to_num``), so the validation refuses
  magnitudes >= 1e300 like inf; ``fix_58b`` prints to stdout, silenced here under a lock.
"""

from __future__ import annotations

import contextlib
import io
import tempfile
import threading
from collections.abc import Mapping
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np

from service.ingest.errors import InvalidContentError, InvalidMetadataError, UnsupportedFormatError
from service.ingest.record import Record, detect_format, resolve_sampling_rate
from service.ingest.uff_listing import (
    DIRECTION_LABELS,
    RECORD_KINDS,
    UFF_DATA_TYPE_NAMES,
    UFF_FUNCTION_TYPES,
    UFF_QUANTITY_TYPES,
    RecordInfo,
    format_listing,
    record_kind,
    select_record,
)
from service.ingest.units import (
    REFUSED_UNITS,
    SI_UNITS,
    TIME_UNITS,
    accepted_units,
    normalise_unit,
    parse_given_unit,
    parse_unit,
)
from service.ingest.validate import check_even_spacing

__all__ = [
    "DIRECTION_LABELS", "RECORD_KINDS", "UFF_DATA_TYPE_NAMES", "UFF_DT_REL_PRECISION", "UFF_FUNCTION_TYPES",
    "UFF_QUANTITY_TYPES", "RecordInfo", "format_listing", "list_records", "read_uff", "record_kind", "select_record",
]

#: Relative precision of the UFF header's abscissa increment (``%13.5e``: 6 significant digits).
UFF_DT_REL_PRECISION = 5e-6
_STDOUT_LOCK = threading.Lock()


def _describe_uff_quantity(dset: Mapping[str, Any]) -> tuple[str, str]:
    """(quantity text for listings, unit label) of a dataset 58 header, without raising."""
    label = str(dset.get("ordinate_axis_units_lab") or "").strip()
    if label.upper() == "NONE":
        label = ""
    try:
        quantity, label, _ = _uff_quantity(dset)
        return quantity, label
    except (InvalidContentError, InvalidMetadataError):
        pass
    code = int(dset.get("ordinate_spec_data_type") or 0)
    quantity = UFF_DATA_TYPE_NAMES.get(code, f"type {code}")
    if code in (0, 1) and label:
        quantity = REFUSED_UNITS.get(normalise_unit(label).lower(), "unknown")
    return quantity, label


def _uff_quantity(dset: Mapping[str, Any], unit_override: str | None = None) -> tuple[str, str, float]:
    """(quantity, unit label, SI factor) of a dataset 58 from its specific data type and unit label."""
    code = int(dset.get("ordinate_spec_data_type") or 0)
    label = str(dset.get("ordinate_axis_units_lab") or "").strip()
    if label.upper() == "NONE":
        label = ""
    type_quantity = UFF_QUANTITY_TYPES.get(code)
    if code not in UFF_QUANTITY_TYPES and code not in (0, 1):
        name = UFF_DATA_TYPE_NAMES.get(code, f"specific data type {code}")
        unit_txt = f" [{label}]" if label else ""
        raise InvalidContentError(
            f"the record's ordinate is {name}{unit_txt} (UFF specific data type {code}): only velocity, "
            "displacement or acceleration records can be ingested", code="unsupported_quantity")
    if unit_override:
        quantity, scale = parse_given_unit(unit_override)
        if label:
            file_quantity, file_scale = parse_unit(label)
            if (file_quantity, file_scale) != (quantity, scale):
                raise InvalidMetadataError(f"unit {unit_override!r} given, but the file says {label!r}",
                                           code="unit", field="unit")
        label = unit_override
    elif label:
        quantity, scale = parse_unit(label)
    elif type_quantity is not None:
        # No unit label: UFF without a units dataset means SI.
        quantity, scale, label = type_quantity, 1.0, SI_UNITS[type_quantity]
    else:
        raise InvalidMetadataError(
            "the record states neither its quantity (UFF specific data type 0/1) nor a unit label: give the unit "
            f"of the values (one of {', '.join(accepted_units())})", code="unit", field="unit")
    if type_quantity is not None and quantity != type_quantity:
        raise InvalidContentError(
            f"inconsistent record: UFF specific data type {code} says {type_quantity}, the unit {label!r} says "
            f"{quantity}", code="inconsistent_quantity")
    return quantity, label, scale


class _UffFile:
    """One pyuff handle on a file (pyuff scans the whole file once, on opening) and its datasets 58."""

    def __init__(self, path: Path) -> None:
        import pyuff

        self.path = path
        try:
            self.uff = pyuff.UFF(str(path))
            types = list(self.uff.get_set_types())
        except Exception as exc:  # pyuff raises bare Exceptions
            raise _corrupt(path, exc) from None
        #: pyuff set index of record number k (1-based) at position k - 1.
        self.indices = [i for i, t in enumerate(types) if int(t) == 58]

    def read(self, number: int, header_only: bool = False) -> dict[str, Any]:
        """Dataset 58 number ``number`` (1-based among the file's datasets 58)."""
        try:
            dset = self.uff.read_sets(self.indices[number - 1], header_only=header_only)
        except Exception as exc:
            raise _corrupt(self.path, exc) from None
        if not isinstance(dset, dict):
            raise _corrupt(self.path, "no dataset returned")
        return dset


def _corrupt(path: Path, exc: object) -> InvalidContentError:
    return InvalidContentError(f"{path.name}: corrupt UFF file: pyuff could not read it ({exc})", code="corrupt")


def _open_uff(path: Path) -> _UffFile:
    if detect_format(path) != "uff":
        raise UnsupportedFormatError(f"{path.name}: not a UFF file", code="unsupported_format")
    _check_uff_complete(path)
    f = _UffFile(path)
    if not f.indices:
        raise InvalidContentError(f"{path.name}: the UFF file holds no dataset 58 (function at nodal DOF)",
                                  code="no_records")
    return f


def _check_uff_complete(path: Path) -> None:
    with open(path, "rb") as fh:
        fh.seek(0, 2)
        size = fh.tell()
        fh.seek(max(0, size - 256))
        tail = fh.read()
    if not tail.rstrip(b" \t\r\n\x00").endswith(b"-1"):
        raise InvalidContentError(f"{path.name}: truncated UFF file: it does not end with the '    -1' delimiter "
                                  "of its last dataset", code="truncated")


def _info(number: int, dset: Mapping[str, Any]) -> RecordInfo:
    quantity, unit = _describe_uff_quantity(dset)
    function_type = int(dset.get("func_type") or 0)
    abscissa_type = int(dset.get("abscissa_spec_data_type") or 0)
    id1 = str(dset.get("id1") or "").strip()
    id1 = "" if id1.upper() == "NONE" else id1
    kind = record_kind(function_type, abscissa_type, id1, str(dset.get("rsp_ent_name") or "").strip())
    return RecordInfo(
        number=number, node=int(dset.get("rsp_node") or 0), direction=int(dset.get("rsp_dir") or 0),
        function_type=function_type, quantity=quantity, unit=unit,
        n_samples=int(dset.get("num_pts") or 0), dt=float(dset.get("abscissa_inc") or 0.0),
        binary=bool(dset.get("binary")), description=id1, kind=kind, abscissa_type=abscissa_type)


def list_records(path: str | Path) -> list[RecordInfo]:
    """The datasets 58 of a UFF file, numbered from 1 in file order (headers only).

    Raises
    ------
    InvalidContentError
        The file is empty, truncated, corrupt or holds no dataset 58.
    """
    f = _open_uff(Path(path))
    return [_info(k, f.read(k, header_only=True)) for k in range(1, len(f.indices) + 1)]



def _parse_uff_date(text: str) -> datetime | None:
    """The date of UFF ID line 3 (``DD-MMM-YY HH:MM:SS`` by convention, or ISO 8601), as UTC; None otherwise."""
    s = " ".join(text.split())
    if not s or s.upper() == "NONE":
        return None
    for fmt in ("%d-%b-%y %H:%M:%S", "%d-%b-%Y %H:%M:%S", "%Y-%m-%d %H:%M:%S"):
        for head in (s, s[:20], s[:19], s[:18]):  # the date may be followed by other text
            with contextlib.suppress(ValueError):
                return datetime.strptime(head.strip(), fmt).replace(tzinfo=UTC)
    with contextlib.suppress(ValueError):
        dt = datetime.fromisoformat(s)
        return dt if dt.tzinfo else dt.replace(tzinfo=UTC)
    return None


def _uff_values(dset: Mapping[str, Any]) -> tuple[np.ndarray, np.ndarray | None]:
    """(samples in the file's precision, abscissa for uneven spacing or None)."""
    ord_type = int(dset.get("ord_data_type") or 0)
    data = np.asarray(dset["data"])
    if np.iscomplexobj(data) or ord_type in (5, 6):
        raise InvalidContentError("the record holds complex values: not a time response", code="not_time_response")
    binary = bool(dset.get("binary"))
    dtype = "<f4" if (binary and ord_type == 2) else "<f8"
    samples = np.ascontiguousarray(data, dtype=dtype)
    x = None if int(dset.get("abscissa_spacing", 1)) == 1 else np.asarray(dset["x"], dtype=np.float64)
    return samples, x


def read_uff(path: str | Path, *, record: int | None = None, node: int | None = None,
             direction: int | str | None = None, fs: float | None = None, unit: str | None = None,
             reference: bool = False) -> Record:
    """Read one time response from a UFF dataset 58 / 58b file.

    Parameters
    ----------
    path : str or Path
        The file.
    record : int, optional
        1-based record number (the order of :func:`list_records`).
    node, direction : optional
        Response node and direction (int -6..6 or a label such as ``+Y``), instead of ``record``.
    fs : float, optional
        Sampling rate [Hz], when known more precisely than the header's 6 digits; must agree with it.
    unit : str, optional
        Unit label for records that state none (must agree with the file's when it states one).
    reference : bool
        Read a reference time record (a tacho or force channel, e.g. ``Ref1  Voltage`` [V]): its quantity is
        taken as the file states it (``voltage``, ...; SI factor 1 unless the unit is a vibration unit), not
        checked. Without it, a reference time record is refused (``not_vibration``).

    Raises
    ------
    InvalidContentError, InvalidMetadataError, RecordSelectionError
        See :mod:`service.ingest.errors`.
    """
    p = Path(path)
    uff = _open_uff(p)
    full: dict[str, Any] | None = None
    error: InvalidContentError | None = None
    if len(uff.indices) == 1:
        # One record: read it once (a header-only pass would read the whole block too).
        try:
            full = uff.read(1)
            infos = [_info(1, full)]
        except InvalidContentError as exc:
            error = exc
            infos = [_info(1, uff.read(1, header_only=True))]
    else:
        infos = [_info(k, uff.read(k, header_only=True)) for k in range(1, len(uff.indices) + 1)]
    chosen = select_record(infos, record=record, node=node, direction=direction, filename=p.name)
    if chosen.kind == "reference" and not reference:
        raise InvalidContentError(
            f"record {chosen.number} of {p.name} is a reference time record ({chosen.label!r}, point {chosen.node}): "
            "not a vibration record (only the vibrometer's response time records can be a vibration channel)",
            code="not_vibration")
    if chosen.function_type != 1:
        raise InvalidContentError(
            f"record {chosen.number} of {p.name} is a {chosen.function_name} (UFF function type "
            f"{chosen.function_type}), not a time response (function type 1)", code="not_time_response")
    dset, fixed = _read_uff_full(uff, chosen, full, error)
    abscissa_type = int(dset.get("abscissa_spec_data_type") or 0)
    if abscissa_type in (18, 19, 20):
        raise InvalidContentError(
            f"record {chosen.number}: the abscissa is {UFF_DATA_TYPE_NAMES[abscissa_type]}, not time: not a time "
            "response", code="not_time_response")
    if reference:
        quantity, label = _describe_uff_quantity(dset)
        try:
            scale = _uff_quantity(dset)[2]
        except (InvalidContentError, InvalidMetadataError):
            scale = 1.0
    else:
        quantity, label, scale = _uff_quantity(dset, unit)
    samples, x = _uff_values(dset)
    t_unit = str(dset.get("abscissa_axis_units_lab") or "s").strip().lower()
    t_scale = TIME_UNITS.get(t_unit, 1.0)
    if x is None:
        dt_header = float(dset.get("abscissa_inc") or 0.0) * t_scale
        fs_value, fs_source = resolve_sampling_rate(dt_header, fs, rel_precision=UFF_DT_REL_PRECISION)
        t0 = float(dset.get("abscissa_min") or 0.0) * t_scale
    else:
        # Uneven-spacing storage: the abscissa must still be evenly spaced.
        t = x * t_scale
        resolution = 0.0 if dset.get("binary") else float(np.max(np.abs(t))) * UFF_DT_REL_PRECISION if t.size else 0
        dt_header = check_even_spacing(t, abs_tol=resolution)
        rel = (resolution / (dt_header * max(t.size - 1, 1))) if dt_header > 0 else 0.0
        fs_value, fs_source = resolve_sampling_rate(dt_header, fs, rel_precision=max(rel, 1e-12),
                                                    what="the file's time column")
        t0 = float(t[0]) if t.size else 0.0
    lenient = _byte_count_note(dset)
    if fixed:
        lenient = "pyuff could not read the binary block as its header describes it; read after pyuff.fix_58b"
    details = {
        **({"read_leniently": lenient, "header_byte_count": dset.get("n_bytes")} if lenient else {}),
        "function_type": chosen.function_type, "ord_data_type": int(dset.get("ord_data_type") or 0),
        "specific_data_type": int(dset.get("ordinate_spec_data_type") or 0), "header_dt": dt_header,
        "sampling_rate_source": fs_source, "id1": str(dset.get("id1") or "").strip(),
        "abscissa_spacing": "even" if x is None else "uneven", "fixed_with_fix_58b": fixed,
    }
    return Record(samples=samples, sampling_rate=fs_value, quantity=quantity, unit=label, si_scale=scale,
                  format="uff58b" if dset.get("binary") else "uff58", number=chosen.number, n_records=len(infos),
                  node=chosen.node, direction=chosen.direction, time_offset=t0,
                  start_time=_parse_uff_date(str(dset.get("id3") or "")), details=details)


def _byte_count_note(dset: Mapping[str, Any]) -> str | None:
    """Why a binary record was read leniently: its header's byte count (``n_bytes``) is not the size of the
    values the header describes -- ``num_pts`` points of 4 (ordinate data type 2, 5) or 8 bytes, two of them for
    complex ordinates (5, 6), one more for an uneven abscissa. None when it is (or for ASCII records)."""
    if not dset.get("binary") or dset.get("n_bytes") is None:
        return None
    ord_type = int(dset.get("ord_data_type") or 0)
    per_point = (2 if ord_type in (5, 6) else 1) + (1 if int(dset.get("abscissa_spacing", 1) or 0) == 0 else 0)
    expected = int(dset.get("num_pts") or 0) * (4 if ord_type in (2, 5) else 8) * per_point
    stated = int(dset["n_bytes"])
    if stated == expected:
        return None
    return (f"the 58b header announces {stated} bytes of data, but its {int(dset.get('num_pts') or 0)} values take "
            f"{expected}: read by the value count (which matches the file)")


def _value_count_ok(dset: Mapping[str, Any]) -> bool:
    n = int(dset.get("num_pts") or 0)
    data = dset.get("data")
    return data is not None and len(data) == n


def _read_uff_full(uff: _UffFile, info: RecordInfo, full: dict[str, Any] | None = None,
                   error: InvalidContentError | None = None) -> tuple[dict[str, Any], bool]:
    """The full dataset of ``info`` (``full`` if already read); binary files are retried once through
    ``pyuff.fix_58b`` when pyuff fails or yields another value count than the header's."""
    path = uff.path
    if full is None and error is None:
        try:
            full = uff.read(info.number)
        except InvalidContentError as exc:
            error = exc
    if full is not None:
        if _value_count_ok(full):
            return full, False
        held = 0 if full.get("data") is None else len(full["data"])
        error = InvalidContentError(
            f"{path.name}: truncated or corrupt record {info.number}: the header announces {info.n_samples} values, "
            f"the file holds {held}", code="truncated")
    if not info.binary or error is None:
        raise error
    import pyuff

    with tempfile.TemporaryDirectory(prefix="shimmylab-fix58b-") as tmp:
        fixed_path = Path(tmp) / path.name
        try:
            # fix_58b prints "fixed file saved as ..." to stdout (it would corrupt JSON written there). Swapping
            # sys.stdout is process-global, hence the lock; this path is rare (malformed files only).
            with _STDOUT_LOCK, contextlib.redirect_stdout(io.StringIO()):
                pyuff.fix_58b(str(path), fixed_filename=str(fixed_path))
            dset = _UffFile(fixed_path).read(info.number)
        except Exception:
            raise error from None
        if not _value_count_ok(dset):
            raise error
        return dset, True

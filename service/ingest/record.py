"""What every reader returns (:class:`Record`), and the rules common to all formats: detection of the format
from the content, and the sampling rate from the file's interval and a given rate."""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from service.ingest.errors import InvalidContentError, InvalidMetadataError, UnsupportedFormatError

#: Relative tolerance for a given sampling rate against the file's, and for snapping to integer Hz.
FS_REL_TOL = 1e-5
#: File-name suffixes of UFF files (a file so named that is not UFF is refused as corrupt).
_UFF_SUFFIXES = {".uff", ".unv", ".uf", ".58", ".bun"}


@dataclass(frozen=True)
class Record:
    """A time record read from a file.

    Attributes
    ----------
    samples : numpy.ndarray
        The values exactly as the file holds them [``unit``]; dtype ``<f8`` (``<f4`` for a
        single-precision 58b file).
    sampling_rate : float
        fs [Hz].
    quantity : str
        ``velocity``, ``displacement`` or ``acceleration``.
    unit : str
        The unit label as given (file header or caller).
    si_scale : float
        Factor from ``samples`` to SI (m/s, m, m/s^2) [SI unit / file unit].
    format : str
        ``uff58``, ``uff58b``, ``csv`` or ``txt``.
    number : int
        1-based number of the record among the file's records.
    n_records : int
        Number of records in the file.
    node, direction : int | None
        UFF response node and direction (None for text files).
    time_offset : float
        Time of the first sample [s].
    start_time : datetime | None
        Date and time of the record, if the file states it (UFF ID line 3).
    details : dict
        Header facts kept for provenance (function type, header dt, sampling-rate source, ...).
    """

    samples: np.ndarray
    sampling_rate: float
    quantity: str
    unit: str
    si_scale: float
    format: str
    number: int = 1
    n_records: int = 1
    node: int | None = None
    direction: int | None = None
    time_offset: float = 0.0
    start_time: datetime | None = None
    details: Mapping[str, Any] = field(default_factory=dict)

    @property
    def n_samples(self) -> int:
        """Number of samples [-]."""
        return int(self.samples.size)

    @property
    def duration(self) -> float:
        """Record length n / fs [s]."""
        return self.n_samples / self.sampling_rate

    @property
    def dtype(self) -> str:
        """numpy dtype string with byte order, e.g. ``<f8``."""
        return self.samples.dtype.str

    def si(self) -> np.ndarray:
        """The samples in SI units of the quantity (m/s, m or m/s^2), float64."""
        out = np.asarray(self.samples, dtype=np.float64)
        return out * self.si_scale if self.si_scale != 1.0 else out.copy()


def detect_format(path: str | Path) -> str:
    """``"uff"`` or ``"text"``, by content (the file name only breaks ties).

    Raises
    ------
    InvalidContentError
        ``code="empty"`` for an empty file; ``code="corrupt"`` for a UFF-named file that is not UFF.
    UnsupportedFormatError
        For binary content that is not UFF (e.g. a WAV or .npy file).
    """
    p = Path(path)
    with open(p, "rb") as fh:
        head = fh.read(65536)
    if not head.strip():
        raise InvalidContentError(f"{p.name}: the file is empty", code="empty")
    first = head.lstrip(b" \t\r\n\x00").split(b"\n", 1)[0].strip()
    if first == b"-1":
        return "uff"
    suffix = p.suffix.lower()
    if suffix in _UFF_SUFFIXES:
        raise InvalidContentError(f"{p.name}: not a valid UFF file: it does not start with the '    -1' "
                                  "delimiter line", code="corrupt")
    if b"\x00" in head or _binary_fraction(head) > 0.05:
        raise UnsupportedFormatError(
            f"{p.name}: unsupported file format; expected a UFF dataset 58/58b file (.uff, .unv) or a CSV/TXT "
            "file with a time and a value column (or one value column and the sampling rate)",
            code="unsupported_format")
    return "text"


def _binary_fraction(data: bytes) -> float:
    if not data:
        return 0.0
    text_bytes = set(range(32, 127)) | {9, 10, 13} | set(range(128, 256))
    return sum(b not in text_bytes for b in data) / len(data)


def resolve_sampling_rate(dt: float, given: float | None, *, rel_precision: float,
                          what: str = "the file's sampling interval") -> tuple[float, str]:
    """The sampling rate [Hz] of a record whose interval ``dt`` [s] is known to ``rel_precision``.

    A ``given`` rate [Hz] that agrees with 1/dt within the precision (plus :data:`FS_REL_TOL`) is used as is
    (it is the more precise one); one that disagrees is refused. Without one, 1/dt is snapped to the
    nearest integer Hz when within that tolerance. Returns (fs, source), source ``given``, ``integer`` or
    ``file``.
    """
    if not (math.isfinite(dt) and dt > 0):
        raise InvalidContentError(f"invalid sampling interval dt = {dt!r} s in the file: expected > 0",
                                  code="sampling_interval")
    fs_file = 1.0 / dt
    tol = rel_precision + FS_REL_TOL
    if given is not None:
        if not (math.isfinite(given) and given > 0):
            raise InvalidMetadataError(f"sampling rate {given!r} Hz: expected a number > 0", code="fs",
                                       field="sampling_rate")
        if abs(given * dt - 1.0) > tol:
            raise InvalidMetadataError(
                f"sampling rate {given:g} Hz given, but {what} is dt = {dt:.6g} s, i.e. {fs_file:.6g} Hz",
                code="fs_mismatch", field="sampling_rate")
        return float(given), "given"
    nearest = round(fs_file)
    if nearest > 0 and abs(nearest * dt - 1.0) <= tol:
        return float(nearest), "integer"
    return fs_file, "file"

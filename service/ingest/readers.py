"""Reading a bench record from a file, whatever its format: the dispatcher over :mod:`service.ingest.uff` and
:mod:`service.ingest.text`. Readers check what only the file can tell (format, record selection, function
type, quantity, even sampling, value count); :mod:`service.ingest.validate` checks the samples themselves.
"""

from __future__ import annotations

from pathlib import Path

from service.ingest.errors import RecordSelectionError
from service.ingest.record import Record, detect_format
from service.ingest.text import read_text
from service.ingest.uff import read_uff


def read_record(path: str | Path, *, record: int | None = None, node: int | None = None,
                direction: int | str | None = None, fs: float | None = None, unit: str | None = None) -> Record:
    """Read a record from a UFF 58/58b or CSV/TXT file (format detected from the content).

    Parameters are those of :func:`read_uff` and :func:`read_text`; ``record``/``node``/``direction`` only
    apply to UFF files; for a text file ``record`` is the 1-based value column (a table with a time column and
several value columns).
    """
    p = Path(path)
    kind = detect_format(p)
    if kind == "uff":
        return read_uff(p, record=record, node=node, direction=direction, fs=fs, unit=unit)
    if node is not None or direction is not None:
        raise RecordSelectionError(f"{p.name} is a text file: a node or direction does not apply (select a value "
                                   "column by its record number)", code="record_selection", field="record")
    # A text record number is a value column (1 = the only one, or the first after the time column).
    return read_text(p, fs=fs, unit=unit, column=record)

"""How a table is written: as CSV text (streamed, formula-safe), a pandas DataFrame, Parquet bytes, or the HTTP
answer of an export; and :class:`Column`, what every table of :mod:`service.tables_export` is made of.

A table is a sequence of :class:`Column` (name, kind, getter) and an iterable of rows (the API's JSON documents,
or rows derived from them); the writers here never know which table they write.

Values are the API's numbers unchanged: CSV cells hold ``repr(float)`` (the shortest text that reads back to
the same double), missing values are empty cells. Text is unchanged too, but for one thing: a user's text
(:data:`USER_TEXT`: label, operator, notes, file and gear names) that begins with ``=``, ``+``, ``-``, ``@``, a
tab or a carriage return (a label ``=HYPERLINK(...)``, notes ``- rerun``) gets a leading ``'`` in the CSV, so
that a spreadsheet shows it as text instead of running it as a formula (:data:`FORMULA_PREFIXES`); only such a
cell reads back with that ``'`` (the DataFrames and Parquet keep the text as stored).
``pandas.read_csv(..., float_precision="round_trip")`` gives back exactly the frame of ``.to_frame()``; pandas'
default float parser may differ in the last bit. dtypes follow what ``read_csv`` infers: float64 for
quantities (NaN when missing), int64 for counts and ids (float64 when one is missing), bool for flags (object
when one is missing), text as object (NaN when missing or empty; a text column that is empty throughout is
float64 NaN). Lists (quality flags) are one text cell joined with ``;``. Where ``read_csv`` cannot know better
it differs: a table without rows reads back with every column object (the frame keeps the dtypes above), and a
user's text that reads as a number or as pandas' missing marks (a label ``007`` or ``NA``) reads back as one;
``read_csv(..., dtype={"label": str}, keep_default_na=False, na_values=[""])`` keeps such text.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Iterable, Iterator, Mapping, Sequence
from dataclasses import dataclass
from functools import partial
from typing import Any, Literal

Kind = Literal["int", "float", "bool", "str"]
Row = Mapping[str, Any]
#: Rows per CSV chunk of a streamed export [-].
CSV_CHUNK_ROWS = 500
#: The first characters that make a spreadsheet read a cell as a formula (OWASP, CSV injection); a text cell of
#: the CSV that starts with one of them is written with a leading ``'``.
FORMULA_PREFIXES = ("=", "+", "-", "@", "\t", "\r")
#: The text columns a user writes (upload metadata, file names, gear names); the server's own text (units such as
#: ``-``, roles, class names) is written as it is.
USER_TEXT = frozenset({"label", "gear", "operator", "notes", "source_filename"})


@dataclass(frozen=True)
class Column:
    """One column of a table: its name (unit suffix included), kind and where its value comes from."""

    name: str
    kind: Kind
    get: Callable[[Row], Any]


def _cell(kind: Kind, value: Any) -> Any:
    """The CSV cell of a value: empty when missing, ``repr`` of a float (lossless), True/False."""
    if value is None:
        return ""
    if kind == "float":
        v = float(value)
        return repr(v) if math.isfinite(v) else ""
    if kind == "int":
        return str(int(value))
    if kind == "bool":
        return "True" if value else "False"
    return str(value)


def _user_cell(value: Any) -> str:
    """The CSV cell of a user's text (:data:`USER_TEXT`): a leading ``'`` where a spreadsheet would see a formula."""
    text = _cell("str", value)
    return "'" + text if text.startswith(FORMULA_PREFIXES) else text


def csv_chunks(columns: Sequence[Column], rows: Iterable[Row], chunk_rows: int = CSV_CHUNK_ROWS) -> Iterator[str]:
    """The CSV text of ``rows`` (header first), in chunks of ``chunk_rows`` rows: a streamed export holds one
    chunk at a time."""
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow([c.name for c in columns])
    cells = [_user_cell if c.kind == "str" and c.name in USER_TEXT else partial(_cell, c.kind) for c in columns]
    n = 0
    for row in rows:
        writer.writerow([cell(c.get(row)) for cell, c in zip(cells, columns, strict=True)])
        n += 1
        if n % chunk_rows == 0:
            yield buf.getvalue()
            buf.seek(0)
            buf.truncate()
    if buf.tell():
        yield buf.getvalue()


def csv_text(columns: Sequence[Column], rows: Iterable[Row]) -> str:
    """The whole CSV text of ``rows``."""
    return "".join(csv_chunks(columns, rows))


def _series(kind: Kind, values: list[Any]) -> Any:
    import numpy as np

    if kind == "float":
        return np.asarray([math.nan if v is None else float(v) for v in values], dtype=np.float64)
    if kind == "int":
        if any(v is None for v in values):
            return np.asarray([math.nan if v is None else float(v) for v in values], dtype=np.float64)
        return np.asarray([int(v) for v in values], dtype=np.int64)
    if kind == "bool":
        if any(v is None for v in values):
            return np.asarray([math.nan if v is None else bool(v) for v in values], dtype=object)
        return np.asarray([bool(v) for v in values], dtype=bool)
    text = [math.nan if v is None or v == "" else str(v) for v in values]
    if all(isinstance(v, float) for v in text):
        return np.asarray(text, dtype=np.float64)
    return np.asarray(text, dtype=object)


def frame(columns: Sequence[Column], rows: Iterable[Row]) -> Any:
    """A pandas DataFrame of ``rows`` with the dtypes of the module docstring (those ``read_csv`` gives)."""
    import pandas as pd

    rows = list(rows)
    return pd.DataFrame({c.name: _series(c.kind, [c.get(r) for r in rows]) for c in columns},
                        columns=[c.name for c in columns])


def parquet_available() -> bool:
    """True when a Parquet engine (pyarrow, the ``parquet`` extra) is installed."""
    import importlib.util

    return importlib.util.find_spec("pyarrow") is not None


def parquet_bytes(columns: Sequence[Column], rows: Iterable[Row]) -> bytes:
    """The Parquet file of :func:`frame` (needs pyarrow)."""
    out = io.BytesIO()
    frame(columns, rows).to_parquet(out, index=False)
    return out.getvalue()


#: Media types of the table formats.
TABLE_MEDIA = {"csv": "text/csv; charset=utf-8", "parquet": "application/vnd.apache.parquet"}


def table_response(columns: Sequence[Column], rows: Iterable[Row], fmt: str, filename: str) -> Any:
    """The HTTP answer of a table export: CSV streamed chunk by chunk, or a Parquet file (422
    ``parquet_unavailable`` without pyarrow). ``filename`` without its extension."""
    from starlette.responses import Response, StreamingResponse

    from service.api.errors import ApiError

    headers = {"Content-Disposition": f'attachment; filename="{filename}.{fmt}"'}
    if fmt == "parquet":
        if not parquet_available():
            raise ApiError(422, "parquet_unavailable", "format=parquet needs pyarrow on the server (install "
                           "shimmylab[parquet]); format=csv has the same columns", field="format")
        return Response(parquet_bytes(columns, rows), media_type=TABLE_MEDIA["parquet"], headers=headers)
    return StreamingResponse(csv_chunks(columns, rows), media_type=TABLE_MEDIA["csv"], headers=headers)

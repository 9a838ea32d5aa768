"""Small helpers every layer of the service shares: JSON numbers, the code version, UTC timestamps.

One copy of each, so that a route, a presenter, a job and the CLI clean numbers and stamp times the
same way.
"""

from __future__ import annotations

import math
from datetime import UTC, datetime
from importlib.metadata import PackageNotFoundError, version
from typing import Any

from sqlalchemy import DateTime
from sqlalchemy.types import TypeDecorator

from calibration._numbers import finite_or_none

__all__ = ["ID_PATTERN", "MAX_ID", "UTCDateTime", "code_version", "decimal_pattern", "finite_or_none", "jsonable",
           "utcnow"]

#: Largest id, version or count a request may name [-]: the id columns are 32-bit integers on PostgreSQL (and a
#: larger integer overflows SQLite's 64-bit ones), so every path, query and body field that holds one is bounded by
#: this one constant.
MAX_ID = 2**31 - 1


def decimal_pattern(top: int) -> str:
    """A regular expression (no anchors) of the decimal integers 1..``top`` without leading zeros, for schemas
    whose field is a string that may hold an id (``latest``, ``nominal`` or an id)."""
    digits = str(top)
    parts = [f"[1-9][0-9]{{0,{len(digits) - 2}}}"] if len(digits) > 1 else []
    for i, d in enumerate(digits):
        lowest = 1 if i == 0 else 0
        if int(d) > lowest:
            rest = len(digits) - i - 1
            parts.append(digits[:i] + f"[{lowest}-{int(d) - 1}]" + (f"[0-9]{{{rest}}}" if rest else ""))
    parts.append(digits)
    return "|".join(parts)


#: The ids 1..:data:`MAX_ID` as a pattern.
ID_PATTERN = decimal_pattern(MAX_ID)


def jsonable(x: Any) -> Any:
    """``x`` made JSON-safe, recursively: numpy scalars and arrays become Python numbers and lists,
    non-finite floats become None, mapping keys become strings, and anything else is left to ``str``."""
    if isinstance(x, dict):
        return {str(k): jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [jsonable(v) for v in x]
    if isinstance(x, bool) or x is None or isinstance(x, str):
        return x
    if isinstance(x, int):
        return x
    if hasattr(x, "tolist") and not isinstance(x, float):  # numpy arrays and scalars
        return jsonable(x.tolist())
    if isinstance(x, datetime):
        return x.isoformat()
    try:
        f = float(x)
    except (TypeError, ValueError):
        return str(x)
    return f if math.isfinite(f) else None


def code_version() -> str:
    """The installed shimmylab version ("0+unknown" in a source tree that was never installed)."""
    try:
        return version("shimmylab")
    except PackageNotFoundError:  # pragma: no cover - source tree without install
        return "0+unknown"


def utcnow() -> datetime:
    """Current time, timezone-aware UTC."""
    return datetime.now(UTC)


class UTCDateTime(TypeDecorator):
    """A timestamp column that always returns timezone-aware UTC datetimes.

    PostgreSQL keeps the offset (``timestamptz``); SQLite stores naive text and would hand back a naive
    datetime, which serialises without an offset. Values are converted to UTC on the way in and marked
    UTC on the way out (a naive value is taken as UTC), so every timestamp the API shows is RFC 3339 with an offset.
    """

    impl = DateTime(timezone=True)
    cache_ok = True

    def process_bind_param(self, value: datetime | None, dialect: Any) -> datetime | None:  # noqa: ANN401
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)

    def process_result_value(self, value: datetime | None, dialect: Any) -> datetime | None:  # noqa: ANN401
        if value is None:
            return None
        return value.replace(tzinfo=UTC) if value.tzinfo is None else value.astimezone(UTC)

"""Numbers as JSON takes them: a float, or None where there is none (missing, NaN, infinite).

The one copy of the NaN -> None rule that the science layer's ``to_dict`` methods and the service's presenters,
tables and CLI share (re-exported by :mod:`service.common`).
"""

from __future__ import annotations

import math
from typing import Any

__all__ = ["finite_or_none"]


def finite_or_none(x: Any) -> float | None:
    """``x`` as a float, or None when it is None, NaN, infinite or not a number (JSON has no NaN)."""
    if x is None:
        return None
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None

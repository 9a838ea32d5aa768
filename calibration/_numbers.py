"""Numbers as JSON takes them: a float, or None where there is none (missing, NaN, infinite).

The one copy of the NaN -> None rule that the science layer's ``to_dict`` methods and the service's presenters,
tables and CLI share (re-exported by :mod:`service.common`), and of the conversion of nested numpy values to
plain Python (:func:`plain`).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["finite_or_none", "plain"]


def finite_or_none(x: Any) -> float | None:
    """``x`` as a float, or None when it is None, NaN, infinite or not a number (JSON has no NaN)."""
    if x is None:
        return None
    try:
        f = float(x)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def plain(x: Any, *, finite: bool = False) -> Any:
    """``x`` with plain Python values, recursively: mapping keys as strings, tuples as lists, numpy arrays as
    lists and numpy scalars as Python numbers, complex numbers as ``[re, im]``. With ``finite``, NaN and
    infinite floats become None (:func:`finite_or_none`, strict JSON); else they are kept."""
    if isinstance(x, dict):
        return {str(k): plain(v, finite=finite) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [plain(v, finite=finite) for v in x]
    if isinstance(x, np.ndarray):
        return plain(x.tolist(), finite=finite)
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, complex):
        return plain([x.real, x.imag], finite=finite)
    if finite and isinstance(x, float):
        return finite_or_none(x)
    return x

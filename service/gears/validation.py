"""Validating a gear file without storing it: the name rule (:func:`check_name`), the size limit, the TOML and the
schema of :mod:`calibration.gear` (:func:`parse`), the nominal condition evaluable (:func:`check_usable`); and
reading a stored row back as a :class:`~calibration.gear.Gear` (:func:`load`)."""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping
from typing import Any

import numpy as np

from calibration.errors import GearFileError, ShimmyError
from calibration.gear import Gear, check_domain, gear_from_dict, renamed_keys_read
from service import tables
from service.gears import describe
from service.gears.errors import GearTooLargeError, InvalidGearError

#: Default size limit of a gear file [bytes] (the setting ``max_gear_bytes``).
MAX_GEAR_BYTES = 256 * 1024
#: A gear name: letters, digits, ``_ . -``, starting with a letter or digit, at most 200 characters.
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,199}"
#: :data:`NAME_PATTERN` compiled: ``NAME.fullmatch(name)`` says whether ``name`` can be a gear's name.
NAME = re.compile(NAME_PATTERN)


def check_name(name: str) -> str:
    """``name`` if it is a valid gear name (:data:`NAME_PATTERN`), else :class:`InvalidGearError` (key ``name``)."""
    if not isinstance(name, str) or not NAME.fullmatch(name):
        raise InvalidGearError(f"gear name {str(name)[:200]!r}: expected 1-200 letters, digits, '_', '.' or '-', "
                               "starting with a letter or digit", key="name")
    return name


def parse(text: str | bytes, *, name: str | None = None, default_name: str | None = None, source: str = "<upload>",
          max_bytes: int = MAX_GEAR_BYTES) -> Gear:
    """Validate a gear file's text without storing it.

    Parameters
    ----------
    text : str or bytes
        The TOML text (bytes must be UTF-8).
    name : str, optional
        The gear's name, given explicitly: a different ``[gear] name`` in the file is an error.
    default_name : str, optional
        The name when the file has no ``[gear] name`` and ``name`` is not given (e.g. the file stem).
    source : str
        Shown in the error messages (file name or ``<upload>``).
    max_bytes : int
        Size limit [bytes].

    Raises
    ------
    InvalidGearError
        Naming the key at fault (``key`` "" when the file as a whole is bad) and what is expected.
    """
    size = len(text.encode("utf-8") if isinstance(text, str) else text)
    if size > max_bytes:
        raise GearTooLargeError(f"{source}: the gear file is {size:,} bytes; the limit is {max_bytes:,} bytes "
                                "(setting SHIMMYLAB_MAX_GEAR_BYTES; a commented gear file is about 5 kB)", key="file")
    if isinstance(text, bytes):
        try:
            text = text.decode("utf-8")
        except UnicodeDecodeError as exc:
            raise InvalidGearError(f"{source}: not UTF-8 text ({exc.reason} at byte {exc.start}); expected a TOML "
                                   "gear file", key="") from None
    if "\x00" in text:
        raise InvalidGearError(f"{source}: not valid TOML: NUL character at offset {text.index(chr(0))}", key="")
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise InvalidGearError(f"{source}: not valid TOML: {exc}", key="") from None
    except RecursionError:
        raise InvalidGearError(f"{source}: not valid TOML for a gear file: arrays or tables nested too deeply",
                               key="") from None
    meta = data.get("gear", {})
    file_name = meta.get("name") if isinstance(meta, Mapping) else None
    if isinstance(file_name, str) and name is not None and file_name != name:
        raise InvalidGearError(f"{source}: [gear] name = {file_name!r} differs from the name given, {name!r}; "
                               "leave one out", key="name")
    chosen = None if file_name is not None else (name or default_name)
    if file_name is None and chosen is None:
        raise InvalidGearError(f"{source}: missing key [gear] name (text: the gear's name, e.g. \"my-gear\")",
                               key="name")
    if chosen is not None:
        check_name(chosen)
    try:
        gear = gear_from_dict(data, name=chosen, source=source, text=text)
    except GearFileError as exc:
        raise InvalidGearError(str(exc), key=exc.key) from None
    check_name(gear.name)
    check_usable(gear)
    return gear


#: Condition field of :func:`calibration.gear.check_domain` -> the gear-file key that sets its nominal value.
_NOMINAL_KEY = {"strut_outer_length": "L1", "speed": "speed", "load": "load", "p_L": "p_L", "p_R": "p_R"}


def _non_finite(value: Any, path: str = "") -> str | None:
    """The path of the first non-finite float in a JSON-like tree, or None."""
    if isinstance(value, float):
        return None if math.isfinite(value) else path
    if isinstance(value, Mapping):
        items = value.items()
    elif isinstance(value, list | tuple):
        items = enumerate(value)
    else:
        return None
    for k, v in items:
        found = _non_finite(v, f"{path}.{k}" if path else str(k))
        if found is not None:
            return found
    return None


def check_usable(gear: Gear) -> dict[str, Any]:
    """Evaluate ``gear`` at its own nominal condition, as every later use will: the condition within the model's
    physical domain (:func:`calibration.gear.check_domain`: bounds and the tyre law F_zi < k_vi R / 2.25), and
    the :func:`derived` quantities (strut stiffness, nominal modes) finite.

    Returns
    -------
    dict
        The :func:`derived` quantities.

    Raises
    ------
    InvalidGearError
        Naming the key whose value makes the gear unusable (``""`` when no single key is to blame).
    """
    violations = check_domain(gear, {})
    if violations:
        v = violations[0]
        raise InvalidGearError(f"{gear.source}: the gear's nominal condition is outside the model's domain: "
                               f"{v.message}", key=_NOMINAL_KEY.get(v.field, v.field))
    try:
        out = describe.derived(gear)
    except (ShimmyError, ArithmeticError, np.linalg.LinAlgError) as exc:
        raise InvalidGearError(f"{gear.source}: the model cannot be evaluated at the gear's nominal condition: "
                               f"{exc}", key=getattr(exc, "field", None) or getattr(exc, "key", None) or "") from None
    bad = _non_finite(out)
    if bad is not None:
        raise InvalidGearError(f"{gear.source}: the derived quantity {bad} is not finite at the gear's nominal "
                               "condition; check the inertias, stiffnesses and damping of the file", key="")
    return out


def load(row: tables.Gear) -> Gear:
    """The :class:`~calibration.gear.Gear` of a stored row (its exact text; source ``db:gear/NAME@vN``); a file
    stored before an ``[envelope]`` key was renamed is read under the new name
    (:func:`calibration.gear.renamed_keys_read`), its text and hash unchanged."""
    return gear_from_dict(renamed_keys_read(tomllib.loads(row.content)), name=row.name,
                          source=f"db:gear/{row.name}@v{row.version}", text=row.content)


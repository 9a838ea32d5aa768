"""The one home of the public names of the model's conditions and parameters: symbols, units, aliases, axes.

Every layer (the science functions, the REST API, the CLI, the JSON they write) names a quantity by its
public name below; the paper's symbol and older spellings are accepted as aliases. Spelling rule
(DESIGN.md "names say what a thing is"): descriptive snake case, the symbol in the docstring.

| public name          | symbol | unit | aliases (accepted)              | deprecated (one release)       |
|----------------------|--------|------|---------------------------------|--------------------------------|
| ``speed``            | V      | m/s  | ``v``, ``V``                    |                                |
| ``load``             | F_z    | N    | ``F_z``, ``Fz``, ``fz``         |                                |
| ``strut_outer_length`` | L1   | m    | ``l1``, ``L1``                  | ``strut_length`` (API), ``--l1`` (CLI) |
| ``pressure``         | p      | -    | ``p``  (sets p_L = p_R)         |                                |
| ``p_L``, ``p_R``     |        | -    | ``p_l``, ``p_r``                |                                |
| ``z_m``              | z_m    | m    |                                 |                                |
| ``sampling_rate``    | fs     | Hz   | ``fs``                          |                                |

``strut_outer_length`` is L1 of MODEL.md section 4 (the outer-cylinder free length, Eqs. (19)-(20)); the
shorter ``strut_length`` of the first prediction and map routes is a deprecated alias: a strut's length is
not L1.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from calibration.errors import ShimmyError
from calibration.gear import BENCH_SCHEMA, SCHEMA, SWITCH_VALUES, SWITCHES

__all__ = [
    "ALIASES", "DEPRECATED", "PLANE_CONDITIONS", "QUANTITIES", "ParameterError", "Quantity", "canonical_name",
    "canonical_parameter", "condition_kwargs", "model_kwargs", "parameter_unit", "parse_axis", "parse_range",
]


class ParameterError(ShimmyError):
    """An unknown parameter name or a malformed axis/range."""


@dataclass(frozen=True)
class Quantity:
    """A named condition or parameter.

    Attributes
    ----------
    name : str
        Public name (API fields, CLI flags with ``-`` for ``_``, JSON keys).
    symbol : str
        Symbol of MODEL.md / BENCH.md.
    unit : str
        SI unit (``-`` for a ratio).
    description : str
        What it is, for help texts and error messages.
    aliases : tuple[str, ...]
        Other accepted spellings.
    deprecated : tuple[str, ...]
        Spellings accepted for one more release (the API's ``strut_length``).
    """

    name: str
    symbol: str
    unit: str
    description: str
    aliases: tuple[str, ...] = ()
    deprecated: tuple[str, ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        """Every accepted spelling, the public name first."""
        return (self.name, *self.aliases, *self.deprecated)


QUANTITIES: dict[str, Quantity] = {q.name: q for q in (
    Quantity("speed", "V", "m/s", "rolling (flywheel surface) speed", ("v", "V")),
    Quantity("load", "F_z", "N", "total vertical load on both wheels", ("F_z", "Fz", "fz")),
    Quantity("strut_outer_length", "L1", "m", "strut outer-cylinder free length", ("l1", "L1"), ("strut_length",)),
    Quantity("pressure", "p", "-", "tyre pressure / rated pressure, both tyres (p_L = p_R)", ("p",)),
    Quantity("p_L", "p_L", "-", "left tyre pressure / rated pressure", ("p_l",)),
    Quantity("p_R", "p_R", "-", "right tyre pressure / rated pressure", ("p_r",)),
    Quantity("z_m", "z_m", "m", "vibrometer spot distance below the clamp"),
    Quantity("sampling_rate", "fs", "Hz", "sampling rate of the record", ("fs",)),
)}
#: Every accepted spelling -> public name.
ALIASES: dict[str, str] = {alias: q.name for q in QUANTITIES.values() for alias in q.names}
#: Deprecated spelling -> public name (still accepted; documented for removal in the next release).
DEPRECATED: dict[str, str] = {alias: q.name for q in QUANTITIES.values() for alias in q.deprecated}
#: The operating conditions that are keywords of :func:`calibration.model.model_parameters` as they are.
PLANE_CONDITIONS = ("speed", "load", "strut_outer_length")
_PLANE = (*PLANE_CONDITIONS, "pressure")
#: Units of the derived stiffnesses and of the calibrated coefficients that are no gear-file key of SCHEMA:
#: c_theta = C_theta + C_sh (BENCH.md section 1) and the bench's disturbance level q (BENCH.md section 2).
_UNITS = {"K_theta": "N m/rad", "K_phi": "N/m", "k_lambda": "-", "c_theta": SCHEMA["C_theta"].unit,
          "q": BENCH_SCHEMA["q"].unit}


def canonical_name(name: str) -> str:
    """Public name of any accepted spelling in :data:`QUANTITIES` (``l1`` -> ``strut_outer_length``); else as is."""
    return ALIASES.get(name, name)


def canonical_parameter(name: str) -> str:
    """Canonical name of a sweep/plane parameter.

    ``speed``, ``load``, ``strut_outer_length`` (aliases ``l1``/``L1``, deprecated ``strut_length``), ``pressure``
    (both tyres), or any continuous gear-file key or switch (``p_L``, ``C_sh``, ``k_lambda``, ``K_theta``, ...).

    Raises
    ------
    ParameterError
        For an unknown name or a discrete switch (``c_sh``, ``g``, ...).
    """
    canon = ALIASES.get(name, name)
    if canon in _PLANE:
        return canon
    if canon in SWITCH_VALUES:
        raise ParameterError(f"{name!r} is a discrete switch ({SWITCHES[canon]}); it cannot be a continuous parameter")
    if canon in SCHEMA or canon in SWITCHES or canon in ("K_theta", "K_phi"):
        return canon
    raise ParameterError(f"unknown parameter {name!r}; expected speed, load, strut_outer_length (l1), pressure, "
                         f"K_theta, K_phi or a gear-file key/switch ({', '.join([*SCHEMA, 'k_lambda'])})")


def parameter_unit(name: str) -> str:
    """SI unit of the canonical parameter ``name`` (for axis labels and messages)."""
    if name in QUANTITIES:
        return QUANTITIES[name].unit
    if name in _UNITS:
        return _UNITS[name]
    return SCHEMA[name].unit if name in SCHEMA else "-"


def model_kwargs(name: str, value: Any) -> dict[str, Any]:
    """Keyword arguments of :func:`calibration.model.model_parameters` that set the canonical parameter
    ``name`` to ``value`` [SI unit of ``name``, scalar or array] (``pressure`` sets p_L and p_R)."""
    if name == "pressure":
        return {"p_L": value, "p_R": value}
    return {name: value}


def condition_kwargs(conditions: Mapping[str, Any]) -> dict[str, Any]:
    """Keyword arguments of :func:`calibration.model.model_parameters` for named conditions.

    Names as in :func:`canonical_parameter` (aliases ``l1``, ``pressure``, ...); None values are dropped.
    """
    out: dict[str, Any] = {}
    for key, value in conditions.items():
        if value is not None:
            out.update(model_kwargs(canonical_parameter(key), value))
    return out


def parse_range(text: str) -> tuple[float, float]:
    """``text`` of the form ``LO:HI`` -> (lo, hi) [SI units], finite with lo < hi.

    Raises
    ------
    ParameterError
        Not two numbers, not finite, or lo >= hi.
    """
    parts = text.split(":")
    if len(parts) != 2:
        raise ParameterError(f"{text!r}: expected LO:HI, e.g. 1:250")
    try:
        lo, hi = float(parts[0]), float(parts[1])
    except ValueError:
        raise ParameterError(f"{text!r}: expected two numbers LO:HI") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
        raise ParameterError(f"{text!r}: expected finite LO < HI")
    return lo, hi


def parse_axis(text: str) -> tuple[str, float, float]:
    """``text`` of the form ``NAME:LO:HI`` -> (canonical parameter, lo, hi) [SI units]; the axis syntax of
    the CLI and the API.

    Raises
    ------
    ParameterError
        Malformed, an unknown parameter, or not finite LO < HI.
    """
    name, sep, rest = text.partition(":")
    if not sep or rest.count(":") != 1:
        raise ParameterError(f"{text!r}: expected NAME:LO:HI, e.g. speed:5:20")
    canon = canonical_parameter(name.strip())
    lo, hi = parse_range(rest)
    return canon, lo, hi

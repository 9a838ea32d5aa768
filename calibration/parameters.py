"""The one home of the public names of the model's conditions and parameters: symbols, units, aliases, axes,
and the physical bounds of the operating conditions.

Every layer (the science functions, the REST API, the CLI, the JSON they write) names a quantity by its
public name below; the paper's symbol and other spellings are accepted as aliases. Spelling rule
(DESIGN.md "names say what a thing is"): descriptive snake case, the symbol in the docstring.

| public name            | symbol | unit | aliases (accepted)           | physical bounds (:data:`BOUNDS`) |
|------------------------|--------|------|------------------------------|----------------------------------|
| ``speed``              | V      | m/s  | ``v``, ``V``                 | [0.01, 300]                      |
| ``load``               | F_z    | N    | ``F_z``, ``Fz``, ``fz``      | [0.1, 1e7]                       |
| ``strut_outer_length`` | L1     | m    | ``l1``, ``L1``               | [0.01, 10]                       |
| ``pressure``           | p      | -    | ``p``  (sets p_L = p_R)      | [0.05, 3.5]                      |
| ``p_L``, ``p_R``       |        | -    | ``p_l``, ``p_r``             | [0.05, 3.5]                      |
| ``z_m``                | z_m    | m    |                              | [0.001, 10]                      |
| ``sampling_rate``      | fs     | Hz   | ``fs``                       | [1, 1e7]                         |
| ``rim_radius``         | R_fw   | m    |                              | [0.05, 5]                        |
| ``mains_frequency``    | f_mains| Hz   |                              | [10, 1000]                       |

``strut_outer_length`` is L1 of MODEL.md section 4 (the outer-cylinder free length, Eqs. (19)-(20)); a strut's
length is not L1, so no name of L1 says ``strut_length`` (that spelling of the first prediction and map routes
was removed before the first release: the API refuses it as an unknown field).

The glossary and the physical bounds (:data:`BOUNDS`, the reasons for each) live in the leaf module
:mod:`calibration.quantities`; this module re-exports them and adds what needs the gear file's schema.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import Any

from calibration.gear import BENCH_SCHEMA, SCHEMA, SWITCH_VALUES, SWITCHES
from calibration.quantities import (
    ALIASES,
    BOUNDS,
    PLANE_CONDITIONS,
    QUANTITIES,
    REMOVED_NAMES,
    Bounds,
    ParameterError,
    Quantity,
)

__all__ = [
    "ALIASES", "BOUNDS", "PLANE_CONDITIONS", "QUANTITIES", "REMOVED_NAMES", "Bounds", "ParameterError", "Quantity",
    "canonical_name", "canonical_parameter", "condition_kwargs", "model_kwargs", "parameter_unit", "parse_axis",
    "parse_range",
]


_PLANE = (*PLANE_CONDITIONS, "pressure")


def _units() -> dict[str, str]:
    """Units of the derived stiffnesses and of the calibrated coefficients that are no gear-file key of SCHEMA:
    c_theta = C_theta + C_sh (BENCH.md section 1) and the bench's disturbance level q (BENCH.md section 2)."""
    return {"K_theta": "N m/rad", "K_phi": "N/m", "k_lambda": "-", "c_theta": SCHEMA["C_theta"].unit,
            "q": BENCH_SCHEMA["q"].unit}


def canonical_name(name: str) -> str:
    """Public name of any accepted spelling in :data:`QUANTITIES` (``l1`` -> ``strut_outer_length``); else as is."""
    return ALIASES.get(name, name)


def canonical_parameter(name: str) -> str:
    """Canonical name of a sweep/plane parameter.

    ``speed``, ``load``, ``strut_outer_length`` (aliases ``l1``/``L1``), ``pressure`` (both tyres), or any
    continuous gear-file key or switch (``p_L``, ``C_sh``, ``k_lambda``, ``K_theta``, ...).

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
    units = _units()
    if name in units:
        return units[name]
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

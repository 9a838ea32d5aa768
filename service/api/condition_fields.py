"""Field types of the operating conditions in the REST API's requests: one type per quantity, with its description
from the glossary and its bounds from the one bounds table (:data:`calibration.parameters.QUANTITIES`,
:data:`calibration.parameters.BOUNDS`).

    from pydantic import BaseModel
    from service.api.condition_fields import Load, Speed, optional

    class SomeQuery(BaseModel):
        speed: Speed                                        # required, within the bounds, finite
        load: Load | None = optional("load", "default the gear's")    # or None

A value outside the bounds, or not finite, is a 422 naming the field, before any gear is read; the gear's envelope
narrows the bounds afterwards (:func:`calibration.gear.check_condition`). The run upload
(:class:`service.ingest.metadata.RunMetadata`) and the gear file (:data:`calibration.gear.SCHEMA`) read the same
table, so that a condition is accepted or refused alike everywhere.
"""

from __future__ import annotations

from typing import Annotated, Any

from pydantic import AliasChoices, Field

from calibration.parameters import QUANTITIES

__all__ = ["Load", "Pressure", "Speed", "SpotDistance", "StrutOuterLength", "condition_type", "describe", "optional"]


def describe(name: str, note: str = "") -> str:
    """The description of the quantity ``name`` in the glossary (:meth:`calibration.parameters.Quantity.describe`),
    with its symbol and unit, e.g. ``total vertical load on both wheels F_z [N]``, and ``note`` after a semicolon."""
    return QUANTITIES[name].describe(note)


def optional(name: str, note: str, *, other_names: bool = False) -> Any:
    """The field of the quantity ``name`` where a request may leave it out: default None, described by
    :func:`describe` with ``note``; with ``other_names`` it is also read under the glossary's other names of the
    quantity (``l1``, ``L1`` for ``strut_outer_length``)."""
    if other_names:
        return Field(None, validation_alias=AliasChoices(*QUANTITIES[name].names), description=describe(name, note))
    return Field(None, description=describe(name, note))


def condition_type(name: str) -> Any:
    """The field type of the quantity ``name``: a finite float within its bounds (closed) [its unit], described by
    :func:`describe`."""
    bounds = QUANTITIES[name].bounds
    if bounds is None:
        raise KeyError(f"{name!r} has no physical bounds in calibration.parameters.BOUNDS")
    return Annotated[float, Field(ge=bounds.lo, le=bounds.hi, allow_inf_nan=False, description=describe(name))]


#: Strut outer-cylinder free length L1 [m].
StrutOuterLength = condition_type("strut_outer_length")
#: Rolling (flywheel surface) speed V [m/s]; also the ends of a speed range.
Speed = condition_type("speed")
#: Total vertical load on both wheels F_z [N].
Load = condition_type("load")
#: Tyre pressure / rated pressure, both tyres [-].
Pressure = condition_type("pressure")
#: Vibrometer spot distance below the clamp z_m [m].
SpotDistance = condition_type("z_m")

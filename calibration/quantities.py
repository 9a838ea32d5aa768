"""The glossary of the model's conditions and bench properties: public names, symbols, units, aliases and
the one table of their physical bounds.

A leaf module (it imports only :mod:`calibration.errors`), so that the gear file's schema
(:mod:`calibration.gear`) and the names of sweeps and planes (:mod:`calibration.parameters`, which reads the gear
schema) can both read it. :mod:`calibration.parameters` re-exports every name.

Physical bounds
---------------
:data:`BOUNDS` is the one table of the absolute bounds of the operating conditions and the bench properties,
closed intervals [lo, hi] in the quantity's unit. Whatever the gear, no value outside them is physical: the run
upload (:class:`service.ingest.metadata.RunMetadata`), the prediction, map and limit-cycle requests (the field
types of :mod:`service.api.condition_fields`), the gear file's nominal values, ``[envelope]`` and ``[bench]``
(:data:`calibration.gear.SCHEMA`) and the model's domain (:func:`calibration.gear.physical_range`, which no
extrapolation leaves) all read it. A gear's envelope (:func:`calibration.gear.envelope`) narrows them per gear.
The choice, for a nose-gear shimmy bench and full-size aircraft gears:

- ``strut_outer_length`` [m]: 0.01 to 10. A strut that carries a wheel is longer than 1 cm (the bench's
  settings are 0.11-0.17 m, a 1:20 model of the paper's gear 0.085 m); the paper's nose gear has L1 = 1.2-1.8 m
  and the longest landing-gear legs built are about 4-5 m, so 10 m leaves a margin of two.
- ``speed`` [m/s]: 0.01 to 300. A bench turns at 1 cm/s at least; aircraft tyres are rated to about 105 m/s
  (235 mph), take-off and touchdown stay below 110 m/s (Concorde, the Space Shuttle), and a flywheel bench's
  rim stays below 250 m/s; the paper's (V, L1) plane of Figure 6 runs to 250 m/s, inside.
- ``load`` [N]: 0.1 to 1e7. A bench loads its wheels with 0.1 N at least; 1e7 N is the weight of a 1000 t
  aircraft, more than the heaviest one built (An-225, 640 t): no single gear carries more.
- ``pressure``, ``p_L``, ``p_R`` [-]: 0.05 to 3.5 x rated. Below 5 % of its rated pressure a tyre is flat;
  3.5 x rated approaches the burst test of aircraft tyres (4 x rated, TSO-C62), far beyond any inflation.
- ``z_m`` [m]: 0.001 to 10: a vibrometer spot on the strut below the clamp, at most the strut's length.
- ``sampling_rate`` [Hz]: 1 to 1e7, beyond any vibrometer's output rate (a PSV-500 gives 25 kHz).
- ``rim_radius`` [m]: 0.05 to 5, the flywheel rim radius R_fw (flywheel benches: 0.25-0.6 m).
- ``mains_frequency`` [Hz]: 10 to 1000: 50 or 60 Hz, 16.7 Hz railway supplies, 400 Hz ground power (a
  mains frequency of 1e-300 Hz would put a harmonic on every bin of a spectrum).
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass

from calibration.errors import ShimmyError

__all__ = ["ALIASES", "BOUNDS", "PLANE_CONDITIONS", "QUANTITIES", "REMOVED_NAMES", "Bounds", "ParameterError",
           "Quantity"]


class ParameterError(ShimmyError):
    """An unknown parameter name or a malformed axis/range."""


@dataclass(frozen=True)
class Bounds:
    """The physical bounds of a quantity: the closed interval [lo, hi] [the quantity's unit], 0 < lo < hi."""

    lo: float
    hi: float

    def contains(self, value: float) -> bool:
        """Whether ``value`` [the quantity's unit] is finite and lo <= value <= hi."""
        return math.isfinite(value) and self.lo <= value <= self.hi

    def text(self) -> str:
        """The interval in words, e.g. ``[0.01, 300]``."""
        return f"[{self.lo:g}, {self.hi:g}]"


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
    bounds : Bounds | None
        Its physical bounds (the row of :data:`BOUNDS`), for the operating conditions and bench properties.
    """

    name: str
    symbol: str
    unit: str
    description: str
    aliases: tuple[str, ...] = ()
    bounds: Bounds | None = None

    @property
    def names(self) -> tuple[str, ...]:
        """Every accepted spelling, the public name first."""
        return (self.name, *self.aliases)

    def describe(self, note: str = "") -> str:
        """The quantity in words, for a help text or a schema: its description, symbol and unit, e.g. ``total
        vertical load on both wheels F_z [N]``, and ``note`` after a semicolon (``default the gear's``). The symbol
        is left out when it is the name or the description names it already."""
        named = self.symbol == self.name or re.search(rf"(?<!\w){re.escape(self.symbol)}(?!\w)", self.description)
        symbol = "" if named else f" {self.symbol}"
        return f"{self.description}{symbol} [{self.unit}]" + (f"; {note}" if note else "")


#: Physical bounds of the tyre pressure ratios (``pressure``, ``p_L``, ``p_R``) [-].
_PRESSURE = Bounds(0.05, 3.5)
#: The glossary: every public name with its symbol, unit, description, aliases and physical bounds (the
#: module docstring gives the reasons for the bounds).
QUANTITIES: dict[str, Quantity] = {q.name: q for q in (
    Quantity("speed", "V", "m/s", "rolling (flywheel surface) speed", ("v", "V"), Bounds(0.01, 300.0)),
    Quantity("load", "F_z", "N", "total vertical load on both wheels", ("F_z", "Fz", "fz"), Bounds(0.1, 1e7)),
    Quantity("strut_outer_length", "L1", "m", "strut outer-cylinder free length", ("l1", "L1"), Bounds(0.01, 10.0)),
    Quantity("pressure", "p", "-", "tyre pressure / rated pressure p of both tyres (p_L = p_R)", ("p",), _PRESSURE),
    Quantity("p_L", "p_L", "-", "left tyre pressure / rated pressure", ("p_l",), _PRESSURE),
    Quantity("p_R", "p_R", "-", "right tyre pressure / rated pressure", ("p_r",), _PRESSURE),
    Quantity("z_m", "z_m", "m", "vibrometer spot distance below the clamp", (), Bounds(1e-3, 10.0)),
    Quantity("sampling_rate", "fs", "Hz", "sampling rate of the record", ("fs",), Bounds(1.0, 1e7)),
    Quantity("rim_radius", "R_fw", "m", "flywheel rim radius", (), Bounds(0.05, 5.0)),
    Quantity("mains_frequency", "f_mains", "Hz", "mains frequency f_mains of the bench's lab, 50 or 60", (),
             Bounds(10.0, 1000.0)),
)}
#: The one table of physical bounds, by public name [the quantity's unit]: the ``bounds`` of :data:`QUANTITIES`.
BOUNDS: dict[str, Bounds] = {q.name: q.bounds for q in QUANTITIES.values() if q.bounds is not None}
#: Every accepted spelling -> public name.
ALIASES: dict[str, str] = {alias: q.name for q in QUANTITIES.values() for alias in q.names}
#: Spellings removed before the first release -> the public name, for the message that refuses them.
REMOVED_NAMES: dict[str, str] = {"strut_length": "strut_outer_length"}
#: The operating conditions that are keywords of :func:`calibration.model.model_parameters` as they are.
PLANE_CONDITIONS = ("speed", "load", "strut_outer_length")

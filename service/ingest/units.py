"""Unit labels of bench records: the quantity (velocity, displacement, acceleration) and the factor to SI.

Labels are matched after :func:`normalise_unit` (``µ``/``μ`` -> ``u``, ``²``/``^2`` -> ``2``, blanks and
brackets dropped); units of other quantities (Pa, N, V, ...) are refused by name.
"""

from __future__ import annotations

from service.ingest.errors import InvalidContentError, InvalidMetadataError

G0 = 9.80665  # standard gravity [m/s^2]

#: Accepted unit labels -> (quantity, factor to SI). Labels are matched after :func:`normalise_unit`.
UNITS: dict[str, tuple[str, float]] = {
    # velocity [m/s]
    "m/s": ("velocity", 1.0), "cm/s": ("velocity", 1e-2), "mm/s": ("velocity", 1e-3),
    "um/s": ("velocity", 1e-6), "nm/s": ("velocity", 1e-9), "in/s": ("velocity", 0.0254),
    # displacement [m]
    "m": ("displacement", 1.0), "cm": ("displacement", 1e-2), "mm": ("displacement", 1e-3),
    "um": ("displacement", 1e-6), "nm": ("displacement", 1e-9), "in": ("displacement", 0.0254),
    # acceleration [m/s^2]
    "m/s2": ("acceleration", 1.0), "mm/s2": ("acceleration", 1e-3), "um/s2": ("acceleration", 1e-6),
    "g": ("acceleration", G0),
}
#: SI unit label of each accepted quantity.
SI_UNITS: dict[str, str] = {"velocity": "m/s", "displacement": "m", "acceleration": "m/s2"}
#: Units of other quantities, refused by name (normalised label -> quantity).
REFUSED_UNITS: dict[str, str] = {
    "pa": "pressure", "kpa": "pressure", "mpa": "pressure", "hpa": "pressure", "bar": "pressure",
    "mbar": "pressure", "psi": "pressure", "db": "sound level", "dbspl": "sound level",
    "n": "force", "kn": "force", "mn": "force", "lbf": "force", "nm_torque": "moment",
    "v": "voltage", "mv": "voltage", "uv": "voltage", "a": "current", "ma": "current",
    "c": "temperature", "degc": "temperature", "k": "temperature", "f": "temperature",
    "rad": "angle", "deg": "angle", "rad/s": "angular velocity", "deg/s": "angular velocity",
    "rpm": "rotational speed", "rad/s2": "angular acceleration", "ue": "strain", "strain": "strain",
    "hz": "frequency", "kg": "mass", "w": "power",
}
#: Time-column and UFF abscissa unit labels -> factor to seconds [s / unit].
TIME_UNITS: dict[str, float] = {"s": 1.0, "sec": 1.0, "ms": 1e-3, "us": 1e-6}


def normalise_unit(label: str) -> str:
    """The label with micro signs, squares, blanks and brackets spelled one way (``µm/s²`` -> ``um/s2``)."""
    s = label.strip()
    for a, b in (("µ", "u"), ("μ", "u"), ("²", "2"), ("^2", "2"), ("**2", "2"), ("·", ""), ("⋅", ""),
                 ("/sec", "/s"), ("/s/s", "/s2"), (" ", ""), ("[", ""), ("]", "")):
        s = s.replace(a, b)
    return s


def parse_unit(label: str) -> tuple[str, float]:
    """Quantity and SI factor of a unit label.

    Parameters
    ----------
    label : str
        e.g. ``m/s``, ``mm/s``, ``µm/s``, ``m``, ``µm``, ``m/s2``, ``m/s²``, ``g``.

    Returns
    -------
    (str, float)
        ``velocity``/``displacement``/``acceleration`` and the factor [SI unit per file unit].

    Raises
    ------
    InvalidContentError
        ``code="unsupported_quantity"`` for units of another quantity (Pa, N, V, ...), naming it;
        ``code="unknown_unit"`` for an unrecognised label.
    """
    norm = normalise_unit(label)
    if norm in UNITS:
        return UNITS[norm]
    # Case-insensitive only where that is unambiguous (N m vs nm, M vs m are not).
    low = norm.lower()
    if norm in ("Nm", "N.m", "Nmm"):
        low = "nm_torque"
    elif low in UNITS and low not in ("nm", "m", "mm", "g"):
        return UNITS[low]
    if low in REFUSED_UNITS:
        quantity = REFUSED_UNITS[low]
        raise InvalidContentError(
            f"unit {label!r} is a {quantity}: only velocity, displacement or acceleration records can be "
            f"ingested (a vibrometer or accelerometer signal)", code="unsupported_quantity")
    raise InvalidContentError(
        f"unit {label!r} not recognised; expected one of {', '.join(accepted_units())}", code="unknown_unit")


def parse_given_unit(label: str) -> tuple[str, float]:
    """:func:`parse_unit` of a unit the user gave (the ``unit`` field): its errors name the field ``unit``.

    Raises
    ------
    InvalidMetadataError
        ``code`` ``unknown_unit`` or ``unsupported_quantity``, ``field="unit"``.
    """
    try:
        return parse_unit(label)
    except InvalidContentError as exc:
        raise InvalidMetadataError(str(exc), code=exc.code, field="unit") from None


def accepted_units() -> list[str]:
    """Display labels of the accepted units."""
    return ["m/s", "cm/s", "mm/s", "µm/s", "nm/s", "in/s", "m", "cm", "mm", "µm", "nm", "in",
            "m/s²", "mm/s²", "µm/s²", "g"]

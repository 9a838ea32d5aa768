"""The one check of a condition against a gear before anything is computed or stored: the gear's envelope
(:func:`calibration.gear.check_condition`) and the model's physical domain (:func:`calibration.gear.check_domain`).

Predictions, stability maps and limit cycles (REST and command line) and the upload of a run all call
:func:`check_condition`. Outside the envelope it raises :class:`OutsideEnvelopeError` (code
``outside_envelope``) unless the caller extrapolates; outside the physical domain it raises
:class:`OutsideDomainError` (code ``outside_model_domain``), which no extrapolation lifts. Both carry the
violations (and the envelope) in ``extra`` for the error body, and name the field at fault as the caller's
request names it.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping, Sequence
from typing import Any

from calibration.gear import Gear, Violation, check_domain, envelope
from calibration.gear import check_condition as envelope_violations
from service.errors import ServiceError

__all__ = ["USER_FIELD", "OutsideDomainError", "OutsideEnvelopeError", "check_condition"]

#: Condition fields (:func:`calibration.gear.check_condition`) -> the names a request uses.
USER_FIELD: dict[str, str] = {"p_L": "pressure", "p_R": "pressure"}

#: Where a violation sits in the caller's request: (field name, prefix of the message).
Locate = Callable[[Violation], tuple[str, str]]


def _user(v: Violation) -> str:
    return USER_FIELD.get(v.field, v.field)


def _default_locate(v: Violation) -> tuple[str, str]:
    return _user(v), ""


def _violation_rows(violations: Sequence[Violation]) -> list[dict[str, Any]]:
    return [{**v.as_dict(), "field": _user(v)} for v in violations]


class OutsideEnvelopeError(ServiceError):
    """A condition outside the gear's envelope: computed only when the caller extrapolates.

    Attributes
    ----------
    violations : list[Violation]
        Every field outside the envelope (the condition's own field names, ``p_L`` / ``p_R``).
    """

    code = "outside_envelope"

    def __init__(self, message: str, *, violations: Sequence[Violation] = (), **kw: Any) -> None:
        super().__init__(message, **kw)
        self.violations = list(violations)


class OutsideDomainError(ServiceError):
    """A condition outside the model's physical domain (:func:`calibration.gear.physical_range`, a positive tyre
    relaxation length): refused whatever the caller says about extrapolation.

    Attributes
    ----------
    violations : list[Violation]
        Every field outside the domain.
    """

    code = "outside_model_domain"

    def __init__(self, message: str, *, violations: Sequence[Violation] = (), **kw: Any) -> None:
        super().__init__(message, **kw)
        self.violations = list(violations)


def check_condition(gear: Gear, condition: Mapping[str, Any], *, extrapolate: bool = False,
                    physical: bool = True, searched: Sequence[float] = (), locate: Locate | None = None,
                    option: str = "extrapolate=true") -> bool:
    """Check ``condition`` against ``gear``'s envelope and the model's physical domain.

    Parameters
    ----------
    gear : Gear
        The gear.
    condition : mapping
        ``strut_outer_length`` [m], ``speed`` [m/s], ``load`` [N], ``p_L``, ``p_R`` [-]; None or absent means the
        gear's nominal value; a value may be a range ``[lo, hi]`` (a map's axis, a speed range).
    extrapolate : bool
        Compute outside the envelope anyway (then the answer is marked extrapolated).
    physical : bool
        Also check the physical domain (:func:`calibration.gear.check_domain`).
    searched : sequence of float
        Further speeds [m/s] the computation visits (a critical-speed search range): checked against the
        physical domain only.
    locate : callable, optional
        ``violation -> (field, message prefix)``: the request's name of the field at fault and a prefix of the
        message (e.g. ``conditions.3.pressure`` and ``"conditions[3]: "``); default the field's request name
        (``p_L``/``p_R`` -> ``pressure``) and no prefix.
    option : str
        How the caller asks for extrapolation, named in the message (``extrapolate=true``, ``--extrapolate``).

    Returns
    -------
    bool
        True when the condition lies outside the envelope (and ``extrapolate`` allowed it).

    Raises
    ------
    OutsideEnvelopeError
        Outside the envelope without ``extrapolate``: ``field`` the first violating field, ``extra`` every
        violation and the envelope.
    OutsideDomainError
        Outside the physical domain: ``field`` the first violating field, ``extra`` every violation.
    """
    where = locate or _default_locate
    violations = envelope_violations(gear, condition)
    if violations and not extrapolate:
        env = envelope(gear)
        field, prefix = where(violations[0])
        raise OutsideEnvelopeError(
            f"{prefix}{violations[0].message}. Envelope of gear {gear.name!r}: {env.text()}; pass {option} to "
            "compute anyway (the answer is marked extrapolated: true)", field=field, violations=violations,
            extra={"violations": _violation_rows(violations), "envelope": env.as_dict()})
    if physical:
        speeds = [s for s in searched if s is not None]
        domain = check_domain(gear, {**condition, "speed": [condition["speed"], *speeds]} if speeds else condition)
        if domain:
            field, prefix = where(domain[0])
            raise OutsideDomainError(f"{prefix}{domain[0].message} (gear {gear.name!r})", field=field,
                                     violations=domain, extra={"violations": _violation_rows(domain)})
    return bool(violations)

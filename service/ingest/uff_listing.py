"""What a UFF dataset 58 header says, and choosing one record of a file by it.

The UFF code tables (specific data types, function types, response directions), the signal kind of a
record (:func:`record_kind`: a vibrometer ``response`` time record, a ``reference`` time record such as a
tacho, a spectrum, an FRF, ...), :class:`RecordInfo` (one dataset 58 as listed: header only), the listing
table shown when a file holds several records (:func:`format_listing`) and the selection of one record by
number or by node and direction (:func:`select_record`). No file is read here: :mod:`service.ingest.uff`
reads the headers and values through pyuff; :mod:`service.ingest.channels` maps listed records to roles.
"""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.ingest.errors import InvalidMetadataError, RecordSelectionError

#: UFF specific data types (record 9 field 1) of the accepted quantities.
UFF_QUANTITY_TYPES: dict[int, str] = {8: "displacement", 11: "velocity", 12: "acceleration"}
#: Names of the other UFF specific data types, to refuse them by name.
UFF_DATA_TYPE_NAMES: dict[int, str] = {
    0: "unknown", 1: "general", 2: "stress", 3: "strain", 5: "temperature", 6: "heat flux",
    8: "displacement", 9: "reaction force", 11: "velocity", 12: "acceleration", 13: "excitation force",
    15: "pressure", 16: "mass", 17: "time", 18: "frequency", 19: "rpm", 20: "order",
}
#: UFF function types (record 6 field 1).
UFF_FUNCTION_TYPES: dict[int, str] = {
    0: "general", 1: "time response", 2: "auto spectrum", 3: "cross spectrum",
    4: "frequency response function", 5: "transmissibility", 6: "coherence", 7: "auto correlation",
    8: "cross correlation", 9: "power spectral density", 10: "energy spectral density",
    11: "probability density function", 12: "spectrum", 13: "cumulative frequency distribution",
    14: "peaks valley", 15: "stress/cycles", 16: "strain/cycles", 17: "orbit", 18: "mode indicator function",
    19: "force pattern", 20: "partial power", 21: "partial coherence", 22: "eigenvalue", 23: "eigenvector",
    24: "shock response spectrum", 25: "finite impulse response filter", 26: "multiple coherence",
    27: "order function",
}
#: UFF response directions (record 6 field 7) and their labels.
DIRECTION_LABELS: dict[int, str] = {0: "scalar", 1: "+X", -1: "-X", 2: "+Y", -2: "-Y", 3: "+Z", -3: "-Z",
                                    4: "+RX", -4: "-RX", 5: "+RY", -5: "-RY", 6: "+RZ", -6: "-RZ"}


#: Signal kinds of a dataset 58 (:func:`record_kind`) and their names in listings. Only ``response`` records
#: (a response time record: the vibrometer's velocity, displacement or acceleration) can be a vibration channel.
RECORD_KINDS: dict[str, str] = {
    "response": "response time record", "reference": "reference time record", "spectrum": "spectrum",
    "frf": "FRF", "coherence": "coherence", "other": "other",
}
#: UFF abscissa specific data types that are not time (frequency, rpm, order).
_NON_TIME_ABSCISSA = (18, 19, 20)
_REFERENCE_NAME = re.compile(r"\s*ref\d*\b", re.IGNORECASE)


def record_kind(function_type: int, abscissa_type: int = 0, id1: str = "", response_entity: str = "") -> str:
    """The signal kind of a dataset 58: a key of :data:`RECORD_KINDS`.

    A time response (function type 1) over a time abscissa is a ``reference`` time record when its ID line 1 or
    its response entity name starts with ``Ref`` (a PSV export's ``Ref1  Voltage``: the tacho or force channel),
    else a ``response`` time record (``Vib  Velocity``). Function types 4/5 (FRF, transmissibility) are ``frf``,
    6/21/26 ``coherence``; auto/cross spectra, PSDs and any record over a frequency, rpm or order abscissa are
    ``spectrum``.
    """
    if function_type == 1 and abscissa_type not in _NON_TIME_ABSCISSA:
        if _REFERENCE_NAME.match(id1 or "") or _REFERENCE_NAME.match(response_entity or ""):
            return "reference"
        return "response"
    if function_type in (4, 5):
        return "frf"
    if function_type in (6, 21, 26):
        return "coherence"
    if function_type in (2, 3, 9, 10, 12) or abscissa_type in _NON_TIME_ABSCISSA:
        return "spectrum"
    return "other"


@dataclass(frozen=True)
class RecordInfo:
    """One dataset 58 of a UFF file, as listed for selection (header only).

    ``node`` is the response node (a scan point's number in a PSV export), ``description`` the ID line 1 (the
    record's label, e.g. ``Vib  Velocity``), ``kind`` its signal kind (:func:`record_kind`), ``dt`` the abscissa
    increment [s for a time record, Hz for a spectrum].
    """

    number: int
    node: int
    direction: int
    function_type: int
    quantity: str
    unit: str
    n_samples: int
    dt: float
    binary: bool
    description: str = ""
    kind: str = "response"
    abscissa_type: int = 0

    @property
    def function_name(self) -> str:
        """Name of the UFF function type, e.g. ``time response``."""
        return UFF_FUNCTION_TYPES.get(self.function_type, "unknown")

    @property
    def label(self) -> str:
        """The record's label: its UFF ID line 1 (``Vib  Velocity``, ``Ref1  Voltage``, ...)."""
        return self.description

    @property
    def kind_name(self) -> str:
        """Name of the signal kind, e.g. ``reference time record``."""
        return RECORD_KINDS.get(self.kind, self.kind)

    @property
    def is_time_record(self) -> bool:
        """True for a time record (response or reference)."""
        return self.kind in ("response", "reference")

    @property
    def step_unit(self) -> str:
        """Unit of :attr:`dt`: ``s`` for a time abscissa, ``Hz`` for a frequency one (else empty)."""
        return {18: "Hz", 19: "rpm", 20: "order"}.get(self.abscissa_type, "s")

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form: number, point (node), direction, label, kind, kind_name, function type, quantity,
        unit, n_samples, step [s or Hz] and its unit."""
        return {"record": self.number, "point": self.node, "direction": self.direction,
                "direction_label": DIRECTION_LABELS.get(self.direction, str(self.direction)), "label": self.label,
                "kind": self.kind, "kind_name": self.kind_name, "function_type": self.function_type,
                "function_name": self.function_name, "quantity": self.quantity, "unit": self.unit,
                "n_samples": self.n_samples, "step": self.dt, "step_unit": self.step_unit}

    def line(self) -> str:
        """One line of the record listing."""
        direction = DIRECTION_LABELS.get(self.direction, str(self.direction))
        quantity = f"{self.quantity} [{self.unit}]" if self.unit else self.quantity
        label = self.label if len(self.label) <= 24 else self.label[:23] + "…"
        return (f"  {self.number:>3}  {self.node:>6}  {direction:>5} ({self.direction:+d})  {label:<24}  "
                f"{self.kind_name:<21}  {self.function_name + f' ({self.function_type})':<28}  {quantity:<24}  "
                f"{self.n_samples:>9}  {self.dt:.6g} {self.step_unit}")


def format_listing(records: Sequence[RecordInfo]) -> str:
    """Table of records: number, point (node), direction, label (ID line 1), signal kind, function type,
    quantity [unit], samples, abscissa step [s or Hz]."""
    header = (f"  {'#':>3}  {'point':>6}  {'dir':>10}  {'label':<24}  {'kind':<21}  {'function type':<28}  "
              f"{'quantity [unit]':<24}  {'samples':>9}  step")
    return "\n".join([header, *(r.line() for r in records)])


def _direction_code(direction: int | str) -> int:
    if isinstance(direction, int | np.integer):
        return int(direction)
    s = str(direction).strip().upper().replace(" ", "")
    try:
        return int(s)
    except ValueError:
        pass
    sign = -1 if ("-" in s) else 1
    axis = s.replace("+", "").replace("-", "")
    axes = {"X": 1, "Y": 2, "Z": 3, "RX": 4, "RY": 5, "RZ": 6, "XR": 4, "YR": 5, "ZR": 6}
    if axis not in axes:
        raise InvalidMetadataError(f"direction {direction!r} not understood; expected an integer -6..6 or a label "
                                   "such as +Y, -Z, RX", code="direction", field="direction")
    return sign * axes[axis]


def select_record(records: Sequence[RecordInfo], *, record: int | None = None, node: int | None = None,
                  direction: int | str | None = None, filename: str = "the file") -> RecordInfo:
    """The record chosen by 1-based ``record`` number or by ``node`` and ``direction``.

    Raises
    ------
    RecordSelectionError
        Several records and no selector, a selector that matches none or several, or a bad number; the
        message lists the records.
    """
    listing = format_listing(records)
    n = len(records)
    if record is not None:
        if node is not None or direction is not None:
            raise RecordSelectionError("select the record either by its number or by node and direction, not both",
                                       code="record_selection", field="record")
        if not 1 <= int(record) <= n:
            raise RecordSelectionError(f"record {record} does not exist: {filename} holds {n} record(s):\n{listing}",
                                       code="record_selection", field="record")
        return records[int(record) - 1]
    if node is not None or direction is not None:
        d = _direction_code(direction) if direction is not None else None  # a bad direction is named first
        if node is None or d is None:
            raise RecordSelectionError("select the record by node and direction together (or by its number)",
                                       code="record_selection", field="node" if node is None else "direction")
        matches = [r for r in records if r.node == int(node) and r.direction == d]
        if len(matches) == 1:
            return matches[0]
        what = "no record" if not matches else f"{len(matches)} records"
        hint = "" if not matches else "; select one by its number"
        raise RecordSelectionError(
            f"{what} at node {node}, direction {DIRECTION_LABELS.get(d, d)} in {filename}{hint}. It holds:\n{listing}",
            code="record_selection", field="node")
    if n == 1:
        return records[0]
    raise RecordSelectionError(
        f"{filename} holds {n} records; select one by its number (1-{n}) or by node and direction:\n{listing}",
        code="record_selection", field="record")


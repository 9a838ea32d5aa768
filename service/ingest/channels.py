"""Channels of a multi-channel run: which file record is which spot, and reading them.

A scanning-vibrometer export (PSV-500 UFF) holds one dataset 58 per scan point and direction, and often a
geometry dataset (15 or 2411) with the points' coordinates. One such file is ONE run; its records are
mapped to roles in one of two ways:

- **explicitly**: :class:`ChannelSpec` ``(record or point, role, position)``, from the CLI's repeatable
  ``--channel RECORD:ROLE:POSITION`` or ``--channel pPOINT:ROLE:POSITION`` (:func:`parse_channel_option`) or the
  upload form's ``channels`` field (JSON ``[{"record": 1, "role": "lateral", "position": 0.08}, ...]`` or
  ``[{"point": 7, "role": "lateral", "position": 0.08}, ...]``, :func:`parse_channels`). A scan point (the UFF
  node, as a lab numbers its scan points) resolves to the point's response time record (:func:`resolve_points`);
  reference records (``Ref1  Voltage``) and spectra (``Vib  AP Velocity^2``) are never vibration channels;
- **from the geometry** (:func:`geometry_mapping`, rule :data:`GEOMETRY_RULE`): origin at the clamp pivot on
  the strut (steering) axis, z up. Points within :data:`AXIS_TOLERANCE` of the axis are on the strut; the
  one whose depth -z is nearest z_m is the ``lateral`` channel at position -z; a point at radius
  r = sqrt(x^2 + y^2) > :data:`AXIS_TOLERANCE` is a ``torsion`` channel at position r; other on-axis
  points and records whose node the geometry lacks are ``other``. Only response time records are mapped
  (reference records and spectra are left out). A geometry in a scanning head's 2-D frame (every z = 0: a
  PSV export's 2411 from the video alignment) is not the clamp frame: it is refused (:func:`head_frame_error`)
  and an explicit mapping asked for.

Each mapped channel of a UFF file carries its scan point's reference time record when the file has one
(:attr:`ChannelRead.reference`: a tacho, to read the flywheel speed from).

Record numbers are those of the record listing: datasets 58 counted from 1 in file order (a geometry
dataset does not count); for a CSV/TXT file, the value columns counted from 1 after the time column.
Without a mapping or a usable geometry, a file with several records is refused with its listing, as a
single-record read always was.
"""

from __future__ import annotations

import json
import math
import re
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from pydantic import BaseModel, ConfigDict, Field, StrictFloat, StrictInt, ValidationError, model_validator

from service.common import MAX_ID
from service.ingest.errors import IngestError, InvalidMetadataError
from service.ingest.record import Record
from service.ingest.uff_listing import RecordInfo

#: A geometry point this close to the strut axis [m] lies on it.
AXIS_TOLERANCE = 1e-3
#: The geometry rule in words (stated in the ingestion response).
GEOMETRY_RULE = (f"from the file's geometry (dataset 15/2411; origin at the clamp pivot on the strut axis, z up): "
                 f"the point within {AXIS_TOLERANCE * 1e3:g} mm of the axis whose depth -z is nearest z_m is the "
                 "lateral channel (position -z), a point at radius r > 1 mm from the axis is a torsion channel "
                 "(position r), any other record is 'other'")


class ChannelSpec(BaseModel):
    """One record mapped to a role: the record by its number ``record`` (1-based, as listed) or by its scan point
    ``point`` (the UFF node: the point's response time record), ``role`` and ``position`` [m] (z_m below the clamp
    for ``lateral``, r from the steering axis for ``torsion``; optional for ``other``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    record: StrictInt | None = Field(None, ge=1, le=MAX_ID,
                               description="1-based record number (dataset 58 or value column)")
    point: StrictInt | None = Field(None, ge=1, le=MAX_ID, description="scan point number (the UFF node of dataset "
                              "2411/15 and 58): the point's vibrometer (response) time record")
    role: Literal["lateral", "torsion", "other"] = Field(description="lateral, torsion or other")
    position: StrictFloat | None = Field(None, allow_inf_nan=False,
                                   description="z_m below the clamp (lateral) or r from the axis (torsion) [m]")

    @model_validator(mode="after")
    def _record_or_point(self) -> ChannelSpec:
        if (self.record is None) == (self.point is None):
            raise ValueError("give the record number (record) or the scan point (point), one of the two")
        return self

    @property
    def source(self) -> str:
        """``record N`` or ``point N``, as given."""
        return f"record {self.record}" if self.record is not None else f"point {self.point}"

    def identity(self) -> dict[str, Any]:
        """The spec as it enters a run's identity: record, role, position (a resolved spec: by record)."""
        return {"record": self.record, "role": self.role, "position": self.position}


_EXPECTED = ("{'record': N or 'point': P, 'role': 'lateral'|'torsion'|'other', 'position': metres}")


def _spec(data: Any, i: int) -> ChannelSpec:
    try:
        return ChannelSpec.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        where = f"channels[{i}].{loc}" if loc else f"channels[{i}]"
        msg = str(err["msg"]).removeprefix("Value error, ")
        raise InvalidMetadataError(f"{where}: {msg} (expected {_EXPECTED})", code="channels",
                                   field=where) from None


def check_specs(specs: Sequence[ChannelSpec]) -> tuple[ChannelSpec, ...]:
    """Refuse a record (or a scan point) given twice (two roles) and a lateral/torsion role without a position.

    Raises
    ------
    InvalidMetadataError
        ``code="channels"``, ``field`` ``channels[i].record``, ``channels[i].point`` or ``channels[i].position``.
    """
    seen: dict[tuple[str, int], int] = {}
    for i, s in enumerate(specs):
        key = ("record", s.record) if s.record is not None else ("point", int(s.point or 0))
        if key in seen:
            j = seen[key]
            raise InvalidMetadataError(
                f"channels[{i}].{key[0]} = {key[1]} is already channels[{j}] (role {specs[j].role}): a record has "
                "one role", code="channels", field=f"channels[{i}].{key[0]}")
        seen[key] = i
        if s.role in ("lateral", "torsion") and s.position is None:
            what = "z_m below the clamp" if s.role == "lateral" else "r from the steering axis"
            raise InvalidMetadataError(f"channels[{i}].position: a {s.role} channel needs its position ({what} [m])",
                                       code="channels", field=f"channels[{i}].position")
    if not any(s.role == "lateral" for s in specs):
        raise InvalidMetadataError("channels: a run needs a lateral channel (the fit's reference spot)",
                                   code="channels", field="channels")
    return tuple(specs)


def parse_channels(value: Any) -> tuple[ChannelSpec, ...] | None:
    """The ``channels`` field: a JSON string or a list of mappings / :class:`ChannelSpec`; None when empty."""
    if value is None or (isinstance(value, str) and not value.strip()):
        return None
    if isinstance(value, str):
        try:
            value = json.loads(value)
        except json.JSONDecodeError as exc:
            raise InvalidMetadataError(f"channels: not valid JSON ({exc.msg} at character {exc.pos}); expected "
                                       '[{"record": 1, "role": "lateral", "position": 0.08}, ...] or '
                                       '[{"point": 7, "role": "lateral", "position": 0.08}, ...]',
                                       code="channels", field="channels") from None
    if isinstance(value, Mapping) or not isinstance(value, Sequence) or not value:
        raise InvalidMetadataError('channels: expected a non-empty list [{"record": 1, "role": "lateral", '
                                   '"position": 0.08}, ...] (or "point": P instead of "record")',
                                   code="channels", field="channels")
    return check_specs([v if isinstance(v, ChannelSpec) else _spec(v, i) for i, v in enumerate(value)])


def parse_channel_option(text: str, index: int = 0) -> ChannelSpec:
    """``RECORD:ROLE[:POSITION]`` or ``pPOINT:ROLE[:POSITION]`` (the CLI's ``--channel``), e.g. ``1:lateral:0.08``
    (record 1) or ``p7:lateral:0.08`` (scan point 7's vibrometer time record) [m]."""
    m = re.fullmatch(r"\s*([pP])?\s*(\d+)\s*:\s*([A-Za-z]+)\s*(?::\s*([^:]*?)\s*)?", text)
    if not m:
        raise InvalidMetadataError(f"--channel {text!r}: expected RECORD:ROLE:POSITION or pPOINT:ROLE:POSITION, e.g. "
                                   "1:lateral:0.08 or p7:lateral:0.08", code="channels", field=f"channels[{index}]")
    by_point, number, role, pos = m.groups()
    try:
        position = float(pos) if pos else None
    except ValueError:
        raise InvalidMetadataError(f"--channel {text!r}: position {pos!r} is not a number [m]", code="channels",
                                   field=f"channels[{index}].position") from None
    key = "point" if by_point else "record"
    return _spec({key: int(number), "role": role.lower(), "position": position}, index)


def resolve_points(specs: Sequence[ChannelSpec], infos: Sequence[RecordInfo] | None,
                   filename: str = "the file") -> tuple[ChannelSpec, ...]:
    """The specs with every record resolved: a ``point`` becomes its response time record's number, and a
    record that is not a response time record (a reference record, a spectrum, an FRF) is refused.

    Parameters
    ----------
    specs : sequence of ChannelSpec
        The mapping as given (by record or by point).
    infos : sequence of RecordInfo or None
        The UFF file's record listing; None for a text file (no scan points: records are value columns).
    filename : str
        For messages.

    Raises
    ------
    InvalidMetadataError
        ``code="channels"``, ``field`` ``channels[i].point`` (a point the file lacks, or with no or several
        response time records) or ``channels[i].record`` (a reference record or a spectrum).
    """
    out: list[ChannelSpec] = []
    for i, s in enumerate(specs):
        if infos is None:
            if s.point is not None:
                raise InvalidMetadataError(f"channels[{i}].point = {s.point}: {filename} is a text file, it has no "
                                           "scan points; map its value columns by record number", code="channels",
                                           field=f"channels[{i}].point")
            out.append(s)
            continue
        if s.point is not None:
            at_point = [r for r in infos if r.node == s.point]
            responses = [r for r in at_point if r.kind == "response"]
            if len(responses) != 1:
                points = sorted({r.node for r in infos if r.kind == "response"})
                if not at_point:
                    why = f"{filename} has no scan point {s.point}"
                elif not responses:
                    why = (f"scan point {s.point} of {filename} has no response (vibrometer) time record, only "
                           + ", ".join(f"record {r.number} ({r.kind_name})" for r in at_point))
                else:
                    why = (f"scan point {s.point} has {len(responses)} response time records (records "
                           f"{', '.join(str(r.number) for r in responses)}): map one by its record number")
                raise InvalidMetadataError(
                    f"channels[{i}].point = {s.point}: {why}; points with a vibrometer time record: "
                    f"{_ranges(points) or 'none'}", code="channels", field=f"channels[{i}].point")
            out.append(ChannelSpec(record=responses[0].number, role=s.role, position=s.position))
            continue
        if s.record is not None and 1 <= s.record <= len(infos):
            info = infos[s.record - 1]
            if info.kind != "response":
                own = [r.number for r in infos if r.node == info.node and r.kind == "response"]
                hint = f"; point {info.node}'s vibrometer time record is record {own[0]}" if len(own) == 1 else ""
                label = f" {info.label!r}" if info.label else ""
                raise InvalidMetadataError(
                    f"channels[{i}].record = {s.record} is a {info.kind_name}{label} (point {info.node}): only a "
                    "response time record (the vibrometer's velocity, displacement or acceleration) can be a "
                    f"vibration channel{hint}", code="channels", field=f"channels[{i}].record")
        out.append(s)
    return tuple(out)


def _ranges(numbers: Sequence[int]) -> str:
    """``1-4, 7, 9-10`` of sorted integers."""
    runs: list[list[int]] = []
    for n in numbers:
        if runs and n == runs[-1][1] + 1:
            runs[-1][1] = n
        else:
            runs.append([n, n])
    return ", ".join(str(a) if a == b else f"{a}-{b}" for a, b in runs)


def reference_record_number(infos: Sequence[RecordInfo], record: int) -> int | None:
    """The number of the reference time record at the same scan point as ``record`` (a PSV export's
    ``Ref1  Voltage`` beside ``Vib  Velocity``), or None when the point has none."""
    if not 1 <= record <= len(infos):
        return None
    node = infos[record - 1].node
    return next((r.number for r in infos if r.node == node and r.kind == "reference"), None)


@dataclass(frozen=True)
class ChannelRead:
    """A mapped channel, its record as read and its scan point's reference time record (a tacho [V], when the
    file has one at the same point: a PSV export's ``Ref1  Voltage``)."""

    spec: ChannelSpec
    record: Record
    reference: Record | None = None


@dataclass(frozen=True)
class Geometry:
    """The geometry datasets of a UFF file: node -> (x, y, z) [m], and the dataset types they came from."""

    points: dict[int, tuple[float, float, float]]
    datasets: tuple[int, ...] = ()

    @property
    def head_frame(self) -> bool:
        """True for a scanning head's 2-D frame (every z = 0: a PSV export's 2411 from the video alignment),
        which is not the clamp frame the geometry rule needs."""
        return bool(self.points) and all(xyz[2] == 0.0 for xyz in self.points.values())


def read_geometry(path: str | Path) -> dict[int, tuple[float, float, float]]:
    """Node -> (x, y, z) [m] from the UFF file's geometry datasets 15 / 2411 (empty when it has none)."""
    return read_geometry_info(path).points


def read_geometry_info(path: str | Path) -> Geometry:
    """The UFF file's geometry datasets 15 / 2411: points [m] and dataset types (empty when it has none)."""
    import pyuff

    try:
        uff = pyuff.UFF(str(path))
        types = [int(t) for t in uff.get_set_types()]
    except Exception:  # pyuff raises bare Exceptions; the reader reports a corrupt file later
        return Geometry({})
    out: dict[int, tuple[float, float, float]] = {}
    found: list[int] = []
    for i, t in enumerate(types):
        if t not in (15, 2411):
            continue
        try:
            d = uff.read_sets(i)
        except Exception:
            continue
        found.append(t)
        for n, x, y, z in zip(d.get("node_nums", ()), d.get("x", ()), d.get("y", ()), d.get("z", ()), strict=False):
            out[int(n)] = (float(x), float(y), float(z))
    return Geometry(out, tuple(found))


def head_frame_error(geometry: Geometry, infos: Sequence[RecordInfo], filename: str) -> InvalidMetadataError:
    """The refusal of a geometry in the scanning head's frame: the rule cannot map it; the message lists the scan
    points and their vibrometer records, and asks for an explicit mapping."""
    ds = "/".join(str(t) for t in dict.fromkeys(geometry.datasets)) or "15/2411"
    responses = [r for r in infos if r.kind == "response"]
    listed = ", ".join(f"point {r.node} = record {r.number}" for r in responses[:40])
    more = f", ... ({len(responses)} in all)" if len(responses) > 40 else ""
    return InvalidMetadataError(
        f"{filename}: the geometry (dataset {ds}) is in the scanning head's 2-D frame (every z = 0, origin and axes "
        "from the video alignment), not the clamp frame the geometry rule needs (origin at the clamp pivot on the "
        "strut axis, z up), so the records cannot be mapped to roles from it. Give the mapping (channels), by point "
        'or by record, e.g. [{"point": 1, "role": "lateral", "position": 0.08}, {"point": 2, "role": "torsion", '
        f'"position": 0.05}}]. Vibrometer time records: {listed or "none"}{more}',
        code="geometry_frame", field="channels")


def geometry_mapping(nodes: Sequence[int], geometry: Mapping[int, tuple[float, float, float]],
                     z_m: float, records: Sequence[int] | None = None) -> tuple[ChannelSpec, ...] | None:
    """Roles of the records at ``nodes`` (record k at ``nodes[k-1]``) by :data:`GEOMETRY_RULE`.

    Parameters
    ----------
    nodes : sequence of int
        UFF response node of each record, in record order.
    geometry : mapping
        Node -> (x, y, z) [m] (origin at the clamp pivot on the strut axis, z up).
    z_m : float
        The run's lateral spot depth below the clamp [m] (to choose among several on-axis points).
    records : sequence of int, optional
        The record number of each node (default 1, 2, ...: every record of the file); a file's reference
        records and spectra are left out by the caller.

    Returns
    -------
    tuple of ChannelSpec or None
        None when the geometry has no on-axis point below the clamp among the records (no usable geometry).
    """
    axis: list[tuple[float, int]] = []
    specs: list[dict[str, Any]] = []
    numbers = list(records) if records is not None else list(range(1, len(nodes) + 1))
    for k, node in zip(numbers, nodes, strict=True):
        xyz = geometry.get(int(node))
        if xyz is None:
            specs.append({"record": k, "role": "other", "position": None})
            continue
        r = math.hypot(xyz[0], xyz[1])
        if r <= AXIS_TOLERANCE:
            depth = -xyz[2]
            specs.append({"record": k, "role": "other", "position": depth})
            if depth > 0:
                axis.append((abs(depth - z_m), len(specs) - 1))
        else:
            specs.append({"record": k, "role": "torsion", "position": r})
    if not axis:
        return None
    lateral = min(axis)[1]
    specs[lateral]["role"] = "lateral"
    return tuple(ChannelSpec(**s) for s in specs)


def channel_error(exc: IngestError, index: int, spec: ChannelSpec) -> IngestError:
    """``exc`` raised reading channel ``index``, re-raised naming the channel as its field."""
    out = type(exc)(f"channels[{index}] ({spec.source}, {spec.role}): {exc}", code=exc.code,
                    field=f"channels[{index}].record")
    return out

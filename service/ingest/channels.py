"""Channels of a multi-channel run (issue 10 item 2): which file record is which spot, and reading them.

A scanning-vibrometer export (PSV-500 UFF) holds one dataset 58 per scan point and direction, and often a
geometry dataset (15 or 2411) with the points' coordinates. One such file is ONE run; its records are
mapped to roles in one of two ways:

- **explicitly**: :class:`ChannelSpec` ``(record, role, position)``, from the CLI's repeatable
  ``--channel RECORD:ROLE:POSITION`` (:func:`parse_channel_option`) or the upload form's ``channels`` field
  (JSON ``[{"record": 1, "role": "lateral", "position": 0.08}, ...]``, :func:`parse_channels`);
- **from the geometry** (:func:`geometry_mapping`, rule :data:`GEOMETRY_RULE`): origin at the clamp pivot on
  the strut (steering) axis, z up. Points within :data:`AXIS_TOLERANCE` of the axis are on the strut; the
  one whose depth -z is nearest z_m is the ``lateral`` channel at position -z; a point at radius
  r = sqrt(x^2 + y^2) > :data:`AXIS_TOLERANCE` is a ``torsion`` channel at position r; other on-axis
  points and records whose node the geometry lacks are ``other``.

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

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from service.ingest.errors import IngestError, InvalidMetadataError
from service.ingest.record import Record

#: A geometry point this close to the strut axis [m] lies on it.
AXIS_TOLERANCE = 1e-3
#: The geometry rule in words (stated in the ingestion response).
GEOMETRY_RULE = (f"from the file's geometry (dataset 15/2411; origin at the clamp pivot on the strut axis, z up): "
                 f"the point within {AXIS_TOLERANCE * 1e3:g} mm of the axis whose depth -z is nearest z_m is the "
                 "lateral channel (position -z), a point at radius r > 1 mm from the axis is a torsion channel "
                 "(position r), any other record is 'other'")


class ChannelSpec(BaseModel):
    """One record mapped to a role: ``record`` (1-based), ``role`` and ``position`` [m] (z_m below the clamp for
    ``lateral``, r from the steering axis for ``torsion``; optional for ``other``)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    record: int = Field(ge=1, le=2**31 - 1, description="1-based record number (dataset 58 or value column)")
    role: Literal["lateral", "torsion", "other"] = Field(description="lateral, torsion or other")
    position: float | None = Field(None, allow_inf_nan=False,
                                   description="z_m below the clamp (lateral) or r from the axis (torsion) [m]")


def _spec(data: Any, i: int) -> ChannelSpec:
    try:
        return ChannelSpec.model_validate(data)
    except ValidationError as exc:
        err = exc.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        where = f"channels[{i}].{loc}" if loc else f"channels[{i}]"
        raise InvalidMetadataError(f"{where}: {err['msg']} (expected {{'record': N, 'role': 'lateral'|'torsion'|"
                                   f"'other', 'position': metres}})", code="channels", field=where) from None


def check_specs(specs: Sequence[ChannelSpec]) -> tuple[ChannelSpec, ...]:
    """Refuse a record given twice (two roles) and a lateral/torsion role without a position.

    Raises
    ------
    InvalidMetadataError
        ``code="channels"``, ``field`` ``channels[i].record`` or ``channels[i].position``.
    """
    seen: dict[int, int] = {}
    for i, s in enumerate(specs):
        if s.record in seen:
            j = seen[s.record]
            raise InvalidMetadataError(
                f"channels[{i}].record = {s.record} is already channels[{j}] (role {specs[j].role}): a record has "
                "one role", code="channels", field=f"channels[{i}].record")
        seen[s.record] = i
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
                                       '[{"record": 1, "role": "lateral", "position": 0.08}, ...]',
                                       code="channels", field="channels") from None
    if isinstance(value, Mapping) or not isinstance(value, Sequence) or not value:
        raise InvalidMetadataError('channels: expected a non-empty list [{"record": 1, "role": "lateral", '
                                   '"position": 0.08}, ...]', code="channels", field="channels")
    return check_specs([v if isinstance(v, ChannelSpec) else _spec(v, i) for i, v in enumerate(value)])


def parse_channel_option(text: str, index: int = 0) -> ChannelSpec:
    """``RECORD:ROLE[:POSITION]`` (the CLI's ``--channel``), e.g. ``1:lateral:0.08`` [m]."""
    m = re.fullmatch(r"\s*(\d+)\s*:\s*([A-Za-z]+)\s*(?::\s*([^:]*?)\s*)?", text)
    if not m:
        raise InvalidMetadataError(f"--channel {text!r}: expected RECORD:ROLE:POSITION, e.g. 1:lateral:0.08",
                                   code="channels", field=f"channels[{index}]")
    record, role, pos = m.groups()
    try:
        position = float(pos) if pos else None
    except ValueError:
        raise InvalidMetadataError(f"--channel {text!r}: position {pos!r} is not a number [m]", code="channels",
                                   field=f"channels[{index}].position") from None
    return _spec({"record": int(record), "role": role.lower(), "position": position}, index)


@dataclass(frozen=True)
class ChannelRead:
    """A mapped channel and its record as read."""

    spec: ChannelSpec
    record: Record


def read_geometry(path: str | Path) -> dict[int, tuple[float, float, float]]:
    """Node -> (x, y, z) [m] from the UFF file's geometry datasets 15 / 2411 (empty when it has none)."""
    import pyuff

    try:
        uff = pyuff.UFF(str(path))
        types = [int(t) for t in uff.get_set_types()]
    except Exception:  # pyuff raises bare Exceptions; the reader reports a corrupt file later
        return {}
    out: dict[int, tuple[float, float, float]] = {}
    for i, t in enumerate(types):
        if t not in (15, 2411):
            continue
        try:
            d = uff.read_sets(i)
        except Exception:
            continue
        for n, x, y, z in zip(d.get("node_nums", ()), d.get("x", ()), d.get("y", ()), d.get("z", ()), strict=False):
            out[int(n)] = (float(x), float(y), float(z))
    return out


def geometry_mapping(nodes: Sequence[int], geometry: Mapping[int, tuple[float, float, float]],
                     z_m: float) -> tuple[ChannelSpec, ...] | None:
    """Roles of the records at ``nodes`` (record k at ``nodes[k-1]``) by :data:`GEOMETRY_RULE`.

    Parameters
    ----------
    nodes : sequence of int
        UFF response node of each record, in record order.
    geometry : mapping
        Node -> (x, y, z) [m] (origin at the clamp pivot on the strut axis, z up).
    z_m : float
        The run's lateral spot depth below the clamp [m] (to choose among several on-axis points).

    Returns
    -------
    tuple of ChannelSpec or None
        None when the geometry has no on-axis point below the clamp among the records (no usable geometry).
    """
    axis: list[tuple[float, int]] = []
    specs: list[dict[str, Any]] = []
    for k, node in enumerate(nodes, start=1):
        xyz = geometry.get(int(node))
        if xyz is None:
            specs.append({"record": k, "role": "other", "position": None})
            continue
        r = math.hypot(xyz[0], xyz[1])
        if r <= AXIS_TOLERANCE:
            depth = -xyz[2]
            specs.append({"record": k, "role": "other", "position": depth})
            if depth > 0:
                axis.append((abs(depth - z_m), k))
        else:
            specs.append({"record": k, "role": "torsion", "position": r})
    if not axis:
        return None
    lateral = min(axis)[1]
    specs[lateral - 1]["role"] = "lateral"
    return tuple(ChannelSpec(**s) for s in specs)


def channel_error(exc: IngestError, index: int, spec: ChannelSpec) -> IngestError:
    """``exc`` raised reading channel ``index``, re-raised naming the channel as its field."""
    out = type(exc)(f"channels[{index}] (record {spec.record}, {spec.role}): {exc}", code=exc.code,
                    field=f"channels[{index}].record")
    return out

"""Raw samples downloads: a run's (``GET /runs/{id}/samples``, its primary channel) and any channel's
(``GET /runs/{id}/channels/{n}/samples``), as CSV or .npy, exactly as stored.

Units: time in s; the samples in the unit they were stored in (``unit`` of the run or channel; ``si_scale``
converts them to SI). The primary channel's samples are the run's ``raw_samples``, so its download is the
run's byte for byte.
"""

from __future__ import annotations

import io
import re
from collections.abc import Iterator
from typing import Any, Literal

import numpy as np
from fastapi import APIRouter, Depends, Query, Response
from fastapi.responses import StreamingResponse

from service import runs as domain
from service.api.deps import Reader, SessionDep, single_query_values
from service.api.errors import error_responses
from service.api.runs import ChannelNumber, RunId
from service.runs import Samples

router = APIRouter(tags=["runs"], dependencies=[Depends(single_query_values)])

#: Rows of the CSV samples download per chunk [-].
CSV_ROWS = 65_536
#: Bytes of the .npy samples download per chunk [bytes].
NPY_CHUNK = 1 << 20

_RESPONSES: dict[int | str, dict[str, Any]] = {
    200: {"content": {"text/csv": {}, "application/octet-stream": {}},
          "description": "CSV `time,value` (header names the quantity and unit) or an .npy array"},
    **error_responses(401, 403, 404, 422)}
_FORMAT = Query("csv", description="`csv` (time [s], value [unit]) or `npy`")


def _ascii_unit(unit: str) -> str:
    """``unit`` in ASCII, as a header carries it the same to every client: micro as ``u`` (``µm/s`` -> ``um/s``, a
    spelling the readers accept), anything else outside ASCII as ``?``."""
    return unit.replace("µ", "u").replace("μ", "u").encode("ascii", "replace").decode("ascii")


def _unit_token(unit: str) -> str:
    """``unit`` as an ASCII file-name token, e.g. ``mm/s`` -> ``mm_s``, ``µm/s`` -> ``um_s`` (a header value is
    latin-1 at most; ASCII is what every client reads the same)."""
    return re.sub(r"[^A-Za-z0-9]+", "_", _ascii_unit(unit)).strip("_") or "unit"


def csv_chunks(samples: np.ndarray, fs: float, header: str) -> Iterator[bytes]:
    """CSV rows ``time,value``: time k / fs [s] (fs [Hz]) and the stored value, both as the shortest decimal that
    reads back as the same double (``repr``), so the values round-trip exactly (a float32 record's too)."""
    yield (header + "\n").encode("utf-8")
    for start in range(0, samples.size, CSV_ROWS):
        block = samples[start:start + CSV_ROWS]
        t = (np.arange(start, start + block.size) / fs).tolist()
        yield "".join([f"{a!r},{b!r}\n" for a, b in zip(t, block.tolist(), strict=True)]).encode("ascii")


def samples_response(stored: Samples, *, format: Literal["csv", "npy"]) -> StreamingResponse:
    """Stream the samples (as stored, in ``unit``) sampled at ``fs`` [Hz]: an .npy file of their dtype and bytes
    (``Content-Length``, ``X-Sample-Unit``), or a CSV ``time [s],<quantity> [<unit>]`` (:func:`csv_chunks`);
    the file is named ``<stem>.npy`` or ``<stem>-<unit>.csv``."""
    samples, fs, quantity, unit, stem = stored.samples, stored.fs, stored.quantity, stored.unit, stored.stem
    if format == "npy":
        head = io.BytesIO()
        np.lib.format.write_array_header_1_0(head, np.lib.format.header_data_from_array_1_0(samples))
        header = head.getvalue()
        data = memoryview(np.ascontiguousarray(samples)).cast("B")

        def npy() -> Iterator[bytes]:
            yield header
            for i in range(0, len(data), NPY_CHUNK):
                yield bytes(data[i:i + NPY_CHUNK])

        return StreamingResponse(npy(), media_type="application/octet-stream",
                                 headers={"Content-Disposition": f'attachment; filename="{stem}.npy"',
                                          "Content-Length": str(len(header) + len(data)),
                                          "X-Sample-Unit": _ascii_unit(unit)})
    disposition = f'attachment; filename="{stem}-{_unit_token(unit)}.csv"'
    return StreamingResponse(csv_chunks(samples, fs, f"time [s],{quantity} [{unit}]"),
                             media_type="text/csv; charset=utf-8", headers={"Content-Disposition": disposition})


@router.get("/runs/{run_id}/samples", summary="A run's raw samples (CSV or .npy)", responses=_RESPONSES)
def get_samples(*, run_id: RunId, format: Literal["csv", "npy"] = _FORMAT,
                _principal: Reader,
                session: SessionDep) -> Response:
    """The samples exactly as stored, in the run's unit (`si_scale` converts to SI): a CSV of time [s] and
    value, or a NumPy .npy array of the stored dtype."""
    return samples_response(domain.run_samples(session, run_id), format=format)


@router.get("/runs/{run_id}/channels/{number}/samples", summary="A channel's raw samples (CSV or .npy)",
            responses=_RESPONSES)
def get_channel_samples(*, run_id: RunId, number: ChannelNumber, format: Literal["csv", "npy"] = _FORMAT,
                        _principal: Reader,
                        session: SessionDep) -> Response:
    """The channel's samples exactly as stored, in the channel's unit (its `si_scale` converts to SI): a CSV of
    time [s] and value, or a NumPy .npy array of the stored dtype. The primary channel's are the run's samples
    (the same bytes as `GET /runs/{run_id}/samples`)."""
    return samples_response(domain.channel_samples(session, run_id, number), format=format)

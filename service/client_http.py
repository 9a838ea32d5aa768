"""What the typed client (:mod:`service.client`) sends and receives besides JSON: the error it raises and how it
reads one from an answer, the retry delay of a ``429``, form-field text and the streamed multipart body of an
upload.

:class:`ShimmylabError` carries the API's error object (``status``, ``code``, ``field``, ``message``, ``body``);
a server that cannot be reached or an answer that is not JSON raise it too (see :mod:`service.client`).
"""

from __future__ import annotations

import json
import math
import numbers
import uuid
from collections.abc import Callable, Iterator, Mapping
from datetime import date, datetime
from pathlib import Path
from typing import Any

import httpx
import numpy as np

#: Bytes per chunk of an upload (progress is reported per chunk).
UPLOAD_CHUNK = 256 * 1024


class ShimmylabError(Exception):
    """An error answer of the API (or no answer): ``status`` (HTTP, None without an answer), ``code`` (the API's
    stable code, e.g. ``outside_envelope``), ``field`` (the request field at fault, or None), ``message``, and
    ``body`` (the whole ``error`` object: ``violations``, ``envelope``, ``retry_after``, ...)."""

    def __init__(self, status: int | None, code: str, message: str, field: str | None = None,
                 body: Mapping[str, Any] | None = None) -> None:
        super().__init__(f"{status or '-'} {code}" + (f" ({field})" if field else "") + f": {message}")
        self.status = status
        self.code = code
        self.message = message
        self.field = field
        self.body = dict(body or {})


def flag(value: bool) -> str:
    """A query or form flag as the API reads it: ``true`` or ``false``."""
    return "true" if value else "false"


def form_value(value: Any) -> str:
    """The text of a form field: a number as the shortest text of its double (numpy scalars too: the ``repr`` of
    ``numpy.float64(0.17)`` is ``np.float64(0.17)``, which the API cannot read), a flag as ``true``/``false``, a
    time as ISO 8601, a list or mapping (``channels`` given in the metadata) as JSON."""
    if isinstance(value, list | tuple | Mapping):
        return json.dumps(value if isinstance(value, Mapping) else list(value), default=json_scalar)
    if isinstance(value, bool | np.bool_):
        return flag(bool(value))
    if isinstance(value, numbers.Integral):
        return str(int(value))
    if isinstance(value, numbers.Real):
        return repr(float(value))
    if isinstance(value, datetime | date):
        return value.isoformat()
    return str(value)


def retry_after(r: httpx.Response, err: ShimmylabError) -> float | None:
    """The seconds a 429 answer asks to wait (its ``Retry-After`` header, else the error's ``retry_after``)."""
    for value in (r.headers.get("Retry-After"), err.body.get("retry_after")):
        try:
            delay = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            continue
        if math.isfinite(delay) and delay >= 0:
            return delay
    return None


def json_scalar(value: Any) -> Any:
    """A numpy scalar as the Python number ``json`` writes (a channel's ``point`` from a DataFrame)."""
    if isinstance(value, np.generic):
        return value.item()
    raise TypeError(f"{type(value).__name__} is not JSON serializable")


def error_of(r: httpx.Response) -> ShimmylabError:
    """The :class:`ShimmylabError` of an error answer (the API's ``{"error": {...}}`` body, or its status)."""
    try:
        err = r.json()["error"]
        return ShimmylabError(r.status_code, str(err["code"]), str(err.get("message", "")), err.get("field"), err)
    except (ValueError, KeyError, TypeError):
        return ShimmylabError(r.status_code, f"http_{r.status_code}", r.text[:500])


def multipart_body(path: Path, fields: Mapping[str, str], progress: Callable[[int, int], None] | None
                   ) -> tuple[Iterator[bytes], int, str]:
    """A multipart/form-data body of ``fields`` and the file ``path`` as ``file``, streamed from the disk in
    :data:`UPLOAD_CHUNK` pieces (``progress(sent, total)`` after each); its length and Content-Type."""
    boundary = f"shimmylab-{uuid.uuid4().hex}"
    head = b"".join(f'--{boundary}\r\nContent-Disposition: form-data; name="{k}"\r\n\r\n{v}\r\n'.encode()
                    for k, v in fields.items())
    name = path.name.replace('"', "%22")
    head += (f'--{boundary}\r\nContent-Disposition: form-data; name="file"; filename="{name}"\r\n'
             "Content-Type: application/octet-stream\r\n\r\n").encode()
    tail = f"\r\n--{boundary}--\r\n".encode()
    size = path.stat().st_size

    def body() -> Iterator[bytes]:
        yield head
        sent = 0
        with path.open("rb") as fh:
            while chunk := fh.read(UPLOAD_CHUNK):
                sent += len(chunk)
                yield chunk
                if progress is not None:
                    progress(sent, size)
        if progress is not None and size == 0:
            progress(0, 0)
        yield tail

    return body(), len(head) + size + len(tail), f"multipart/form-data; boundary={boundary}"

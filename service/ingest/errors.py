"""Typed ingestion errors. Each carries a ``kind`` (the class of problem, mapped to an HTTP status by the
REST API) and a ``code`` (the specific check that failed, stable for tests and clients).

| kind                 | class                     | HTTP |
|----------------------|---------------------------|------|
| ``too_large``        | :class:`FileTooLargeError`     | 413  |
| ``unsupported_format`` | :class:`UnsupportedFormatError` | 415  |
| ``invalid_content``  | :class:`InvalidContentError`   | 422  |
| ``invalid_metadata`` | :class:`InvalidMetadataError`  | 422  |
"""

from __future__ import annotations

from calibration.errors import ShimmyError

#: HTTP status for each error kind (used by the REST API).
HTTP_STATUS: dict[str, int] = {"too_large": 413, "unsupported_format": 415, "invalid_content": 422,
                               "invalid_metadata": 422}


class IngestError(ShimmyError):
    """A record or its metadata that cannot be ingested; nothing was stored.

    Attributes
    ----------
    kind : str
        ``too_large``, ``unsupported_format``, ``invalid_content`` or ``invalid_metadata``.
    code : str
        The failed check, e.g. ``empty``, ``truncated``, ``non_finite``, ``speed``.
    field : str | None
        The metadata field at fault, for ``invalid_metadata``.
    """

    kind: str = "invalid_content"

    def __init__(self, message: str, *, code: str, field: str | None = None) -> None:
        super().__init__(message)
        self.code = code
        self.field = field

    @property
    def http_status(self) -> int:
        """The HTTP status the REST API answers with [-]."""
        return HTTP_STATUS[self.kind]

    def to_dict(self) -> dict[str, str | None]:
        """JSON body for an API error response."""
        return {"kind": self.kind, "code": self.code, "field": self.field, "message": str(self)}


class FileTooLargeError(IngestError):
    """The file exceeds the configured size limit (``SHIMMYLAB_MAX_UPLOAD_BYTES``)."""

    kind = "too_large"


class UnsupportedFormatError(IngestError):
    """Neither a UFF 58/58b file nor delimited text (CSV/TXT)."""

    kind = "unsupported_format"


class InvalidContentError(IngestError):
    """The file is readable as a known format but its content is unusable (empty, truncated, corrupt, not a
    time response, an unsupported quantity, NaN/inf, uneven sampling, too short, fs too low)."""

    kind = "invalid_content"


class InvalidMetadataError(IngestError):
    """The run metadata is missing or inconsistent (speed, strut length, gear, z_m, record selection, fs)."""

    kind = "invalid_metadata"


class RecordSelectionError(InvalidMetadataError):
    """A file holds several records and none (or no matching one) was selected; the message lists them."""

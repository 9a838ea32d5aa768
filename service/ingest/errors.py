"""Typed ingestion errors. Each carries a ``kind`` (the class of problem) and a ``code`` (the specific check
that failed, stable for tests and clients). The REST API maps the classes to HTTP statuses
(:data:`service.api.errors.ERROR_STATUS`); the CLI prints the message.

| kind                   | class                           |
|------------------------|---------------------------------|
| ``too_large``          | :class:`FileTooLargeError`      |
| ``unsupported_format`` | :class:`UnsupportedFormatError` |
| ``invalid_content``    | :class:`InvalidContentError`    |
| ``invalid_metadata``   | :class:`InvalidMetadataError`   |
"""

from __future__ import annotations

from calibration.errors import ShimmyError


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

    def to_dict(self) -> dict[str, str | None]:
        """JSON-serialisable form: kind, code, field, message."""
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

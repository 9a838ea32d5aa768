"""Errors of the service's use cases: what went wrong, in the domain's words, with a stable ``code``.

The use-case modules (:mod:`service.runs`, :mod:`service.predictions`, :mod:`service.calibrations`,
:mod:`service.gears`, :mod:`service.jobs`) raise these; none of them knows an HTTP status. The REST API maps
each class to its status in one table, :data:`service.api.errors.ERROR_STATUS`; the dashboard and the command
line show the message.

Every error is a :class:`calibration.errors.ShimmyError` and carries:

- ``code``: the stable machine-readable code (the class default, or a more specific one per raise:
  ``gear_not_found`` is a :class:`NotFoundError` with that code);
- ``field``: the request field or file key at fault, or None;
- ``retry_after_s``: when to retry [s], for :class:`BusyError` and :class:`TooManyError`;
- ``extra``: more keys for the error body (e.g. the envelope of an out-of-envelope condition).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

from calibration.errors import ShimmyError

__all__ = ["BusyError", "ConflictError", "ForbiddenError", "NotAcceptableError", "NotFoundError", "ServiceError",
           "TooManyError"]


class ServiceError(ShimmyError):
    """A refused service operation (a bad request in the domain's words: the default status 422).

    Parameters
    ----------
    message : str
        What was wrong and what is expected.
    code : str, optional
        Stable error code; default the class's :attr:`code`.
    field : str, optional
        The request field or file key at fault.
    retry_after_s : int, optional
        When to retry [s].
    extra : mapping, optional
        More keys for the error body.
    """

    code: ClassVar[str] = "invalid_request"

    def __init__(self, message: str, *, code: str | None = None, field: str | None = None,
                 retry_after_s: int | None = None, extra: Mapping[str, Any] | None = None) -> None:
        super().__init__(message)
        if code is not None:
            self.code = code  # type: ignore[misc]
        self.field = field
        self.retry_after_s = retry_after_s
        self.extra = dict(extra or {})


class NotFoundError(ServiceError):
    """The run, calibration, job, schedule or gear named does not exist."""

    code: ClassVar[str] = "not_found"


class ForbiddenError(ServiceError):
    """The caller may not do this to this resource, whatever its role (e.g. cancel a job another key asked for)."""

    code: ClassVar[str] = "forbidden"


class ConflictError(ServiceError):
    """The operation conflicts with the stored state (already excluded, a gear in use, a finished job)."""

    code: ClassVar[str] = "conflict"


class NotAcceptableError(ServiceError):
    """The representation asked for is not available for this resource (e.g. a PNG of a failed fit)."""

    code: ClassVar[str] = "not_acceptable"


class TooManyError(ServiceError):
    """A per-key or per-client limit is reached (active jobs, writes per minute): retry later."""

    code: ClassVar[str] = "rate_limited"


class BusyError(ServiceError):
    """The service cannot do it now (a queue or a lock is busy), though the request is valid: retry shortly."""

    code: ClassVar[str] = "unavailable"

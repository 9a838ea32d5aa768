"""The gear registry's errors: each a :class:`~service.errors.ServiceError` with a stable ``code``, the gear-file
key at fault, and the error body's ``field`` (the REST API maps the classes to HTTP statuses)."""

from __future__ import annotations

from typing import ClassVar

from service.errors import BusyError, ConflictError, NotFoundError, ServiceError


class GearRegistryError(ServiceError):
    """A refused registry operation, with a stable ``code`` (the REST API maps the class to its HTTP status in
    :data:`service.api.errors.ERROR_STATUS`: this module knows none).

    Attributes
    ----------
    code : str
        Stable error code (``gear_not_found``, ``gear_in_use``, ``gear_conflict``, ``invalid_gear``,
        ``too_large``, ``gear_busy``).
    key : str | None
        The gear-file key at fault (invalid content), or the request field; also the error body's ``key``.
    field : str | None
        The error body's ``field``: ``key``, else ``file`` for invalid content and None otherwise.
    """

    code: ClassVar[str] = "invalid_gear"
    #: The ``field`` of an error without a ``key``: the file, for invalid content.
    field_without_key: ClassVar[str | None] = "file"

    def __init__(self, message: str, *, key: str | None = None, retry_after_s: int | None = None) -> None:
        super().__init__(message, field=key or self.field_without_key, retry_after_s=retry_after_s,
                         extra={"key": key})
        self.key = key


class InvalidGearError(GearRegistryError):
    """The gear file is not valid (not TOML, a missing or unknown key, a value out of range, too large)."""


class GearTooLargeError(InvalidGearError):
    """The gear file is over the size limit."""

    code: ClassVar[str] = "too_large"


class GearBusyError(GearRegistryError, BusyError):
    """Concurrent registrations kept taking the version first: the content is valid, retry shortly."""

    code: ClassVar[str] = "gear_busy"
    field_without_key: ClassVar[str | None] = None
    #: When to retry [s].
    RETRY_AFTER_S: ClassVar[int] = 1

    def __init__(self, message: str, *, key: str | None = None) -> None:
        super().__init__(message, key=key, retry_after_s=self.RETRY_AFTER_S)


class GearNotFoundError(GearRegistryError, NotFoundError, LookupError):
    """No such gear name or version."""

    code: ClassVar[str] = "gear_not_found"
    field_without_key: ClassVar[str | None] = None


class GearInUseError(GearRegistryError, ConflictError):
    """The version is used by runs or calibrations."""

    code: ClassVar[str] = "gear_in_use"
    field_without_key: ClassVar[str | None] = None


class GearConflictError(GearRegistryError, ConflictError):
    """The same content is registered under another name."""

    code: ClassVar[str] = "gear_conflict"
    field_without_key: ClassVar[str | None] = None

"""Typed exceptions of the science package. The service maps them to 4xx responses."""

from __future__ import annotations


class ShimmyError(ValueError):
    """Base class: a bad input to a shimmylab computation, with a message for the user."""


class GearFileError(ShimmyError):
    """A gear file (or an override) is missing a key or holds an invalid value.

    Attributes
    ----------
    key : str
        The offending key ("" when the file as a whole is bad).
    """

    def __init__(self, key: str, message: str) -> None:
        super().__init__(message)
        self.key = key


class ConditionError(ShimmyError):
    """An operating condition outside the model's domain (e.g. speed <= 0).

    Attributes
    ----------
    field : str or None
        The condition at fault (``speed``, ``load``, ``strut_outer_length``, a gear key), when one is known.
    """

    def __init__(self, message: str, *, field: str | None = None) -> None:
        super().__init__(message)
        self.field = field

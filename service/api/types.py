"""Types shared by the REST API's models: the page of a list.

:class:`Page` is the one shape of a paged answer (``GET /runs``, ``/jobs``, ``/calibrations``): the items of the
page, how many match, the page size and how many were skipped. A list's page model names its items and words its
counts::

    class JobPage(Page[JobOut]):
        \"\"\"A page of jobs, newest first.\"\"\"

        total: int = Field(description="jobs matching the filters [-]")

The model's name and docstring are its OpenAPI schema's name and description.
"""

from __future__ import annotations

from typing import Generic, TypeVar

from pydantic import BaseModel, Field

__all__ = ["CountsFirst", "Page"]

T = TypeVar("T")


class Page(BaseModel, Generic[T]):
    """A page of a list: its items, how many match, the page size and how many were skipped."""

    items: list[T]
    total: int = Field(description="items matching the filters [-]")
    limit: int = Field(description="page size [-]")
    offset: int = Field(description="items skipped [-]")


class CountsFirst(BaseModel):
    """Mixed in after :class:`Page` (``class RunPage(Page[RunOut], CountsFirst)``), it puts ``total``, ``limit``
    and ``offset`` before ``items`` in the page's schema and JSON: pydantic orders the fields by the class that
    declares them first in reversed method resolution order. The descriptions stay those of the page."""

    total: int
    limit: int
    offset: int

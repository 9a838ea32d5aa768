"""Types shared by the REST API's models: the page of a list, and the gear and calibration a computing query names.

:class:`Page` is the one shape of a paged answer (``GET /runs``, ``/jobs``, ``/calibrations``): the items of the
page, how many match, the page size and how many were skipped. A list's page model names its items and words its
counts::

    class JobPage(Page[JobOut]):
        \"\"\"A page of jobs, newest first.\"\"\"

        total: int = Field(description="jobs matching the filters [-]")

The model's name and docstring are its OpenAPI schema's name and description.

:data:`GearRef` and :data:`CalibrationRef` carry the constraints of a query's ``gear`` and ``calibration`` (the
prediction, map and limit-cycle queries); the field gives the default and the description::

    gear: GearRef = Field(description="gear name, e.g. `paper-nlg`")
    calibration: CalibrationRef | None = Field(None, description="`latest`, an id, or `nominal`")
"""

from __future__ import annotations

from typing import Annotated, Generic, TypeVar

from pydantic import BaseModel, Field

from service.common import ID_PATTERN
from service.gears import NAME_PATTERN

__all__ = ["CalibrationRef", "CountsFirst", "GearRef", "Page"]

#: A registered gear's name (:data:`service.gears.NAME_PATTERN`, 1-200 characters).
GearRef = Annotated[str, Field(min_length=1, max_length=200, pattern=f"^{NAME_PATTERN}$")]
#: A calibration: ``latest`` (the gear's newest succeeded one), ``nominal`` (the gear file's own coefficients) or an
#: id.
CalibrationRef = Annotated[str, Field(pattern=f"^(latest|nominal|{ID_PATTERN})$")]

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

"""Fixtures of the job tests beyond the shared ones of ``tests/service/conftest.py``.

``fresh_pg``: a new PostgreSQL database at head, without data, for the worker subprocess tests.
"""

from __future__ import annotations

from collections.abc import Iterator

import pytest

from service.migrate import upgrade


@pytest.fixture
def fresh_pg(pg_server: object) -> Iterator[str]:
    """A new PostgreSQL database at head, without data (dropped afterwards): for worker subprocess tests."""
    url = pg_server.create("w")  # type: ignore[attr-defined]
    upgrade(url)
    yield url
    pg_server.release(url)  # type: ignore[attr-defined]

"""Helpers of the page tests without a browser (imported by the test modules)."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from fastapi.testclient import TestClient
from sqlalchemy import Engine

from service.app import create_app
from service.auth import create_key
from service.settings import Settings
from tests.web.test_session import sign_in


@contextmanager
def signed_in_client(engine: Engine, url: str, role: str = "reader") -> Iterator[TestClient]:
    """A TestClient of an app on ``engine`` (database ``url``; no rate limit, no key cache), signed in through
    the sign-in form with a new key of ``role``."""
    key = create_key(engine, role=role).key
    app = create_app(Settings(database_url=url, rate_limit_per_minute=0, api_key_cache_s=0.0), engine=engine)
    with TestClient(app, base_url="http://testserver") as client:
        sign_in(client, key)
        yield client

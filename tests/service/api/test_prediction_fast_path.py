"""A repeated ``GET /predictions`` is answered from the cache before routing (``service.app``'s
``CachedPredictionMiddleware``): the same bytes and headers as the route's answer, and the same refusals -- an
unknown key, reads that need a key, the expensive-read limit -- as without it."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.auth import create_key
from service.db import make_engine
from tests.service.jobs_support import fast_settings

PARAMS = {"gear": "bench-uav", "strut_outer_length": 0.13, "speed": 11.0, "features": "false"}
PATH = "/api/v1/predictions"


@pytest.fixture
def make_client(calibrated):
    engines, clients = [], []

    def make(**overrides: object) -> TestClient:
        engine = make_engine(calibrated.url)
        settings = fast_settings(calibrated.url, latest_calibration_ttl_s=60.0, api_key_cache_s=60.0, **overrides)
        client = TestClient(create_app(settings, engine=engine))
        client.__enter__()
        engines.append(engine)
        clients.append(client)
        return client

    yield make
    for c in clients:
        c.__exit__(None, None, None)
    for e in engines:
        e.dispose()


def _fast_hits(client: TestClient) -> int:
    return client.app.state.calibration_store.queries.hits


def test_a_repeated_query_gets_the_routes_bytes_and_headers_without_routing(make_client):
    client = make_client()
    first = client.get(PATH, params=PARAMS)
    assert first.status_code == 200, first.text
    hits = _fast_hits(client)
    again = client.get(PATH, params=PARAMS)
    assert _fast_hits(client) == hits + 1                      # answered by the fast path
    assert again.status_code == 200 and again.content == first.content
    assert dict(again.headers) == dict(first.headers)          # content type and length, security headers
    # another spelling of the same condition parses on the route, to the same cached answer
    other = client.get(PATH, params={**PARAMS, "speed": "11.0000000001"})
    assert other.status_code == 200 and other.content == first.content


def test_a_padded_spelling_is_answered_but_not_remembered(make_client):
    """``speed=11.000...0`` padded to 20 kB is the same condition: answered from the cached prediction, but its
    query string is not kept for the fast path (one client could otherwise hold ~64 kB per entry)."""
    from service.api.predictions import MAX_REMEMBERED_QUERY

    client = make_client()
    first = client.get(PATH, params=PARAMS)
    queries = client.app.state.calibration_store.queries
    kept = len(queries)
    padded = client.get(PATH, params={**PARAMS, "speed": "11." + "0" * 20_000})
    assert padded.status_code == 200 and padded.content == first.content
    assert len(queries) == kept and 20_000 > MAX_REMEMBERED_QUERY


def test_a_cached_query_still_checks_the_key(make_client, calibrated):
    client = make_client()
    assert client.get(PATH, params=PARAMS).status_code == 200
    bad = client.get(PATH, params=PARAMS, headers={"X-API-Key": "shm_not-a-key"})
    assert bad.status_code == 401 and bad.json()["error"]["code"] == "invalid_api_key"
    key = create_key(client.app.state.engine, role="reader").key
    ok = client.get(PATH, params=PARAMS, headers={"X-API-Key": key})   # checked by the route, then remembered
    hits = _fast_hits(client)
    again = client.get(PATH, params=PARAMS, headers={"X-API-Key": key})
    assert ok.status_code == again.status_code == 200 and again.content == ok.content
    assert _fast_hits(client) == hits + 1


def test_reads_that_need_a_key_are_not_answered_anonymously_from_the_cache(make_client):
    client = make_client(read_requires_key=True)
    key = create_key(client.app.state.engine, role="reader").key
    assert client.get(PATH, params=PARAMS, headers={"X-API-Key": key}).status_code == 200
    anonymous = client.get(PATH, params=PARAMS)
    assert anonymous.status_code == 401


def test_the_expensive_read_limit_still_counts_cached_answers(make_client):
    client = make_client(expensive_rate_limit_per_minute=2, expensive_rate_limit_burst=2)
    codes = [client.get(PATH, params=PARAMS).status_code for _ in range(3)]
    assert codes == [200, 200, 429]

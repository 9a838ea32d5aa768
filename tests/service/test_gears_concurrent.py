"""Concurrent gear registrations against a real server, on SQLite and PostgreSQL: exactly one new version per
distinct content, the same content answered with its existing version, and no 5xx (SQLite takes the write lock up
front; PostgreSQL serialises the registry's writers)."""

from __future__ import annotations

from concurrent.futures import ThreadPoolExecutor

import httpx
import pytest
from sqlalchemy import select

from calibration.gear import GEAR_DIR
from service import tables
from tests.service.api_support import auth

BENCH = (GEAR_DIR / "bench-uav.toml").read_text()


def _content(i: int) -> str:
    """The bench gear with a distinct m_low (a valid, distinct content per i)."""
    assert "m_low = 1.3 " in BENCH
    return BENCH.replace("m_low = 1.3 ", f"m_low = {1.3 + 0.001 * (i + 1):.3f} ", 1)


@pytest.mark.parametrize("clients", [8, 32])
@pytest.mark.parametrize("distinct", [False, True], ids=["same", "different"])
def test_concurrent_registrations_give_one_version_per_content(live_server, keys, engine, clients, distinct):
    bodies = [_content(i if distinct else 0) for i in range(clients)]
    headers = {"Content-Type": "application/toml", **auth(keys["uploader"])}

    def post(body: str) -> httpx.Response:
        return httpx.post(f"{live_server.url}/api/v1/gears", content=body.encode(), headers=headers, timeout=60.0)

    with ThreadPoolExecutor(clients) as pool:
        answers = list(pool.map(post, bodies))
    statuses = [r.status_code for r in answers]
    assert all(s < 500 for s in statuses), [(r.status_code, r.text[:200]) for r in answers if r.status_code >= 500]
    assert all(s in (200, 201) for s in statuses), [r.text[:200] for r in answers if r.status_code not in (200, 201)]
    n_distinct = len(set(bodies))
    assert statuses.count(201) == n_distinct
    with engine.connect() as conn:
        rows = conn.execute(select(tables.Gear.version, tables.Gear.content).where(
            tables.Gear.name == "bench-uav").order_by(tables.Gear.version)).all()
    assert [v for v, _ in rows] == list(range(1, n_distinct + 1))
    assert {c for _, c in rows} == set(bodies)
    by_content = {c: v for v, c in rows}
    assert all(r.json()["version"] == by_content[b] for r, b in zip(answers, bodies, strict=True))


def test_concurrent_registrations_over_the_gear_write_limit(make_app, keys, engine):
    """The default limit (30 gear writes a minute per key): of 32 concurrent registrations of distinct contents by
    one key, 30 are stored (one version each) and 2 answer 429 with Retry-After; nothing else, no 5xx."""
    from tests.service.api_support import LiveServer

    app = make_app(gear_rate_limit_per_minute=30)
    bodies = [_content(i) for i in range(32)]
    headers = {"Content-Type": "application/toml", **auth(keys["uploader"])}
    with LiveServer(app) as server, ThreadPoolExecutor(32) as pool:
        answers = list(pool.map(lambda b: httpx.post(f"{server.url}/api/v1/gears", content=b.encode(),
                                                     headers=headers, timeout=60.0), bodies))
    statuses = sorted(r.status_code for r in answers)
    assert statuses == [201] * 30 + [429] * 2, [(r.status_code, r.text[:200]) for r in answers]
    assert all(int(r.headers["Retry-After"]) >= 1 for r in answers if r.status_code == 429)
    stored = {b for r, b in zip(answers, bodies, strict=True) if r.status_code == 201}
    with engine.connect() as conn:
        rows = conn.execute(select(tables.Gear.version, tables.Gear.content).where(
            tables.Gear.name == "bench-uav").order_by(tables.Gear.version)).all()
    assert [v for v, _ in rows] == list(range(1, 31)) and {c for _, c in rows} == stored

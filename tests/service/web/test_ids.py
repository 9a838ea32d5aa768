"""Dashboard pages bound their ids like the API (one path type, one MAX_ID): an id past the 32-bit columns, or past
SQLite's 64-bit integers, is a 422 -- never a 500 -- on SQLite and PostgreSQL."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from service.common import MAX_ID
from tests.web.test_session import sign_in

PAGES = ["/runs/{id}", "/calibrations/{id}", "/gears/bench-uav?version={id}"]


@pytest.mark.parametrize("page", PAGES)
@pytest.mark.parametrize("value", [0, 2**31, 2**63, 10**30])
def test_dashboard_ids_out_of_range_are_refused(app, keys, page, value):
    with TestClient(app, base_url="http://testserver", raise_server_exceptions=False) as c:
        assert sign_in(c, keys["reader"]).status_code == 303
        r = c.get(page.format(id=value))
        assert r.status_code == 422, (r.status_code, r.text[:300])


@pytest.mark.parametrize("page", PAGES)
def test_dashboard_ids_in_range_are_looked_up(app, keys, page):
    with TestClient(app, base_url="http://testserver", raise_server_exceptions=False) as c:
        sign_in(c, keys["reader"])
        assert c.get(page.format(id=MAX_ID)).status_code == 404

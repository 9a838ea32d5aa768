"""The runs table without a browser (TestClient, SQLite): its filters are the API's names
(``strut_outer_length_min``/``_max``, ``speed_min``/``_max``, ``gear``, and ``flag``), its sort keys those of
:data:`service.runs.SORTS`; the form, the sort links and the CSV download carry them; the old ``strut_min`` and
``strut_max`` are not read."""

from __future__ import annotations

import re

import pytest

from tests.service.db_support import bundled_sqlite, ingest_conditions
from tests.service.records import dataset, velocity, write_uff
from tests.web.web_support import signed_in_client

#: (label, L1 [m], V [m/s]) of the stored runs, in id order.
CONDITIONS = [("A", 0.12, 5.0), ("B", 0.15, 9.0), ("C", 0.17, 7.0)]


@pytest.fixture(scope="module")
def client(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runstable")
    url, engine = bundled_sqlite(tmp)
    ingest_conditions(engine, write_uff(tmp / "run.uff", [dataset(velocity(5))]), CONDITIONS)
    with signed_in_client(engine, url) as c:
        yield c
    engine.dispose()


def _labels(page: str) -> list[str]:
    rows = re.findall(r'<tr data-run-id="\d+">\s*<td><a [^>]*>\d+</a></td><td>([^<]*)</td>', page)
    return rows


def test_the_length_filter_is_named_as_in_the_api(client):
    page = client.get("/runs?strut_outer_length_min=0.13&strut_outer_length_max=0.16&sort=id&order=asc").text
    assert _labels(page) == ["B"]
    assert 'name="strut_outer_length_min" value="0.13"' in page and 'name="strut_outer_length_max" value="0.16"' in page
    assert "strut_min" not in page and "strut_max" not in page
    csv = re.search(r'id="runs-csv-run" download\s+href="([^"]+)"', page).group(1)
    assert "strut_outer_length_min=0.13" in csv and "strut_outer_length_max=0.16" in csv
    next_sort = re.search(r'<a href="([^"]+)">L1', page).group(1)
    assert "sort=strut_outer_length" in next_sort and "strut_outer_length_min=0.13" in next_sort


def test_the_old_names_are_not_read(client):
    page = client.get("/runs?strut_min=0.13&strut_max=0.16&sort=id&order=asc").text
    assert _labels(page) == ["A", "B", "C"]


def test_sort_by_length_and_speed(client):
    assert _labels(client.get("/runs?sort=strut_outer_length&order=desc").text) == ["C", "B", "A"]
    assert _labels(client.get("/runs?sort=speed&order=asc").text) == ["A", "C", "B"]
    assert _labels(client.get("/runs?sort=no-such-column&order=asc").text) == ["A", "B", "C"]  # by id


def test_speed_gear_and_unreadable_bounds(client):
    assert _labels(client.get("/runs?speed_min=7&order=asc").text) == ["B", "C"]
    assert _labels(client.get("/runs?gear=bench-uav&speed_max=7&order=asc").text) == ["A", "C"]
    assert _labels(client.get("/runs?gear=paper-nlg").text) == []
    assert _labels(client.get("/runs?strut_outer_length_min=abc&order=asc").text) == ["A", "B", "C"]  # no bound

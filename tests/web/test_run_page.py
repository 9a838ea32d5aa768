"""The run page without a browser (TestClient, SQLite): a multi-channel run lists every channel -- role, what
its position means, record, the main and bending features or why there are none -- and wires one spectrum
view per channel by data attributes, and links each channel's samples download (CSV, .npy); a single-channel run
shows one spectrum and no channels table."""

from __future__ import annotations

import html
import re

import pytest

from calibration import features
from service.ingest import ingest
from tests.service.db_support import bundled_sqlite
from tests.service.records import dataset, velocity, write_uff
from tests.web.web_support import signed_in_client

META = {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 5.0}
#: Three records at 1000 Hz: too slow a rate for the bending band (the lateral channel says why).
MAPPING = [{"record": 1, "role": "lateral", "position": 0.08}, {"record": 2, "role": "torsion", "position": 0.05},
           {"record": 3, "role": "other"}]


@pytest.fixture(scope="module")
def env(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("runpage")
    url, engine = bundled_sqlite(tmp)
    scan = write_uff(tmp / "scan.uff", [dataset(velocity(1), node=1), dataset(velocity(2, f0=11.0), node=2),
                                        dataset(velocity(3), node=3)])
    single = write_uff(tmp / "single.uff", [dataset(velocity(4))])
    runs = {"scan": ingest(engine, scan, {**META, "channels": MAPPING}).summary,
            "single": ingest(engine, single, META).summary}
    with signed_in_client(engine, url) as client:
        yield client, runs
    engine.dispose()


def _text(markup: str) -> str:
    return " ".join(html.unescape(re.sub(r"<[^>]+>", " ", markup)).split())


def _rows(page: str) -> dict[int, str]:
    """The channels table's rows by channel number: their opening tag and cells."""
    body = page.split('id="channels-table"', 1)[1].split("</table>", 1)[0]
    return {int(n): row for n, row in re.findall(r'<tr class="pickable" data-channel="(\d+)"(.*?)</tr>', body, re.S)}


def _cell(row: str, cls: str) -> str:
    found = re.search(rf'<td [^>]*class="[^"]*\b{cls}\b[^"]*"[^>]*>(.*?)</td>', row, re.S)
    assert found, f"no cell .{cls} in {row[:300]}"
    return _text(found.group(1))


def test_multi_channel_run_page_lists_every_channel_with_its_features(env):
    client, runs = env
    run = runs["scan"]
    page = client.get(f"/runs/{run['run_id']}")
    assert page.status_code == 200
    rows = _rows(page.text)
    assert sorted(rows) == [c["number"] for c in run["channels"]] == [1, 2, 3]
    lateral, torsion, other = run["channels"]
    for ch in run["channels"]:
        row = rows[ch["number"]]
        assert _cell(row, "ch-role") == ch["role"]
        assert _cell(row, "record").startswith(str(ch["record"]))
        main = ch["features"]["main"]
        if main is None:
            assert "not fitted" in _cell(row, "main-none") and 'data-main-half-band' not in row
            continue
        assert _cell(row, "fd") == f"{main['frequency_hz']:.4g} ± {main['frequency_std']:.2g}"
        assert _cell(row, "ad") == f"{main['amplitude']:.3g} ± {main['amplitude_std']:.2g}"
        assert _cell(row, "zd") == f"{main['zeta']:.3g} ± {main['zeta_std']:.2g}"
        half = max(features.AMPLITUDE_BAND_MIN, features.AMPLITUDE_BAND_REL * main["frequency_hz"])
        assert float(re.search(r'data-main-half-band="([^"]+)"', row).group(1)) == pytest.approx(half)
    assert _cell(rows[1], "position") == "z_m = 0.08 below the clamp"
    assert _cell(rows[2], "position") == "r = 0.05 from the steering axis"
    assert _cell(rows[3], "position") == "–"
    # the lateral channel says why it has no bending peak (fs 1000 Hz); the others are not lateral
    reason = lateral["features"]["bending"]["reason"]
    assert lateral["features"]["bending"]["available"] is False and reason
    assert _cell(rows[1], "bending-none") == " ".join(f"unavailable: {reason}".split())
    assert "bending_unavailable" in _cell(rows[1], "flags")
    assert "lateral channels only" in _cell(rows[2], "bending-none") and torsion["features"]["bending"] is None
    assert other["role"] == "other" and 'data-primary="true"' in rows[1] and 'data-primary="false"' in rows[3]
    # each row links to its own channel's samples (CSV and .npy); the top button stays the run's (primary) download
    for n, row in rows.items():
        links = re.findall(r'<a href="([^"]+)"[^>]*\bdownload\b', row.split('class="samples"', 1)[1])
        assert links == [f"/api/v1/runs/{run['run_id']}/channels/{n}/samples",
                         f"/api/v1/runs/{run['run_id']}/channels/{n}/samples?format=npy"], (n, links)
        assert 'data-label="Samples"' in row
    top = re.search(r'<a [^>]*id="samples-link"[^>]*>', page.text).group(0)
    assert f'href="/api/v1/runs/{run["run_id"]}/samples"' in top
    for n in rows:  # the links answer with that channel's samples
        r = client.get(f"/api/v1/runs/{run['run_id']}/channels/{n}/samples")
        assert r.status_code == 200 and r.text.startswith(f"time [s],velocity [{run['channels'][n - 1]['unit']}]")
    # one spectrum view, wired by data attributes (no inline script: the CSP allows none)
    assert page.text.count('data-widget="channel-spectra"') == 1
    assert f'data-run="{run["run_id"]}"' in page.text
    assert f'data-bending-band="{features.BENDING_BAND[0]},{features.BENDING_BAND[1]}"' in page.text
    assert not re.search(r"<script(?![^>]*\bsrc=)[^>]*>", page.text)


def test_single_channel_run_page_has_one_spectrum_and_no_channels_table(env):
    client, runs = env
    run = runs["single"]
    (ch,) = run["channels"]
    page = client.get(f"/runs/{run['run_id']}").text
    assert 'id="channels-table"' not in page and ">Channels" not in page
    assert page.count('data-widget="channel-spectra"') == 1 and page.count('id="spectrum"') == 1
    view = re.search(r'<div id="spectra"[^>]*>', page).group(0)
    assert 'data-channel="1"' in view and 'data-role="lateral"' in view
    fd = ch["features"]["main"]["frequency_hz"]
    assert f"{fd:.4g} ± " in _text(page.split('id="features"', 1)[1].split("</dl>", 1)[0])
    assert "Bending peak" in page and "unavailable" in page  # 1000 Hz: no bending band, and the page says so


def test_runs_list_counts_each_runs_channels(env):
    """The runs table says how many channels a run has and, for a scan run, their roles."""
    client, runs = env
    page = client.get("/runs?sort=id&order=asc").text
    cells = {int(rid): _text(cell) for rid, cell in
             re.findall(r'<tr data-run-id="(\d+)">.*?<td class="channels"[^>]*>(.*?)</td>', page, re.S)}
    assert cells[runs["scan"]["run_id"]] == "3 (lateral, torsion, other)"
    assert cells[runs["single"]["run_id"]] == "1"


def test_pages_name_an_icon_that_is_served(env):
    """Every page links the SVG icon, served also at /favicon.ico (where browsers and the API docs look)."""
    client, runs = env
    page = client.get(f"/runs/{runs['single']['run_id']}").text
    assert '<link rel="icon" href="/static/favicon.svg"' in page
    for path in ("/static/favicon.svg", "/favicon.ico"):
        r = client.get(path)
        assert r.status_code == 200 and r.headers["content-type"].startswith("image/svg+xml")
        assert r.text.startswith("<svg")

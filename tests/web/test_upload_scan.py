"""The dashboard's upload page with a PSV scan export in a real Chromium: the file's records in a table (label,
point, signal kind, quantity, samples), a role and a position for each vibrometer record only (references and
spectra cannot take one), and the upload storing the run with the chosen mapping (checked through the API)."""

from __future__ import annotations

import re
from pathlib import Path

import httpx
import pytest

from service.bench_data import ScanPoint, tacho_signal, write_psv_scan
from tests.service.records import velocity

pytestmark = pytest.mark.slow

FS = 1000.0
#: Screenshot of the upload page with the scan's records (kept for the closing note).
SCREENSHOT = Path(__file__).resolve().parents[2] / "var" / "screenshots" / "upload-psv-scan.png"


def _psv(directory: Path) -> Path:
    n = int(35 * FS)
    tacho = tacho_signal(n, FS, 5.3)
    points = [ScanPoint(11, velocity(31, FS, 35.0), tacho), ScanPoint(12, velocity(32, FS, 35.0), tacho),
              ScanPoint(13, velocity(33, FS, 35.0), tacho), ScanPoint(14, velocity(34, FS, 35.0), None)]
    path = directory / "psv-scan.uff"
    write_psv_scan(path, points, FS)
    return path


def test_upload_a_psv_scan_with_a_mapping_chosen_in_the_table(server, page_as, tmp_path):
    scan = _psv(tmp_path)
    page = page_as("uploader")
    page.goto("/upload")
    page.set_input_files("#file", str(scan))
    page.wait_for_selector("#records:not([hidden]) #records-table tbody tr.vib")
    rows = page.locator("#records-table tbody tr[data-record]")
    assert rows.count() == 11  # 4 velocity records, 3 tacho references, 4 auto-power spectra
    texts = [rows.nth(i).inner_text() for i in range(rows.count())]
    assert "Vib  Velocity" in texts[0] and "response time record" in texts[0] and "35000" in texts[0]
    assert "Ref1  Voltage" in texts[1] and "reference time record" in texts[1] and "voltage [V]" in texts[1]
    assert "Vib  AP Velocity^2" in texts[2] and "spectrum" in texts[2]
    # only the vibrometer records can take a role
    assert page.locator("#records-table tr.vib select.role-select").count() == 4
    assert page.locator("#records-table tr.ref select, #records-table tr.spec select").count() == 0
    assert "scanning head" in page.locator("#records-note").inner_text()
    page.fill("#strut_outer_length", "0.17")
    page.fill("#speed", "10")
    page.fill("input[name=label]", "PSV-scan")
    page.select_option('#records-table tr[data-point="12"] select.role-select', "lateral")
    page.fill('#records-table tr[data-point="12"] input.position', "0.08")
    page.select_option('#records-table tr[data-point="14"] select.role-select', "torsion")
    page.fill('#records-table tr[data-point="14"] input.position', "0.05")
    SCREENSHOT.parent.mkdir(parents=True, exist_ok=True)
    page.screenshot(path=str(SCREENSHOT), full_page=True)
    page.click("#upload-button")
    page.wait_for_url(re.compile(r".*/runs/\d+$"))
    run_id = int(page.url.rsplit("/", 1)[1])
    api = httpx.get(f"{server.base}/api/v1/runs/{run_id}").json()
    assert api["label"] == "PSV-scan" and api["channel_rule"] == "explicit"
    assert [(c["node"], c["record"], c["role"], c["position"]) for c in api["channels"]] == [
        (12, 4, "lateral", 0.08), (14, 10, "torsion", 0.05)]


def test_a_refused_mapping_is_shown_at_its_row(page_as, tmp_path):
    page = page_as("uploader")
    page.goto("/upload")
    page.set_input_files("#file", str(_psv(tmp_path)))
    page.wait_for_selector("#records:not([hidden]) #records-table tbody tr.vib")
    page.fill("#strut_outer_length", "0.17")
    page.fill("#speed", "10")
    page.select_option('#records-table tr[data-point="11"] select.role-select', "torsion")
    page.fill('#records-table tr[data-point="11"] input.position', "0.05")
    page.click("#upload-button")  # no lateral channel: refused, nothing stored
    page.wait_for_selector('[data-error-for="channels"]:not(:empty)')
    assert "lateral" in page.locator('[data-error-for="channels"]').inner_text()

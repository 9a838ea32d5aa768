"""The prediction page's limit-cycle diagram in Chromium: the note gives each branch's hysteresis speed or the
API's reason why it has none, and shades no hysteresis interval where there is no hysteresis speed."""

from __future__ import annotations

import httpx
import pytest

pytestmark = pytest.mark.slow


def _predict(page, length: str, speed: str, load: str, *, gear: str | None = None,
             calibration: str | None = None) -> None:
    """Open the prediction page, ask at L1 ``length`` [m], V ``speed`` [m/s] and F_z ``load`` [N] (and the gear
    and calibration if given), and wait until the limit-cycle diagram of that load is drawn."""
    page.goto("/predictions")
    page.wait_for_selector("#verdict-card:not([hidden])", timeout=180_000)   # the shared server may be busy
    if gear is not None:
        page.select_option("#p-gear", gear)
    page.fill("#p-length", length)
    page.fill("#p-speed", speed)
    page.fill("#p-load", load)
    if calibration is not None:
        page.fill("#p-cal", calibration)
    page.click("#predict-button")
    page.wait_for_selector(f"#verdict:has-text('L1 = {length}')")
    page.wait_for_selector(f"#cycles[data-load='{load}']", state="attached", timeout=120_000)


def test_the_note_gives_the_hysteresis_reason_and_nothing_is_shaded_without_a_hysteresis_speed(server, page_as,
                                                                                               tmp_path):
    """Paper gear, nominal, 400 kN, 5 m/s: a subcritical torsional Hopf point at 5.27 m/s whose branch folds, the
    cycle past the fold unstable (the lateral pair is unstable there): no hysteresis speed, and the note says why
    (it used to shade the interval all the same)."""
    page = page_as("reader")
    _predict(page, "1.688", "5", "400000", gear="paper-nlg", calibration="nominal")
    lo, hi = page.locator("#cycles").get_attribute("data-range").split(":")
    api = httpx.get(f"{server.base}/api/v1/limit-cycles", params={
        "gear": "paper-nlg", "calibration": "nominal", "strut_outer_length": 1.688, "load": 400000,
        "speed_min": lo, "speed_max": hi, "points": 60}, timeout=120).json()
    sub = [b for b in api["branches"] if b["hopf"]["criticality"] == "subcritical"]
    assert sub and sub[0]["hysteresis_interval"] and sub[0]["hysteresis_speed"] is None, api
    note = page.locator("#cycles-note").inner_text()
    for b in api["branches"]:
        assert b["hysteresis_reason"] in note, (b["hysteresis_reason"], note)
    assert "shaded" not in note and "survives up to the fold" not in note
    assert page.locator("#cycles").get_attribute("data-shaded") == "0"
    assert page.locator("#cycles").get_attribute("data-banded") == "0"      # nominal: no band
    # one short sentence about the band, not the API's field documentation
    assert "No band (nominal coefficients)." in note and "amplitude_std" not in note and "std from" not in note
    page.locator("#cycles").screenshot(path=str(tmp_path / "cycles-400kN.png"))


def test_the_calibrated_diagram_shades_the_amplitude_band(server, page_as, tmp_path):
    """Bench gear under the server's calibration, 150 N: every branch with a band is shaded around it (not near
    its Hopf point), and the note says in one sentence what the shading is."""
    page = page_as("reader")
    _predict(page, "0.125", "12", "150")
    page.wait_for_selector("#cycles:not([data-banded='0'])", state="attached", timeout=60_000)
    note = page.locator("#cycles-note").inner_text()
    assert "theta amplitude ± 1 std from the calibration" in note and "where it does not hold" in note
    assert "amplitude_std" not in note and "`" not in note and "No band" not in note
    assert "supercritical Hopf point: the cycle is born small, no hysteresis" in note
    page.locator("#cycles").screenshot(path=str(tmp_path / "cycles-bench.png"))

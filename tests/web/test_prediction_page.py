"""The prediction page in Chromium: it opens on a gear it can predict for, and what it says beside the
critical-speed curve belongs to that curve, however the curve requests of two predictions in a row come back."""

from __future__ import annotations

import httpx

CURVES = "/api/v1/predictions"   # the curve's batch request (POST, no query string)


def test_the_page_opens_on_a_calibrated_gear_when_an_uncalibrated_one_sorts_first(server, page_as):
    """A gear registered but never calibrated (named to sort before the bench gear) is offered in the form, but
    the page opens on the calibrated gear and answers with a verdict, not "no succeeded calibration"."""
    from calibration.gear import GEAR_DIR

    text = (GEAR_DIR / "bench-uav.toml").read_text().replace('name = "bench-uav"', 'name = "aa-uncalibrated"')
    r = httpx.post(f"{server.base}/api/v1/gears", content=text, timeout=60,
                   headers={"X-API-Key": server.keys["uploader"], "Content-Type": "application/toml"})
    assert r.status_code in (200, 201), r.text
    page = page_as("reader")
    page.goto("/predictions")
    assert "aa-uncalibrated" in page.locator("#p-gear option").all_inner_texts()
    page.wait_for_selector("#verdict-card:not([hidden])")
    assert page.locator("#p-gear").input_value() == "bench-uav"
    assert page.locator("#p-error").inner_text() == ""
    page.goto("/predictions?gear=aa-uncalibrated")        # asked for by name: the page says why it cannot
    page.wait_for_selector("#p-error:has-text('no succeeded calibration')")


def test_the_curve_note_describes_the_curve_drawn_when_an_older_curve_answers_late(page_as):
    """The page's first prediction (the gear's default load: no critical speed at any strut length) and a second
    one at 250 N (a torsional critical speed near 28 m/s) each ask for a curve. The first answer arrives after the
    second request was sent and before its answer: the note must not say "no critical speed" beside the curve of
    the second, which has one (as docs/img/dashboard-predictions-desktop.png once showed)."""
    page = page_as("reader")
    held = []
    page.route(lambda url: url.endswith(CURVES), lambda route: held.append(route))
    page.goto("/predictions")
    page.wait_for_selector("#verdict-card:not([hidden])", timeout=180_000)  # the shared server may be busy
    while not held:                         # the first curve's request, held
        page.wait_for_timeout(50)
    page.fill("#p-length", "0.125")
    page.fill("#p-speed", "12")
    page.fill("#p-load", "250")
    page.click("#predict-button")
    page.wait_for_selector("#verdict:has-text('F_z = 250')")
    while len(held) < 2:                    # the second curve's request, held
        page.wait_for_timeout(50)
    first, second = held
    assert first.request.post_data_json["conditions"][0].get("load") is None
    assert second.request.post_data_json["conditions"][0]["load"] == 250
    with page.expect_response(lambda r: r.request == first.request):
        first.continue_()                   # the older answer comes back first ...
    page.wait_for_timeout(500)              # ... and the page has handled it
    with page.expect_response(lambda r: r.request == second.request):
        second.continue_()
    page.wait_for_selector("#curve-note[data-load='250']", state="attached", timeout=60_000)
    names = page.evaluate("() => document.getElementById('curve').data.map((t) => t.name)")
    assert any("V_crit" in n for n in names), names   # the 250 N curve has a critical speed ...
    note = page.locator("#curve-note").inner_text()
    assert "No critical speed" not in note, note      # ... and the note does not deny it
    assert note.startswith("For the chosen gear and load"), note

"""The dashboard in a real Chromium: sign-in, upload, live calibration job, prediction,
stability map, a scan run's channels and their spectra, roles and CSRF. Against a real uvicorn server with a
SQLite database (``tests/web/server.py``)."""

from __future__ import annotations

import re

import httpx
import pytest

from tests.web.server import FAST_VARY, UPLOAD_LABEL

pytestmark = pytest.mark.slow


def test_sign_in_with_an_uploader_key_and_upload_a_record(server, page_as):
    page = page_as("uploader")
    assert page.locator(".role").inner_text() == "uploader"
    cookie = next(c for c in page.context.cookies() if c["name"] == "shimmylab_session")
    assert cookie["httpOnly"] and cookie["sameSite"] == "Strict" and server.keys["uploader"] not in cookie["value"]
    page.click("#upload-link")
    page.set_input_files("#file", str(server.upload_file))
    page.fill("#strut_outer_length", "0.14")
    page.fill("#speed", "15")
    page.fill("input[name=label]", UPLOAD_LABEL)
    page.click("#upload-button")
    page.wait_for_url(re.compile(r".*/runs/\d+$"))
    run_id = int(page.url.rsplit("/", 1)[1])
    api = httpx.get(f"{server.base}/api/v1/runs/{run_id}").json()
    assert api["label"] == UPLOAD_LABEL and api["source_filename"] == server.upload_file.name
    assert f"{api['features']['frequency_hz']:.4g}" in page.locator("#features .fd").inner_text()
    assert api["source_sha256"] in page.content()
    page.wait_for_selector("#spectrum .main-svg")  # Plotly drew the spectrum
    # the runs table shows it with its features
    page.goto("/runs?sort=id&order=desc")
    row = page.locator(f'#runs-table tr[data-run-id="{run_id}"]')
    assert UPLOAD_LABEL in row.inner_text()
    assert f"{api['features']['frequency_hz']:.4g}" in row.locator(".fd").inner_text()
    assert f"{api['features']['amplitude']:.3g}" in row.locator(".ad").inner_text()
    # the same file again: "already uploaded", linking to the run
    page.goto("/upload")
    page.set_input_files("#file", str(server.upload_file))
    page.fill("#strut_outer_length", "0.14")
    page.fill("#speed", "15")
    page.click("#upload-button")
    page.wait_for_selector("#existing-run")
    assert "already uploaded" in page.locator("#upload-message").inner_text()
    assert page.locator("#existing-run").get_attribute("href") == f"/runs/{run_id}"
    # an invalid value: the API's error next to the field it names
    page.fill("#speed", "-3")
    page.click("#upload-button")
    slot = page.locator('[data-error-for="speed"]')
    slot.wait_for(state="visible")
    assert "speed" in slot.inner_text() or "greater than 0" in slot.inner_text()


def test_admin_recalibrates_and_the_job_succeeds_without_a_reload(page_as):
    page = page_as("admin")
    page.goto("/calibrations")
    page.evaluate("window.__same_page = true")
    page.fill("#recalibrate input[name=vary]", ", ".join(FAST_VARY))
    page.click("#recalibrate-button")
    page.wait_for_selector('[data-job-status]:text("succeeded")', timeout=60_000)
    assert page.evaluate("window.__same_page") is True  # no reload happened
    assert "calibration" in page.locator("#job-status").inner_text()


def test_calibration_residuals_show_every_feature_of_every_channel(server, page_as):
    """The residual chart draws each run's residual of every feature the fit weighed (the scan run's bending and
    torsion features too), at the API's values; results without channel rows fall back to the lateral keys."""
    cal = httpx.get(f"{server.base}/api/v1/calibrations/1").json()
    want = {(f"run {r['run']}", name): v for r in cal["residuals"] for ch in r["channels"]
            for name, v in ch["residuals"].items()}
    assert any(f.startswith("torsion.") for _, f in want) and any(f.startswith("bending.") for _, f in want)
    page = page_as("reader")
    page.goto("/calibrations/1")
    page.wait_for_selector("#residuals .main-svg")
    drawn = page.evaluate("""() => document.getElementById("residuals").data
        .flatMap((t) => t.x.map((x, i) => [x, t.meta, t.name, t.y[i]]))""")
    got = {(x, meta): y for x, meta, _, y in drawn if y is not None}
    assert got.keys() == want.keys()
    assert all(got[k] == pytest.approx(want[k], abs=1e-12) for k in want)
    assert {name for _, meta, name, _ in drawn if meta == "torsion.amplitude"} == {"A_d torsion"}
    legacy = page.evaluate("""() => { shimmy.calibration({}, [{run: 7, strut_outer_length: 0.14, speed: 10,
        frequency: 0.5, amplitude: -1.5, zeta: null}]);
        return document.getElementById("residuals").data.map((t) => [t.meta, t.y[0]]); }""")
    assert legacy == [["lateral.frequency", 0.5], ["lateral.amplitude", -1.5]]
    # two lateral spots in each of two runs: one trace per spot, the same names in both runs
    twin = page.evaluate("""() => { const ch = (f1, f2) => [
            {channel: "a", role: "lateral", residuals: {"lateral.frequency": f1}},
            {channel: "b", role: "lateral", residuals: {"lateral.frequency": f2}}];
        shimmy.calibration({}, [{run: 1, strut_outer_length: 0.14, speed: 5, channels: ch(1, 2)},
                                {run: 2, strut_outer_length: 0.14, speed: 10, channels: ch(3, 4)}]);
        return document.getElementById("residuals").data.map((t) => [t.meta, t.y]); }""")
    assert twin == [["lateral.frequency", [1, 3]], ["lateral.frequency (channel 2)", [2, 4]]]


def test_prediction_at_an_untested_strut_length_equals_the_api(server, page_as):
    page = page_as("reader")
    page.goto("/predictions")
    page.wait_for_selector("#verdict-card:not([hidden])")
    condition = {"strut_outer_length": "0.125", "speed": "12", "load": "250"}  # 0.125 m: no run was measured there
    page.fill("#p-length", condition["strut_outer_length"])
    page.fill("#p-speed", condition["speed"])
    page.fill("#p-load", condition["load"])
    with page.expect_response(lambda r: "/api/v1/predictions?" in r.url):
        page.click("#predict-button")
    page.wait_for_selector("#verdict:has-text('L1 = 0.125')")  # selectors, not eval: the app's CSP forbids it
    api = httpx.get(f"{server.base}/api/v1/predictions", params={"gear": "bench-uav", **condition, "features": "false"},
                    timeout=60).json()   # the verdict's request; the limit-cycle bench features follow in a second
    assert page.locator("#verdict").get_attribute("data-stable") == str(api["stable"]).lower()
    shown = [float(x) for x in page.locator("#critical .vcrit").evaluate_all("els => els.map(e => e.dataset.speed)")]
    assert api["critical_speeds"], "the condition was chosen to have a critical speed"
    assert shown == [c["speed"] for c in api["critical_speeds"]]
    assert f"{100 * api['probability_stable']:.1f} %" in page.locator("#p-stable").inner_text()
    page.wait_for_selector("#curve .main-svg")  # the critical speed against strut length


def test_prediction_page_draws_the_limit_cycle_branches_of_the_api(server, page_as):
    page = page_as("reader")
    page.goto("/predictions")
    page.wait_for_selector("#verdict-card:not([hidden])")
    page.fill("#p-length", "0.125")
    page.fill("#p-speed", "12")
    page.fill("#p-load", "150")      # shimmy below about 14.5 m/s: a Hopf point inside the 5-20 m/s envelope
    page.click("#predict-button")
    page.wait_for_selector("#verdict:has-text('L1 = 0.125')")
    # the diagram spans the envelope's speeds widened to the condition's critical speeds (drawn once this
    # condition's diagram is there: the page's first, default condition may have drawn another)
    page.wait_for_selector("#cycles[data-load='150']", state="attached", timeout=60_000)
    lo, hi = (float(v) for v in page.locator("#cycles").get_attribute("data-range").split(":"))
    assert lo <= 5.0 and hi >= 20.0           # the envelope at least, the 14.4 m/s Hopf point inside
    api = httpx.get(f"{server.base}/api/v1/limit-cycles", params={
        "gear": "bench-uav", "strut_outer_length": 0.125, "load": 150, "speed_min": lo, "speed_max": hi, "points": 60,
        "extrapolate": "true"}, timeout=60).json()
    assert api["branches"], api
    page.wait_for_selector(f"#cycles[data-branches='{len(api['branches'])}']", state="attached", timeout=60_000)
    assert page.locator("#cycles .scatterlayer .trace").count() >= len(api["branches"])
    assert "Limit-cycle branches" in page.locator("#cycles-note").inner_text()


def test_prediction_form_answers_first_then_fills_the_bench_features(server, page_as):
    """The verdict comes from a request without bench features; the predicted f_d and A_d follow in a second
    one and equal the API's."""
    page = page_as("reader")
    page.goto("/predictions")
    page.wait_for_selector("#verdict-card:not([hidden])")
    condition = {"strut_outer_length": "0.155", "speed": "9", "load": "70"}  # stable: linear spectra
    page.fill("#p-length", condition["strut_outer_length"])
    page.fill("#p-speed", condition["speed"])
    page.fill("#p-load", condition["load"])
    urls = []
    page.on("request", lambda r: urls.append(r.url) if "/api/v1/predictions?" in r.url else None)
    page.click("#predict-button")
    page.wait_for_selector("#verdict:has-text('L1 = 0.155')")
    page.wait_for_selector("#p-fd[data-ready='true']", timeout=60_000)
    api = httpx.get(f"{server.base}/api/v1/predictions", params={"gear": "bench-uav", **condition}, timeout=60).json()
    assert float(page.locator("#p-fd").get_attribute("data-value")) == api["predicted"]["frequency_hz"]
    assert float(page.locator("#p-ad").get_attribute("data-value")) == api["predicted"]["amplitude"]
    assert "features=false" in urls[0] and "features=true" in urls[1]


def test_map_draws_a_hopf_curve(page_as):
    page = page_as("reader")
    page.goto("/map")
    page.wait_for_selector("#map .main-svg")
    page.fill("#m-load", "250")  # a heavy gear: shimmy at low speed, stable again above about 27 m/s
    page.fill("#m-xlo", "5")
    page.fill("#m-xhi", "48")  # past the bench gear's 5-20 m/s envelope: extrapolated on purpose
    page.check("#m-extrapolate")
    page.click("#map-button")
    page.wait_for_selector("#map[data-hopf-curves]:not([data-hopf-curves='0'])", state="attached", timeout=60_000)
    assert page.locator("#map .scatterlayer .trace").count() >= 1


def _shown(text: str) -> str:
    return " ".join(text.split())


def _peak(page, plot: str) -> dict:
    """The drawn PSD trace and peak marker of a Plotly plot (their data, and the marker's SVG points)."""
    data = page.evaluate("""(id) => { const gd = document.getElementById(id), psd = gd.data[0];
        const peak = gd.data.find((t) => t.meta === "peak");
        return {x: psd.x, y: psd.y, peak: peak ? peak.x[0] : null}; }""", plot)
    data["points"] = page.locator(f"#{plot} .scatterlayer .trace path.point").count()
    return data


def test_scan_run_lists_its_channels_and_draws_each_spectrum_with_its_peaks(server, page_as):
    run_id = server.scan_run_id
    key = {"X-API-Key": server.keys["reader"]}
    api = httpx.get(f"{server.base}/api/v1/runs/{run_id}", headers=key).json()
    assert [c["role"] for c in api["channels"]] == ["lateral", "torsion"]
    page = page_as("reader")
    page.goto(f"/runs/{run_id}")
    assert page.locator("#channels-table tbody tr").count() == len(api["channels"]) == 2
    for ch in api["channels"]:
        row = page.locator(f'#channels-table tr[data-channel="{ch["number"]}"]')
        assert row.locator(".ch-role").inner_text() == ch["role"]
        assert f"{ch['position']:.4g}" in row.locator(".position").inner_text()
        main = ch["features"]["main"]
        assert _shown(row.locator(".fd").inner_text()) == f"{main['frequency_hz']:.4g} ± {main['frequency_std']:.2g}"
        assert _shown(row.locator(".ad").inner_text()) == f"{main['amplitude']:.3g} ± {main['amplitude_std']:.2g}"
        assert _shown(row.locator(".zd").inner_text()) == f"{main['zeta']:.3g} ± {main['zeta_std']:.2g}"
        bend = ch["features"]["bending"]
        if ch["role"] == "lateral":
            assert bend["available"]
            fb, ab, zb = (_shown(row.locator(c).inner_text()) for c in (".fb", ".ab", ".zb"))
            assert fb == f"{bend['frequency_hz']:.4g} ± {bend['frequency_std']:.2g}"
            assert ab == f"{bend['amplitude']:.3g} ± {bend['amplitude_std']:.2g}"
            assert zb == f"{bend['zeta']:.3g} ± {bend['zeta_std']:.2g}"
        else:
            assert bend is None and row.locator(".fb").count() == 0
    # every channel's spectrum: the primary (lateral) drawn first, then each chosen by its row's button
    lateral, torsion = api["channels"]
    for ch, click in ((lateral, False), (torsion, True), (lateral, True)):
        n = ch["number"]
        if click:
            page.click(f'#channels-table tr[data-channel="{n}"] button.pick')
        page.wait_for_selector(f'#spectra[data-drawn="{n}"]', state="attached")
        spec = httpx.get(f"{server.base}/api/v1/runs/{run_id}/channels/{n}/spectrum", headers=key).json()
        pick = page.locator(f'#channels-table tr[data-channel="{n}"] button.pick')
        assert pick.get_attribute("aria-pressed") == "true"
        assert f"channel {n}: {ch['role']}" in page.locator("#spectrum-title").inner_text()
        main = _peak(page, "spectrum")
        assert (main["x"], main["y"]) == (spec["psd"]["frequency"], spec["psd"]["psd"])  # this channel's PSD
        assert main["peak"] == ch["features"]["main"]["frequency_hz"] and main["points"] == 1  # f_d marked
        if ch["role"] == "lateral":
            page.wait_for_selector("#spectrum-bending .main-svg")
            bend = _peak(page, "spectrum-bending")
            assert (bend["x"], bend["y"]) == (spec["bending_psd"]["frequency"], spec["bending_psd"]["psd"])
            assert bend["peak"] == ch["features"]["bending"]["frequency_hz"] and bend["points"] == 1  # f_b marked
        else:
            assert spec["bending_psd"] is None and page.locator("#spectrum-bending").is_hidden()


def test_reader_sees_no_upload_control_and_csrf_is_enforced(server, page_as):
    page = page_as("reader")
    assert page.locator("#upload-link").count() == 0
    assert page.locator('header nav a[href="/upload"]').count() == 0
    assert page.goto("/upload").status == 403  # the server refuses anyway
    page.goto("/calibrations")
    assert page.locator("#recalibrate").count() == 0
    # a POST with the session cookie but without the CSRF token: 403 (form route and API)
    for url in ("/logout", "/api/v1/calibrations"):
        r = page.request.post(server.base + url, form={"x": "1"} if url == "/logout" else None,
                              data=None if url == "/logout" else {"gear": "bench-uav"})
        assert r.status == 403, (url, r.status, r.text())
    up = page_as("uploader")
    r = up.request.post(server.base + "/api/v1/runs", multipart={"gear": "bench-uav", "speed": "5"})
    assert r.status == 403 and r.json()["error"]["code"] == "csrf_failed"
    # with the token the same session may write
    token = up.locator('meta[name="csrf-token"]').get_attribute("content")
    r = up.request.post(server.base + "/logout", form={"csrf_token": token}, max_redirects=0)
    assert r.status == 303


def test_admin_edits_a_schedule_and_sees_the_next_run_times(page_as):
    page = page_as("admin")
    page.goto("/jobs")
    page.fill('#schedule-paper-nlg input[name="cron"]', "30 2 * * *")
    page.click("#schedule-paper-nlg button")
    page.wait_for_selector("text=Schedule of paper-nlg saved")
    row = page.locator("#schedules tr", has=page.locator("#schedule-paper-nlg"))
    times = row.locator(".next-runs").inner_text().split("\n")
    assert len([t for t in times if t.strip()]) == 3 and all("02:30:00 UTC" in t for t in times if t.strip())
    page.fill('#schedule-paper-nlg input[name="cron"]', "61 * * * *")
    page.click("#schedule-paper-nlg button")
    assert "cron" in page.locator('[data-error-for="cron"]').inner_text()


def test_uploader_registers_a_gear_file_and_sees_its_validation_error(page_as, tmp_path):
    from calibration.gear import GEAR_DIR

    text = (GEAR_DIR / "bench-uav.toml").read_text()
    bad = tmp_path / "bad-gear.toml"
    bad.write_text(text.replace('name = "bench-uav"', 'name = "bench-bad"').replace("k_v = 5.0e4", "k_v = -5.0e4"))
    good = tmp_path / "bench-stiff.toml"
    good.write_text(text.replace('name = "bench-uav"', 'name = "bench-stiff"').replace("k_v = 5.0e4", "k_v = 6.0e4"))
    page = page_as("uploader")
    page.goto("/gears")
    page.set_input_files("#gear-file", str(bad))
    page.click("#gear-form button[type=submit]")
    error = page.locator('#gear-form [data-error-for="file"]')
    error.wait_for(state="visible")
    assert "k_v" in error.inner_text()
    page.set_input_files("#gear-file", str(good))
    page.click("#gear-form button[type=submit]")
    page.wait_for_selector("#gear-message a")
    assert "Registered" in page.locator("#gear-message").inner_text()
    page.click("#gear-message a")
    page.wait_for_url("**/gears/bench-stiff**")
    assert "Nominal modes" in page.content() and "torsional" in page.locator("main").inner_text()


def test_the_lines_taken_out_are_marked_on_the_channel_spectrum(server, page_as, tmp_path):
    """A scan point's record with a rim order and the mains line: the run page's spectrum marks exactly the
    lines the API says were taken out, at their frequencies, with their sources in the hover text."""
    import json

    import numpy as np

    from service.bench_data import ScanPoint, tacho_signal, write_psv_scan
    from tests.service.records import velocity

    fs, n = 1000.0, 35_000
    t = np.arange(n) / fs
    rev = 10.0 / (2 * np.pi * 0.3)
    x = velocity(7, fs, 35.0) + 5e-5 * np.cos(2 * np.pi * 3 * rev * t) + 3e-5 * np.cos(2 * np.pi * 50.0 * t)
    path = tmp_path / "lines.uff"
    write_psv_scan(path, [ScanPoint(4, x, tacho_signal(n, fs, rev))], fs, trace_lines=False)
    with open(path, "rb") as fh:
        r = httpx.post(f"{server.base}/api/v1/runs", files={"file": (path.name, fh)}, timeout=120,
                       headers={"X-API-Key": server.keys["uploader"]},
                       data={"gear": "bench-uav", "strut_outer_length": "0.14", "speed": "10", "rim_radius": "0.3",
                             "channels": json.dumps([{"point": 4, "role": "lateral", "position": 0.08}])})
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    lines = r.json()["channels"][0]["features"]["conditioning"]["lines"]
    assert {ln["source"] for ln in lines} >= {"rim k=3", "mains k=1"}
    page = page_as("reader")
    page.goto(f"/runs/{run_id}")
    page.wait_for_selector('#spectra[data-drawn="1"]', state="attached")
    drawn = page.evaluate("""() => { const t = document.getElementById("spectrum").data.find((d) => d.meta === "lines");
        return t ? {x: t.x, text: t.text} : null; }""")
    spec = httpx.get(f"{server.base}/api/v1/runs/{run_id}/channels/1/spectrum",
                     headers={"X-API-Key": server.keys["reader"]}).json()["psd"]["frequency"]
    shown = [ln for ln in lines if spec[0] <= ln["frequency_hz"] <= spec[-1]]  # the main band's PSD, 0.1-60 Hz
    assert len(shown) >= 2
    assert drawn is not None and drawn["x"] == [ln["frequency_hz"] for ln in shown]
    assert [s.split(":")[0] for s in drawn["text"]] == [ln["source"] for ln in shown]
    taken = page.locator("#features .conditioning").inner_text()
    assert all(f"{ln['source']} at" in taken for ln in lines) and "drop-outs" in taken
    page.screenshot(path=str(tmp_path / "lines.png"), full_page=True)

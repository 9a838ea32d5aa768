"""Screenshots of every dashboard page at 1280x800 and at phone width (390x844) into docs/img/dashboard-*.png.

Uses the browser tests' server set-up (tests/web/server.py: SQLite, bundled runs, one calibration) and Debian's
Chromium through Playwright. Run from the repository root:

    PYTHONPATH=$PWD python docs/img/make_screenshots.py
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

from playwright.sync_api import Page, sync_playwright

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from tests.web.conftest import CHROMIUM, CHROMIUM_ARGS  # noqa: E402
from tests.web.server import start_server  # noqa: E402

OUT = Path(__file__).resolve().parent
SIZES = {"desktop": (1280, 800), "phone": (390, 844)}


def _predict(page: Page) -> None:
    page.wait_for_selector("#verdict-card:not([hidden])")
    page.fill("#p-length", "0.125")
    page.fill("#p-speed", "12")
    page.fill("#p-load", "250")
    page.click("#predict-button")
    page.wait_for_selector("#verdict:has-text('0.125')")
    page.wait_for_selector("#curve[data-points]", state="attached", timeout=60_000)
    page.wait_for_timeout(500)


def _map(page: Page) -> None:
    page.wait_for_selector("#map .main-svg")
    page.fill("#m-load", "250")
    page.fill("#m-xhi", "48")
    page.check("#m-extrapolate")
    page.click("#map-button")
    page.wait_for_selector("#map[data-hopf-curves]:not([data-hopf-curves='0'])", state="attached", timeout=60_000)
    page.wait_for_timeout(500)


def _schedule(page: Page) -> None:
    page.fill('#schedule-bench-uav input[name="cron"]', "0 3 * * 1-5")
    page.click("#schedule-bench-uav button")
    page.wait_for_selector(".next-runs")


def _plots(selector: str):
    def wait(page: Page) -> None:
        page.wait_for_selector(selector)
        page.wait_for_timeout(300)
    return wait


PAGES = [
    ("login", "/login", None, False),
    ("runs", "/runs", None, True),
    ("run", "/runs/1", _plots("#spectrum .main-svg"), True),
    ("upload", "/upload", None, True),
    ("calibrations", "/calibrations", None, True),
    ("calibration", "/calibrations/1", _plots("#residuals .main-svg"), True),
    ("predictions", "/predictions", _predict, True),
    ("map", "/map", _map, True),
    ("jobs", "/jobs", _schedule, True),
    ("gears", "/gears", None, True),
    ("gear", "/gears/bench-uav", None, True),
]


def main() -> None:
    with tempfile.TemporaryDirectory() as tmp:
        server = start_server(Path(tmp))
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
                for size, (w, h) in SIZES.items():
                    ctx = browser.new_context(viewport={"width": w, "height": h}, base_url=server.base,
                                              device_scale_factor=1)
                    page = ctx.new_page()
                    page.set_default_timeout(30_000)
                    for name, url, ready, signed_in in PAGES:
                        if signed_in and not any(c["name"] == "shimmylab_session" for c in ctx.cookies()):
                            page.goto("/login")
                            page.fill("#api_key", server.keys["admin"])
                            page.click("button[type=submit]")
                            page.wait_for_url("**/runs**")
                        page.goto(url)
                        if ready:
                            ready(page)
                        path = OUT / f"dashboard-{name}-{size}.png"
                        page.screenshot(path=str(path), full_page=size == "phone" or name in ("calibration",
                                                                                                "predictions"))
                        print(path.relative_to(ROOT))
                    ctx.close()
                browser.close()
        finally:
            server.stop()


if __name__ == "__main__":
    main()

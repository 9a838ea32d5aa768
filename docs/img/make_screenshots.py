"""Screenshots of every dashboard page at 1280x800 and at phone width (390x844) into docs/img/dashboard-*.png.

Uses the browser tests' server set-up (tests/web/server.py: SQLite, bundled runs and one scan run, one
calibration) and Debian's Chromium through Playwright. The run page is the scan run's (two channels). Run from
the repository root:

    PYTHONPATH=$PWD python docs/img/make_screenshots.py          # every page
    PYTHONPATH=$PWD python docs/img/make_screenshots.py run map  # only these pages
"""

from __future__ import annotations

import argparse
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
    page.wait_for_selector("#p-fd[data-ready='true']", timeout=180_000)  # the bench features (limit cycles)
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
    ("run", "/runs/{scan_run_id}", _plots("#spectra[data-drawn] #spectrum .main-svg"), True),
    ("upload", "/upload", None, True),
    ("calibrations", "/calibrations", None, True),
    ("calibration", "/calibrations/1", _plots("#residuals .main-svg"), True),
    ("predictions", "/predictions", _predict, True),
    ("map", "/map", _map, True),
    ("jobs", "/jobs", _schedule, True),
    ("gears", "/gears", None, True),
    ("gear", "/gears/bench-uav", None, True),
]


#: Pages taken as full-page screenshots at desktop size too (at phone width every page is).
FULL_PAGE = ("run", "calibration", "predictions")


def main(argv: list[str] | None = None) -> None:
    names = [name for name, *_ in PAGES]
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("pages", nargs="*", metavar="PAGE", help=f"pages to take: {', '.join(names)} (default: all)")
    args = parser.parse_args(argv)
    unknown = [p for p in args.pages if p not in names]
    if unknown:
        parser.error(f"unknown page(s) {', '.join(unknown)}; expected some of {', '.join(names)}")
    chosen = [p for p in PAGES if not args.pages or p[0] in args.pages]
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
                    for name, url, ready, signed_in in chosen:
                        if signed_in and not any(c["name"] == "shimmylab_session" for c in ctx.cookies()):
                            page.goto("/login")
                            page.fill("#api_key", server.keys["admin"])
                            page.click("button[type=submit]")
                            page.wait_for_url("**/runs**")
                        page.goto(url.format(scan_run_id=server.scan_run_id))
                        if ready:
                            ready(page)
                        path = OUT / f"dashboard-{name}-{size}.png"
                        page.screenshot(path=str(path), full_page=size == "phone" or name in FULL_PAGE)
                        print(path.relative_to(ROOT))
                    ctx.close()
                browser.close()
        finally:
            server.stop()


if __name__ == "__main__":
    main()

"""Fixtures of the browser tests: one real dashboard server for the session, and Chromium driven by Playwright.

Chromium is Debian's ``/usr/bin/chromium`` (no browser download). Without it the tests skip with a plain
message, except when ``CI=true``: then they fail, so CI cannot pass without running them.

The tests that use the server or the browser form one pytest-xdist group (``--dist loadgroup``): one worker
runs them all, so the server (database, calibration, uvicorn) and Chromium start once, not once per worker.
"""

from __future__ import annotations

import os
from pathlib import Path

import pytest

CHROMIUM = Path("/usr/bin/chromium")
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run"]


BROWSER_FIXTURES = {"server", "browser", "page_as"}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    here = Path(__file__).parent
    for item in items:
        if here in item.path.parents and BROWSER_FIXTURES & set(getattr(item, "fixturenames", ())):
            item.add_marker(pytest.mark.xdist_group("browser"))


def _require_browser() -> None:
    missing = None
    if not CHROMIUM.exists():
        missing = f"{CHROMIUM} is missing (apt-get install chromium)"
    else:
        try:
            import playwright.sync_api  # noqa: F401
        except ImportError:
            missing = "playwright is not installed (pip install playwright; no browser download needed)"
    if missing:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"browser tests cannot run on CI: {missing}")
        pytest.skip(f"browser tests skipped: {missing}")


@pytest.fixture(scope="session")
def server(tmp_path_factory):
    _require_browser()
    from tests.web.server import start_server

    srv = start_server(tmp_path_factory.mktemp("dashboard"))
    yield srv
    srv.stop()


@pytest.fixture(scope="session")
def browser():
    _require_browser()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = pw.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS, headless=True)
        yield b
        # The computation workers forked from this process since (service.compute_limit, by in-process apps of
        # other tests) hold copies of the Playwright driver's pipes: stopped first, or the driver never sees
        # the end of its input and the exit below waits for it forever.
        from service.compute_limit import shutdown_pool

        shutdown_pool()
        b.close()


@pytest.fixture
def page_as(server, browser):
    """``page_as(role)``: a new browser context signed in through the sign-in form with that role's key."""
    contexts = []

    def make(role: str):
        ctx = browser.new_context(viewport={"width": 1280, "height": 800}, base_url=server.base)
        contexts.append(ctx)
        page = ctx.new_page()
        page.set_default_timeout(60_000)  # ingest and fits on a slow, shared machine
        page.goto("/login")
        page.fill("#api_key", server.keys[role])
        page.click("button[type=submit]")
        page.wait_for_url("**/runs**")
        return page

    yield make
    for ctx in contexts:
        ctx.close()

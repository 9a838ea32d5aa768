"""Forwarded headers: the rate limits key on the real client. ``X-Forwarded-For`` is believed only from the proxies
of the setting ``forwarded_allow_ips`` (default none), both by a real uvicorn started with ``shimmylab serve``'s
options and by the ``serve`` command itself."""

from __future__ import annotations

import threading
import time

import httpx
import pytest
import uvicorn
from typer.testing import CliRunner

from service.app import create_app
from service.cli.serve import proxy_options
from service.settings import Settings
from tests.service.api_support import free_port


class _Server:
    def __init__(self, settings: Settings, engine) -> None:
        self.port = free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        config = uvicorn.Config(create_app(settings, engine=engine), host="127.0.0.1", port=self.port,
                                log_level="warning", **proxy_options(settings.forwarded_allow_ips))
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(target=self.server.run, daemon=True)

    def __enter__(self) -> _Server:
        self.thread.start()
        deadline = time.monotonic() + 20
        while not self.server.started:
            assert self.thread.is_alive() and time.monotonic() < deadline, "uvicorn did not start"
            time.sleep(0.02)
        return self

    def __exit__(self, *exc: object) -> None:
        self.server.should_exit = True
        self.thread.join(20)


def _statuses(url: str, spoofed: list[str]) -> list[int]:
    return [httpx.get(f"{url}/api/v1/gears", headers={"X-Forwarded-For": ip}, timeout=10).status_code
            for ip in spoofed]


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_forged_forwarded_for_from_an_untrusted_peer_shares_the_peers_bucket(engine, db_url):
    settings = Settings(database_url=db_url, rate_limit_per_minute=2, api_key_cache_s=0)
    assert settings.forwarded_allow_ips == ""
    with _Server(settings, engine) as server:
        statuses = _statuses(server.url, ["203.0.113.1", "203.0.113.2", "203.0.113.3", "203.0.113.4"])
    assert statuses[:2] == [200, 200] and statuses[2:] == [429, 429], statuses


@pytest.mark.parametrize("backend", ["sqlite"], indirect=True)
def test_a_configured_proxy_is_believed(engine, db_url):
    settings = Settings(database_url=db_url, rate_limit_per_minute=2, api_key_cache_s=0,
                        forwarded_allow_ips="127.0.0.0/8")
    with _Server(settings, engine) as server:
        distinct = _statuses(server.url, [f"203.0.113.{i}" for i in range(1, 5)])
        same = _statuses(server.url, ["198.51.100.7"] * 3)
    assert distinct == [200] * 4 and same == [200, 200, 429], (distinct, same)


def test_proxy_setting_is_checked():
    assert Settings(forwarded_allow_ips=" 10.0.0.5, 10.1.0.0/16 ,*").forwarded_allow_ips == "10.0.0.5,10.1.0.0/16,*"
    with pytest.raises(ValueError, match="forwarded_allow_ips"):
        Settings(forwarded_allow_ips="proxy.lab")


@pytest.mark.parametrize("value, expected", [("", {"proxy_headers": False, "forwarded_allow_ips": None}),
                                             ("10.0.0.5", {"proxy_headers": True, "forwarded_allow_ips": "10.0.0.5"})])
def test_serve_passes_the_proxy_setting_to_uvicorn(tmp_path, monkeypatch, value, expected):
    from service.cli.app import app

    seen: dict = {}
    monkeypatch.setattr(uvicorn, "run", lambda *a, **kw: seen.update(kw))
    monkeypatch.setenv("SHIMMYLAB_FORWARDED_ALLOW_IPS", value)
    from service.settings import get_settings

    get_settings.cache_clear()
    try:
        result = CliRunner().invoke(app, ["serve", "--no-bootstrap", "--no-warm-up", "--url",
                                          f"sqlite:///{tmp_path / 'serve.db'}"])
    finally:
        get_settings.cache_clear()
    assert result.exit_code == 0, result.output
    assert {k: seen[k] for k in expected} == expected

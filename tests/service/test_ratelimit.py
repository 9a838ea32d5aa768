"""The expensive reads (predictions, stability maps, plot PNGs) are rate-limited per client by default, a key of
role uploader or above lifts the limit, and a real server under 30 s of such requests still answers /health
within 100 ms."""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import time

import httpx
import pytest
from fastapi.testclient import TestClient

from service import migrate
from service.auth import create_key
from service.db import make_engine
from service.ratelimit import is_expensive
from service.settings import Settings
from tests.service.api_support import auth
from tests.service.jobs_support import Proc, free_port, wait_http

PREDICTION = "/api/v1/predictions"
MAP = "/api/v1/stability-map"


def test_which_requests_are_expensive():
    assert Settings().expensive_rate_limit_per_minute > 0  # on by default
    for method, path, query, accept in (("GET", PREDICTION, "gear=x", ""), ("POST", PREDICTION, "", ""),
                                        ("GET", MAP, "", ""), ("GET", "/api/v1/calibrations/3/plot.png", "", ""),
                                        ("GET", "/api/v1/runs/3/spectrum", "format=png", ""),
                                        ("GET", "/api/v1/runs/3/spectrum", "", "image/png"),
                                        ("GET", "/api/v1/runs", "format=csv", ""),          # every run, not a page
                                        ("GET", "/api/v1/runs/", "per=channel&format=%70arquet", "")):
        assert is_expensive(method, path, query, accept), (method, path, query, accept)
    for method, path, query, accept in (("GET", "/api/v1/runs", "", ""), ("GET", "/api/v1/runs", "format=json", ""),
                                        ("GET", "/api/v1/runs/3/spectrum", "", ""),
                                        ("GET", "/api/v1/runs/3/spectrum", "format=json", "image/png"),
                                        ("OPTIONS", PREDICTION, "", ""), ("GET", "/health", "", "")):
        assert not is_expensive(method, path, query, accept), (method, path, query, accept)


@pytest.mark.parametrize("backend", ["sqlite"])  # the limiter lives in the process, not the database
def test_by_default_any_key_lifts_the_limit_and_anonymous_clients_are_limited(make_app, keys):
    with TestClient(make_app(expensive_rate_limit_per_minute=6, expensive_rate_limit_burst=2)) as client:
        query = {"gear": "bench-uav"}
        codes = {client.get(PREDICTION, params=query, headers=auth(keys["reader"])).status_code for _ in range(6)}
        assert codes == {422}
        assert [client.get(PREDICTION, params=query).status_code for _ in range(3)][-1] == 429


@pytest.mark.parametrize("backend", ["sqlite"])
def test_expensive_reads_are_limited_per_client_and_a_key_lifts_it(make_app, keys):
    app = make_app(expensive_rate_limit_per_minute=6, expensive_rate_limit_burst=2, rate_limit_exempt_role="uploader")
    query = {"gear": "bench-uav"}  # refused fast (422: no condition), but it counts as an expensive request
    with TestClient(app) as client:
        assert [client.get(PREDICTION, params=query).status_code for _ in range(2)] == [422, 422]
        r = client.get(PREDICTION, params=query)
        assert r.status_code == 429 and int(r.headers["retry-after"]) >= 1
        err = r.json()["error"]
        assert err["code"] == "rate_limited" and "uploader" in err["message"]
        assert client.post(PREDICTION, json={}).status_code == 429  # same client, same bucket
        assert client.get("/api/v1/runs").status_code == 200        # cheap reads are not limited
        assert client.get("/api/v1/runs", params={"format": "csv"}).status_code == 429   # the whole table is not
        reader = auth(keys["reader"])  # a reader key is a client of its own, still limited
        assert [client.get(MAP, params=query, headers=reader).status_code for _ in range(3)][-1] == 429
        for role in ("uploader", "admin"):  # these keys lift the limit
            codes = {client.get(PREDICTION, params=query, headers=auth(keys[role])).status_code for _ in range(6)}
            assert codes == {422}, (role, codes)
        bad = {"X-API-Key": "shm_" + "0" * 40}  # an unknown key lifts nothing
        assert client.get(PREDICTION, params=query, headers=bad).status_code in (401, 429)
    with TestClient(make_app(expensive_rate_limit_per_minute=6, expensive_rate_limit_burst=2,
                             rate_limit_exempt_role="none")) as client:
        codes = [client.get(PREDICTION, params=query, headers=auth(keys["admin"])).status_code for _ in range(3)]
        assert codes[-1] == 429


#: The load: ``threads`` clients in a separate process (so that the probe below does not compete with them for
#: the GIL), each sending stability-map requests back to back on loopback, for a bounded ``seconds`` or until a
#: line (or the end) on its standard input.
HAMMER = """
import sys, threading, time, json
import httpx
base, seconds, threads = sys.argv[1], float(sys.argv[2]), int(sys.argv[3])
counts, lock, stop = {}, threading.Lock(), threading.Event()
threading.Thread(target=lambda: (sys.stdin.readline(), stop.set()), daemon=True).start()
def run():
    end = time.monotonic() + seconds
    with httpx.Client(base_url=base, timeout=60) as c:
        while time.monotonic() < end and not stop.is_set():
            try:
                code = c.get("/api/v1/stability-map", params={"gear": "bench-uav", "calibration": "nominal",
                                                            "nx": 41, "ny": 41}).status_code
            except httpx.HTTPError:
                code = -1
            with lock:
                counts[code] = counts.get(code, 0) + 1
ts = [threading.Thread(target=run) for _ in range(threads)]
[t.start() for t in ts]
[t.join() for t in ts]
print(json.dumps(counts))
"""


def _health_ms(client: httpx.Client) -> float:
    t0 = time.perf_counter()
    r = client.get("/health")
    elapsed = 1e3 * (time.perf_counter() - t0)
    assert r.status_code == 200, r.text
    return elapsed


@pytest.mark.slow
def test_health_answers_within_100_ms_after_30_s_of_expensive_requests(tmp_path):
    """Under 30 s of anonymous expensive requests (the limit on), ``/health`` is not queued behind them: its median
    answer stays under 100 ms, or on a machine already loaded by other work under 100 ms plus 4 times its median
    before the load (a request queued behind a compute takes seconds, far beyond either)."""
    url = f"sqlite:///{tmp_path / 'serve.db'}"
    migrate.upgrade(url)
    port = free_port()
    base = f"http://127.0.0.1:{port}"
    # default settings (the limit is on); no warm-up, whose start-up compile is not the load this test measures
    server = Proc(["serve", "--no-bootstrap", "--no-warm-up", "--host", "127.0.0.1", "--port", str(port),
                   "--log-level", "warning"], {"SHIMMYLAB_DATABASE_URL": url}, tmp_path, "serve")
    try:
        wait_http(f"{base}/health", server, timeout=120)
        with httpx.Client(base_url=base, timeout=5) as client:
            quiet = [_health_ms(client) for _ in range(5)]   # before the load
        load = subprocess.Popen([sys.executable, "-c", HAMMER, base, "36", "4"], stdin=subprocess.PIPE,
                                stdout=subprocess.PIPE, text=True)
        with httpx.Client(base_url=base, timeout=5) as client:
            t0 = time.monotonic()
            during = []
            while time.monotonic() - t0 < 30:
                time.sleep(1.0)
                during.append(_health_ms(client))
            after = [_health_ms(client) for _ in range(5)]  # after 30 s, the load still on
        out, _ = load.communicate("stop\n", timeout=120)  # then the load stops (at the latest after 36 s)
        counts = {int(k): v for k, v in json.loads(out).items()}
        key = create_key(make_engine(url), role="uploader", name="t").key
        lifted = httpx.get(f"{base}{MAP}", params={"gear": "bench-uav", "nx": 0}, headers=auth(key), timeout=30)
    finally:
        server.stop()
    print(f"expensive requests by status: {counts}; /health during load: median {statistics.median(during):.1f} ms, "
          f"max {max(during):.1f} ms; after 30 s: {[round(x, 1) for x in after]} ms; before: "
          f"{[round(x, 1) for x in quiet]} ms")
    assert counts.get(429, 0) > 0 and counts.get(500, 0) == 0 and counts.get(-1, 0) == 0, counts
    assert statistics.median(after) < 100.0 + 4 * statistics.median(quiet), (after, quiet)
    assert lifted.status_code == 422  # an uploader key is not limited (422: nx out of range, not 429)


def test_a_channel_spectrum_png_and_a_percent_encoded_format_count_as_expensive():
    """A channel's spectrum as PNG costs as much as the run's, and `format=%70ng` is `format=png` to the route:
    neither may pass the anonymous limit."""
    channel, run = "/api/v1/runs/3/channels/2/spectrum", "/api/v1/runs/3/spectrum"
    for path, query in ((channel, "format=png"), (run, "format=%70ng"), (channel, "format=%50NG"),
                        (run, "x=1&format=png")):
        assert is_expensive("GET", path, query, ""), (path, query)
    assert not is_expensive("GET", "/api/v1/runs/3/channels/2/spectrum", "format=json", "image/png")

"""Benchmark: the prediction endpoint under a bounded loopback load, against a trivial endpoint of the same app
(goal: >= 1000 req/s with p99 <= 20 ms on a cached calibration).

    .venv/bin/python benchmarks/bench_api_predictions.py [--duration 20] [--connections 16] [--client auto|wrk|httpx]

Prepares a calibrated SQLite database in a temporary directory (the bundled 12 bench runs ingested and
calibrated by :func:`service.bootstrap.bootstrap_data`, as ``shimmylab serve`` does on a first start), starts
the real server -- ``shimmylab serve --no-bootstrap`` (uvicorn, one worker process, access log off) -- on a
free 127.0.0.1 port, makes the prediction once (the uncached computation, timed), then loads, in the same
run, one after the other:

- ``GET /api/v1/predictions?gear=bench-uav&strut_outer_length=0.125&speed=12`` (calibration ``latest``; cached
  calibration and condition: the route's fast path);
- ``GET /api/v1/ping`` (same app, same middleware and auth dependency chain minus the prediction: the
  baseline),

each for ``--duration`` seconds with ``--connections`` keep-alive connections, with ``wrk`` (one thread) when it
is installed, else an asyncio httpx client. Prints requests/s and p50/p99 latency of both and their ratio.
All traffic goes to 127.0.0.1; the load is bounded in time (and the httpx client also in requests).
"""

from __future__ import annotations

import argparse
import asyncio
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.bootstrap import bootstrap_data, migrate_database  # noqa: E402
from service.db import make_engine  # noqa: E402
from service.settings import Settings  # noqa: E402

PREDICTION = "/api/v1/predictions?gear=bench-uav&strut_outer_length=0.125&speed=12"
PING = "/api/v1/ping"
MAX_REQUESTS = 400_000  # per phase, httpx client


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def prepare(directory: Path) -> str:
    url = f"sqlite:///{directory / 'bench.db'}"
    engine = make_engine(url, settings=Settings(database_url=url))
    try:
        migrate_database(engine)
        t0 = time.perf_counter()
        with open(os.devnull, "w") as quiet:
            report = bootstrap_data(engine, Settings(database_url=url), out=quiet)
        print(f"prepared {url}: {report.runs} runs, calibration {report.calibration_id} ({report.status}) "
              f"in {time.perf_counter() - t0:.1f} s")
    finally:
        engine.dispose()
    return url


def start_server(url: str, port: int, directory: Path) -> subprocess.Popen:
    exe = Path(sys.executable).with_name("shimmylab")
    log = (directory / "server.log").open("wb")
    proc = subprocess.Popen([str(exe), "serve", "--no-bootstrap", "--host", "127.0.0.1", "--port", str(port),
                             "--log-level", "warning"], cwd=directory, stdout=log, stderr=subprocess.STDOUT,
                            env={**os.environ, "SHIMMYLAB_DATABASE_URL": url, "SHIMMYLAB_RATE_LIMIT_PER_MINUTE": "0",
                                 "SHIMMYLAB_EXPENSIVE_RATE_LIMIT_PER_MINUTE": "0"})
    end = time.monotonic() + 90
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {(directory / 'server.log').read_text()}")
        try:
            if httpx.get(f"http://127.0.0.1:{port}/health", timeout=2).status_code == 200:
                return proc
        except httpx.HTTPError:
            pass
        time.sleep(0.2)
    proc.kill()
    raise SystemExit("server did not become healthy")


def _ms(text: str) -> float:
    value, unit = re.fullmatch(r"([\d.]+)(us|ms|s)", text).groups()
    return float(value) * {"us": 1e-3, "ms": 1.0, "s": 1e3}[unit]


def load_wrk(url: str, duration: float, connections: int) -> dict:
    out = subprocess.run(["wrk", "-t1", f"-c{connections}", f"-d{int(duration)}s", "--latency", url],
                         capture_output=True, text=True, check=True, timeout=duration + 60).stdout
    pct = dict(re.findall(r"^\s+(50|99)%\s+(\S+)$", out, re.M))
    rps = float(re.search(r"Requests/sec:\s+([\d.]+)", out).group(1))
    n = int(re.search(r"(\d+) requests in", out).group(1))
    errors = re.search(r"Non-2xx or 3xx responses: (\d+)", out)
    socket_errors = re.search(r"Socket errors: (.*)", out)
    return {"rps": rps, "p50": _ms(pct["50"]), "p99": _ms(pct["99"]), "n": n,
            "errors": int(errors.group(1)) if errors else 0, "socket_errors": socket_errors.group(1) if socket_errors
            else None}


async def _load_httpx(url: str, duration: float, connections: int) -> dict:
    lat: list[float] = []
    errors = 0
    limits = httpx.Limits(max_connections=connections, max_keepalive_connections=connections)
    async with httpx.AsyncClient(limits=limits, timeout=10) as client:
        end = time.perf_counter() + duration

        async def one() -> None:
            nonlocal errors
            while time.perf_counter() < end and len(lat) < MAX_REQUESTS:
                t0 = time.perf_counter()
                r = await client.get(url)
                lat.append(time.perf_counter() - t0)
                errors += r.status_code != 200

        t0 = time.perf_counter()
        await asyncio.gather(*(one() for _ in range(connections)))
        wall = time.perf_counter() - t0
    a = np.array(lat) * 1e3
    return {"rps": len(lat) / wall, "p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)),
            "n": len(lat), "errors": errors, "socket_errors": None}


def load(url: str, duration: float, connections: int, client: str) -> dict:
    if client == "wrk":
        return load_wrk(url, duration, connections)
    return asyncio.run(_load_httpx(url, duration, connections))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--duration", type=float, default=20.0, help="seconds per endpoint (max 60)")
    ap.add_argument("--connections", type=int, default=16, help="concurrent connections (max 64)")
    ap.add_argument("--client", choices=["auto", "wrk", "httpx"], default="auto")
    args = ap.parse_args()
    duration = min(max(args.duration, 1.0), 60.0)
    connections = min(max(args.connections, 1), 64)
    client = args.client if args.client != "auto" else ("wrk" if shutil.which("wrk") else "httpx")
    with tempfile.TemporaryDirectory(prefix="shimmylab-bench-") as tmp:
        directory = Path(tmp)
        url = prepare(directory)
        port = free_port()
        server = start_server(url, port, directory)
        base = f"http://127.0.0.1:{port}"
        try:
            t0 = time.perf_counter()
            first = httpx.get(base + PREDICTION, timeout=120)
            cold = time.perf_counter() - t0
            first.raise_for_status()
            body = first.json()
            print(f"first (uncached) prediction: {cold * 1e3:.0f} ms; calibration {body['calibration_id']}, "
                  f"stable={body['stable']}, f_d = {body['predicted']['frequency_hz']:.3f} "
                  f"+- {body['predicted']['frequency_std']:.3f} Hz")
            httpx.get(base + PING).raise_for_status()
            print(f"load: {client}, {connections} connections, {duration:g} s per endpoint, server: uvicorn, "
                  "1 process, 127.0.0.1")
            results = {}
            for name, path in (("prediction", PREDICTION), ("ping", PING)):
                results[name] = load(base + path, duration, connections, client)
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(20)
            except subprocess.TimeoutExpired:
                server.kill()
    print(f"{'endpoint':<12} {'req/s':>9} {'p50 [ms]':>9} {'p99 [ms]':>9} {'requests':>9} {'errors':>7}")
    for name, r in results.items():
        print(f"{name:<12} {r['rps']:9.0f} {r['p50']:9.2f} {r['p99']:9.2f} {r['n']:9d} {r['errors']:7d}"
              + (f"  socket errors: {r['socket_errors']}" if r["socket_errors"] else ""))
    p, b = results["prediction"], results["ping"]
    print(f"ratio prediction/ping: throughput {p['rps'] / b['rps']:.2f}, p99 latency {p['p99'] / b['p99']:.2f}")
    ok = p["rps"] >= 1000 and p["p99"] <= 20 and p["errors"] == 0
    print(f"goal (>= 1000 req/s, p99 <= 20 ms): {'met' if ok else 'NOT met'}")


if __name__ == "__main__":
    main()

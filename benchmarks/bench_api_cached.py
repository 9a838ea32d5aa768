"""Benchmark: throughput of cached predictions over HTTP, a baseline tree against this one, in the same run.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_api_cached.py --db FILE [--before /path/to/main]
        [--rounds 2] [--duration 10] [--connections 8]

Serves the app of each tree (``PYTHONPATH`` = the tree: ``service.app.create_app`` on the prepared SQLite database
of ``--db``, made as :mod:`bench_api_uncached` makes it when the file is missing; rate limits off, as the other
service benchmarks) with uvicorn in one process on 127.0.0.1, and loads it with ``wrk`` (one thread,
``--connections`` keep-alive connections, ``--duration`` s) on one cached prediction
(``GET /api/v1/predictions``, bench-uav, 70 N, 12 m/s, no features: computed once before the load) and on
``GET /api/v1/ping``. Configurations, each ``--rounds`` times, interleaved (the machine is shared):

- ``before``: the ``--before`` tree, uvicorn's pure-Python HTTP parser and asyncio loop (``http=h11``,
  ``loop=asyncio``: what ``shimmylab serve`` ran without the ``uvicorn[standard]`` extras);
- ``after, h11``: this tree on the same server settings (the code's change alone);
- ``after``: this tree with ``http=httptools``, ``loop=uvloop`` (``uvicorn[standard]``, what ``shimmylab serve``
  picks when they are installed).

Prints every load's requests/s, p50 and p99 [ms], errors, and the median of each configuration with its ratio to
``before``. ``--serve TREE`` is the server of one configuration (used by the benchmark itself).
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import subprocess
import sys
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_api_predictions import free_port, load_wrk, prepare  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
CACHED = "/api/v1/predictions?gear=bench-uav&strut_outer_length=0.125&speed=12&features=false"
PING = "/api/v1/ping"


def serve(port: int, http: str, loop: str) -> None:
    """The app of the tree on ``sys.path`` (migrated database of ``SHIMMYLAB_DATABASE_URL``), uvicorn, warm-up."""
    import uvicorn

    from service.app import create_app
    from service.compute_limit import start_warm_up
    from service.db import make_engine
    from service.settings import get_settings

    settings = get_settings()
    engine = make_engine(settings.database_url, settings=settings)
    start_warm_up(lambda line: None)
    uvicorn.run(create_app(settings, engine=engine), host="127.0.0.1", port=port, log_level="warning",
                http=http, loop=loop, access_log=False)


def start(tree: Path, url: str, http: str, loop: str, log: Path) -> tuple[subprocess.Popen, str]:
    port = free_port()
    env = {**os.environ, "PYTHONPATH": str(tree), "SHIMMYLAB_DATABASE_URL": url,
           "SHIMMYLAB_RATE_LIMIT_PER_MINUTE": "0", "SHIMMYLAB_EXPENSIVE_RATE_LIMIT_PER_MINUTE": "0"}
    proc = subprocess.Popen([sys.executable, __file__, "--serve", str(tree), "--port", str(port), "--http", http,
                             "--loop", loop], cwd=tree, env=env, stdout=log.open("ab"), stderr=subprocess.STDOUT)
    base = f"http://127.0.0.1:{port}"
    end = time.monotonic() + 240
    while time.monotonic() < end:
        if proc.poll() is not None:
            raise SystemExit(f"server exited: {log.read_text()[-2000:]}")
        try:
            if httpx.get(base + CACHED, timeout=60).status_code == 200:    # computed once, then cached
                return proc, base
        except httpx.HTTPError:
            pass
        time.sleep(0.5)
    proc.kill()
    raise SystemExit("server did not answer the prediction")


def stop(proc: subprocess.Popen) -> None:
    proc.terminate()
    try:
        proc.wait(20)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", type=Path, help="the prepared SQLite database (made when missing)")
    ap.add_argument("--before", type=Path, default=None, help="the baseline tree (default: none, only this tree)")
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--duration", type=float, default=10.0)
    ap.add_argument("--connections", type=int, default=8)
    ap.add_argument("--serve", type=Path, help=argparse.SUPPRESS)
    ap.add_argument("--port", type=int, help=argparse.SUPPRESS)
    ap.add_argument("--http", default="auto", help=argparse.SUPPRESS)
    ap.add_argument("--loop", default="auto", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.serve:
        serve(args.port, args.http, args.loop)
        return
    if not shutil.which("wrk"):
        raise SystemExit("wrk is needed (apt-get install wrk)")
    if args.db is None:
        raise SystemExit("--db FILE is needed")
    db = args.db.resolve()
    if not db.exists():
        tmp = db.parent
        made = Path(prepare(tmp).removeprefix("sqlite:///"))
        if made != db:
            made.rename(db)
    url = f"sqlite:///{db}"
    configs = [("after, h11", ROOT, "h11", "asyncio"), ("after", ROOT, "httptools", "uvloop")]
    if args.before is not None:
        configs.insert(0, ("before", args.before.resolve(), "h11", "asyncio"))
    results: dict[str, dict[str, list[dict]]] = {c[0]: {"cached": [], "ping": []} for c in configs}
    log = db.with_suffix(".server.log")
    duration, conns = min(args.duration, 60.0), min(args.connections, 64)
    print(f"wrk -t1 -c{conns} -d{int(duration)}s, {args.rounds} rounds; load average "
          f"{os.getloadavg()[0]:.1f}")
    for r in range(args.rounds):
        for label, tree, http, loop in configs:
            proc, base = start(tree, url, http, loop, log)
            try:
                for name, path in (("cached", CACHED), ("ping", PING)):
                    out = load_wrk(base + path, duration, conns)
                    results[label][name].append(out)
                    print(f"round {r + 1} {label:11s} {name:6s}: {out['rps']:7.0f} req/s, p50 {out['p50']:.2f} ms, "
                          f"p99 {out['p99']:.2f} ms, {out['n']} requests, {out['errors']} errors"
                          f"{', socket ' + out['socket_errors'] if out['socket_errors'] else ''}", flush=True)
            finally:
                stop(proc)
    first = configs[0][0]
    print(f"medians (load average now {os.getloadavg()[0]:.1f}):")
    for label, *_ in configs:
        for name in ("cached", "ping"):
            rows = results[label][name]
            rps = statistics.median(o["rps"] for o in rows)
            p99 = statistics.median(o["p99"] for o in rows)
            base = statistics.median(o["rps"] for o in results[first][name])
            print(f"  {label:11s} {name:6s}: {rps:7.0f} req/s ({rps / base:.2f}x {first}), p99 {p99:.2f} ms")


if __name__ == "__main__":
    main()

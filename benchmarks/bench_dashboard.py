"""Dashboard page render time with 1,000 runs in the database (goal <= 300 ms), against a trivial route.

Builds a SQLite database with the bundled gears, one ingested bundled run and 999 copies of its run and feature
rows (distinct sha256; no raw samples), signs in through the sign-in form and times each page with Starlette's
TestClient in this process. Prints the median per page [ms] and its ratio to ``/api/v1/ping``.

    PYTHONPATH=$PWD python benchmarks/bench_dashboard.py [--runs 1000] [--repeat 15] [--gears 0]

``--gears N`` registers N more gears (the bench gear's file under N names; rows inserted directly) and prints,
besides the pages, what deriving every gear's quantities once costs (``service.gears.show`` per gear: the
prediction and map pages did that on every load before their forms read the parsed envelopes instead).
"""

from __future__ import annotations

import argparse
import re
import statistics
import tempfile
import time
from pathlib import Path

from fastapi.testclient import TestClient
from sqlalchemy import insert, select

from service import tables
from service.app import create_app
from service.auth import create_key
from service.bootstrap import BENCH_DIR
from service.db import make_engine, session_scope
from service.gears import register_bundled
from service.ingest import ingest
from service.ingest.manifest import manifest_entries
from service.migrate import upgrade
from service.settings import Settings

PAGES = ("/runs", "/runs?sort=fd&order=asc&page=7",
         "/runs?strut_outer_length_min=0.1&strut_outer_length_max=0.2&flag=none", "/runs/1", "/calibrations",
         "/jobs", "/gears", "/gears/bench-uav", "/predictions", "/map", "/upload")


def _fill(engine, n: int) -> None:
    path, meta, _sha, _entry = next(iter(manifest_entries(BENCH_DIR)))
    ingest(engine, path, meta)
    with session_scope(engine, write=True) as s:
        run_t, feat_t = tables.Run.__table__, tables.Features.__table__
        run = dict(s.execute(select(run_t)).mappings().one())
        feat = dict(s.execute(select(feat_t)).mappings().one())
        run.pop("id")
        feat.pop("id")
        for i in range(1, n):
            row = {**run, "source_sha256": f"{i:064x}", "speed": 5.0 + (i % 16), "label": f"copy-{i}"}
            rid = s.execute(insert(run_t).values(**row)).inserted_primary_key[0]
            s.execute(insert(feat_t).values(**{**feat, "run_id": rid}))


def _more_gears(engine, n: int) -> None:
    """``n`` more gear names with the bench gear's file (each its own content: the name differs)."""
    import hashlib

    from calibration.gear import GEAR_DIR

    text = (GEAR_DIR / "bench-uav.toml").read_text()
    rows = []
    for i in range(n):
        content = text.replace('name = "bench-uav"', f'name = "bench-{i:05d}"', 1)
        rows.append({"name": f"bench-{i:05d}", "version": 1, "content": content, "source": "bench",
                     "sha256": hashlib.sha256(content.encode()).hexdigest()})
    with session_scope(engine, write=True) as s:
        s.execute(insert(tables.Gear), rows)


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=1000)
    ap.add_argument("--repeat", type=int, default=15)
    ap.add_argument("--gears", type=int, default=0, help="more registered gears")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'bench.db'}"
        upgrade(url)
        engine = make_engine(url)
        register_bundled(engine)
        _fill(engine, args.runs)
        if args.gears:
            _more_gears(engine, args.gears)
        key = create_key(engine, role="admin").key
        app = create_app(Settings(database_url=url, rate_limit_per_minute=0), engine=engine)
        with TestClient(app) as client:
            token = re.search(r'name="csrf_token" value="([^"]+)"', client.get("/login").text).group(1)
            assert client.post("/login", data={"api_key": key, "csrf_token": token},
                               follow_redirects=False).status_code == 303

            def median_ms(path: str) -> float:
                client.get(path)
                times = []
                for _ in range(args.repeat):
                    t0 = time.perf_counter()
                    r = client.get(path)
                    times.append(1e3 * (time.perf_counter() - t0))
                    assert r.status_code == 200, (path, r.status_code)
                return statistics.median(times)

            base = median_ms("/api/v1/ping")
            print(f"{args.runs} runs; median of {args.repeat}; trivial route /api/v1/ping {base:.2f} ms")
            worst = 0.0
            for path in PAGES:
                ms = median_ms(path)
                worst = max(worst, ms)
                print(f"{path:48s} {ms:8.1f} ms  {ms / base:7.1f} x ping")
            print(f"slowest page {worst:.1f} ms: {'within' if worst <= 300 else 'OVER'} the 300 ms goal")
            if args.gears:
                from service import gears as registry

                with session_scope(engine) as s:
                    names = registry.gear_names(s)
                    t0 = time.perf_counter()
                    for name in names:
                        registry.show(s, name)
                    derive = 1e3 * (time.perf_counter() - t0)
                print(f"{len(names)} gears: deriving every gear's quantities once (the former page path) "
                      f"{derive:.0f} ms, {derive / base:.0f} x ping")
        engine.dispose()


if __name__ == "__main__":
    main()

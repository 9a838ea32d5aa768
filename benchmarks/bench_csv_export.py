"""The run list as CSV (``GET /api/v1/runs?format=csv``) streams: memory does not grow with the row count.

A scratch SQLite database gets one bundled scan run (two channels) ingested, then cloned to 10,000 runs (the
run, feature and channel rows; no samples, which the export does not read: a clone's torsion channel has
no samples of its own). The app runs under uvicorn in
a thread of this process; the export is read over HTTP and thrown away chunk by chunk. Measured per export:
the peak of Python allocations during it (tracemalloc, every thread: the server's rows, summaries and CSV
chunks) and the growth of the process' peak RSS, for 1,000 and 10,000 rows. Baseline, in the same run: the
same 10,000 rows built as one CSV text in memory (every summary loaded at once, then written), what an
export without streaming would hold. Speed, without tracemalloc: the whole export against reading the same
runs as JSON pages of 1,000 (the list route as it was).

    PYTHONPATH=$PWD python benchmarks/bench_csv_export.py            # 10,000 runs
    PYTHONPATH=$PWD python benchmarks/bench_csv_export.py --runs 3000
"""

from __future__ import annotations

import argparse
import resource
import tempfile
import time
import tracemalloc
from pathlib import Path

import httpx
from sqlalchemy import insert, select

from service import tables, tables_export
from service.app import create_app
from service.bootstrap import BENCH_DIR
from service.db import make_engine, session_scope
from service.ingest import RunMetadata, ingest
from service.migrate import upgrade
from service.runs import RunFilter, export_runs
from tests.service.api_support import LiveServer
from tests.service.jobs_support import fast_settings


def clone_runs(engine, first: int, n: int) -> None:
    """Copy run 1 (with its features and channels) as runs ``first`` .. ``n``."""
    with session_scope(engine) as s:
        run = s.execute(select(tables.Run.__table__).where(tables.Run.id == 1)).mappings().one()
        feats = s.execute(select(tables.Features.__table__).where(tables.Features.run_id == 1)).mappings().all()
        chans = s.execute(select(tables.RunChannel.__table__).where(tables.RunChannel.run_id == 1)).mappings().all()
    batch = 1000
    for start in range(first, n + 1, batch):
        ids = range(start, min(n, start + batch - 1) + 1)
        with session_scope(engine) as s:
            s.execute(insert(tables.Run.__table__), [{**run, "id": i, "label": f"R{i}", "speed": 5.0 + i % 16,
                                                      "metadata_sha256": f"{i:064x}"} for i in ids])
            s.execute(insert(tables.Features.__table__), [{**f, "id": None, "run_id": i} for i in ids for f in feats])
            s.execute(insert(tables.RunChannel.__table__), [{**c, "id": None, "run_id": i, "data": None}
                                                            for i in ids for c in chans])


def max_rss_mib() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def measure(fn) -> tuple[float, float, float, object]:
    """(seconds, tracemalloc peak [MiB], peak-RSS growth [MiB], result) of ``fn()``."""
    rss0 = max_rss_mib()
    tracemalloc.start()
    t0 = time.perf_counter()
    out = fn()
    seconds = time.perf_counter() - t0
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return seconds, peak / 2**20, max_rss_mib() - rss0, out


def streamed(url: str, limit: int | None = None) -> int:
    """Bytes of the CSV export of every run (or ``limit``), read and dropped chunk by chunk."""
    size = 0
    params = {"format": "csv", **({"limit": limit} if limit else {})}
    with httpx.stream("GET", f"{url}/api/v1/runs", params=params, timeout=600) as r:
        r.raise_for_status()
        for chunk in r.iter_bytes():
            size += len(chunk)
    return size


def json_pages(url: str, n: int) -> int:
    """Runs read as JSON, in pages of 1,000 (``GET /runs?limit=1000&offset=...``): the speed baseline."""
    got = 0
    while got < n:
        r = httpx.get(f"{url}/api/v1/runs", params={"limit": 1000, "offset": got}, timeout=600)
        r.raise_for_status()
        got += len(r.json()["items"])
    return got


def in_memory(engine, n: int) -> int:
    """Bytes of the same CSV built at once: the export's query in one chunk of every run, then one text."""
    summaries = list(export_runs(engine, RunFilter(), chunk=n))
    return len(tables_export.csv_text(tables_export.RUN_COLUMNS, summaries).encode())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--runs", type=int, default=10_000)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        url = f"sqlite:///{Path(tmp) / 'export.db'}"
        upgrade(url)
        engine = make_engine(url)
        path = Path(BENCH_DIR) / "scan" / "H1-V10.uff"
        ingest(engine, path, RunMetadata(gear="bench-uav", strut_outer_length=0.17, speed=10.0))
        small = max(2, args.runs // 10)
        rows = {}
        with LiveServer(create_app(fast_settings(url), engine=engine)) as server:
            streamed(server.url, 10)  # warm-up: imports, first queries
            done = 1
            for n in (small, args.runs):  # the whole table, at 1/10 of the rows and at all of them
                t0 = time.perf_counter()
                clone_runs(engine, done + 1, n)
                done = n
                print(f"database: {n} runs (2 channels each), cloned in {time.perf_counter() - t0:.1f} s")
                rows[n] = measure(lambda: streamed(server.url))
            t0 = time.perf_counter()
            streamed(server.url)
            t_csv = time.perf_counter() - t0
            t0 = time.perf_counter()
            json_pages(server.url, args.runs)
            t_json = time.perf_counter() - t0
        base = measure(lambda: in_memory(engine, args.runs))
        engine.dispose()
    for n, (sec, peak, rss, size) in rows.items():
        print(f"streamed CSV, {n:>6} runs: {size / 2**20:6.1f} MiB in {sec:5.2f} s ({n / sec:,.0f} runs/s); "
              f"peak allocations {peak:6.1f} MiB, peak RSS +{rss:.1f} MiB")
    sec, peak, rss, size = base
    print(f"in-memory CSV, {args.runs:>5} runs: {size / 2**20:6.1f} MiB in {sec:5.2f} s; peak allocations "
          f"{peak:6.1f} MiB, peak RSS +{rss:.1f} MiB (baseline)")
    print(f"speed, {args.runs} runs without tracemalloc: CSV streamed {t_csv:.2f} s ({args.runs / t_csv:,.0f} runs/s); "
          f"JSON in pages of 1000 {t_json:.2f} s (baseline); ratio {t_csv / t_json:.2f}")
    p_small, p_big = rows[small][1], rows[args.runs][1]
    print(f"peak allocations {args.runs} / {small} runs streamed: {p_big / p_small:.2f} (rows x{args.runs // small}); "
          f"streamed / in-memory at {args.runs} runs: {p_big / peak:.3f}")


if __name__ == "__main__":
    main()

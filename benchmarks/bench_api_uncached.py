"""Benchmark: uncached REST predictions and a banded stability map end to end, and the cached-prediction
throughput, against bare ``numpy.linalg.eigvals`` measured in the same run.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_api_uncached.py [--conditions 10] [--unstable 3]
        [--duration 10] [--connections 8] [--client auto|wrk|httpx] [--skip-load] [--db FILE]

Prepares a calibrated SQLite database in a temporary directory (the bundled 12 bench runs, as
``shimmylab serve`` does on a first start; :mod:`bench_api_predictions`), starts the real server
(``shimmylab serve --no-bootstrap``: uvicorn, one process, the warm-up at start awaited) on a free 127.0.0.1 port,
then, each request a new condition (nothing cached):

- ``GET /api/v1/predictions`` at bench-uav's nominal 70 N, 12 m/s, ``--conditions`` strut lengths in the envelope
  (0.111-0.169 m), ``features=false`` and then ``features=true`` (a stable condition);
- the same at 250 N, 12 m/s with features (an unstable condition: limit-cycle re-extraction), ``--unstable``
  strut lengths;
- ``GET /api/v1/stability-map`` 60 x 60 with the band (the dashboard's axes: speed 5-20 m/s x the strut length
  over the envelope, the latest calibration, Hopf curves, ``map_band_samples`` = 24 band samples) at the
  nominal 70 N (no boundary in the box: the band draws no sample) and at 150 N (a boundary across the box:
  24 band maps), 3 maps each (slightly different speed ranges);

and a bounded load of ``--connections`` keep-alive clients on one cached prediction for ``--duration`` s (wrk
when installed, else an asyncio httpx client), then on ``GET /api/v1/ping``.

Baselines, measured in this process in the same run: one bare 6x6 ``eigvals`` (median of blocks of 100 calls
on random matrices), and the bare batched ``eigvals`` of the map's 3600 6x6 matrices plus the band's
24 x 3600 (the calls the band adds, when it draws samples). Prints medians, maxima and ratios. All traffic
goes to 127.0.0.1.
"""

from __future__ import annotations

import argparse
import shutil
import signal
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import httpx
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_api_predictions import PING, free_port, load, prepare, start_server  # noqa: E402

PRED = "/api/v1/predictions"
MAP = "/api/v1/stability-map"
CACHED = "/api/v1/predictions?gear=bench-uav&strut_outer_length=0.125&speed=12&features=false"
BAND_SAMPLES = 24  # the default of the setting map_band_samples
GRID = 60


def eigvals_single(repeats: int = 200, block: int = 100) -> float:
    """Median time of one bare 6x6 ``numpy.linalg.eigvals`` [s]."""
    rng = np.random.default_rng(0)
    mats = rng.standard_normal((block, 6, 6))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for a in mats:
            np.linalg.eigvals(a)
        times.append((time.perf_counter() - t0) / block)
    return statistics.median(times)


def eigvals_batched(n: int, repeats: int = 7) -> float:
    """Median time of one batched ``eigvals`` of ``n`` random 6x6 matrices [s]."""
    a = np.random.default_rng(1).standard_normal((n, 6, 6))
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        np.linalg.eigvals(a)
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def timed(client: httpx.Client, path: str, params: dict, over_budget_ok: bool = False) -> tuple[float, dict | None]:
    """(wall time [s], JSON answer); None for a 503 over the budget when ``over_budget_ok``."""
    t0 = time.perf_counter()
    r = client.get(path, params=params)
    elapsed = time.perf_counter() - t0
    if over_budget_ok and r.status_code == 503:
        return elapsed, None
    if r.status_code != 200:
        raise SystemExit(f"{path} {params}: {r.status_code} {r.text[:400]}")
    return elapsed, r.json()


def wait_warm(directory: Path, timeout: float = 180.0) -> None:
    """Until the server's log says the warm-up ended (its time is not a request's)."""
    end = time.monotonic() + timeout
    log = directory / "server.log"
    while time.monotonic() < end:
        if "warm-up" in log.read_text(errors="replace"):
            return
        time.sleep(0.2)
    raise SystemExit("the warm-up did not end")


def report(label: str, times: list[float], base: float) -> float:
    m = statistics.median(times)
    print(f"{label:58s} median {m * 1e3:8.1f} ms  max {max(times) * 1e3:8.1f} ms  ratio {m / base:7.0f}  "
          f"(n = {len(times)})")
    return m


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--conditions", type=int, default=10, help="strut lengths per stable case (max 40)")
    ap.add_argument("--unstable", type=int, default=3, help="strut lengths of the unstable case with features (max 10)")
    ap.add_argument("--duration", type=float, default=10.0, help="seconds of load per endpoint (max 60)")
    ap.add_argument("--connections", type=int, default=8, help="concurrent clients of the load (max 64)")
    ap.add_argument("--client", choices=["auto", "wrk", "httpx"], default="auto")
    ap.add_argument("--skip-load", action="store_true", help="no throughput phase")
    ap.add_argument("--db", type=Path, help="keep the prepared SQLite database in this file and reuse it next time "
                    "(the preparation calibrates the bundled runs: about a minute)")
    args = ap.parse_args()
    n_cond = min(max(args.conditions, 1), 40)
    n_unstable = min(max(args.unstable, 0), 10)
    duration = min(max(args.duration, 1.0), 60.0)
    connections = min(max(args.connections, 1), 64)
    client_kind = args.client if args.client != "auto" else ("wrk" if shutil.which("wrk") else "httpx")

    with tempfile.TemporaryDirectory(prefix="shimmylab-bench-") as tmp:
        directory = Path(tmp)
        if args.db is not None and args.db.exists():
            url = f"sqlite:///{args.db.resolve()}"
        else:
            url = prepare(directory)
            if args.db is not None:
                shutil.copy(directory / "bench.db", args.db)
        port = free_port()
        server = start_server(url, port, directory)
        base_url = f"http://127.0.0.1:{port}"
        try:
            wait_warm(directory)
            e1 = eigvals_single()
            eb = eigvals_batched(GRID * GRID)
            eband = eigvals_batched(BAND_SAMPLES * GRID * GRID, repeats=3)
            print(f"baseline: one bare 6x6 eigvals {e1 * 1e6:.1f} us; batched eigvals of {GRID * GRID} 6x6 "
                  f"{eb * 1e3:.1f} ms, of the band's {BAND_SAMPLES} x {GRID * GRID} {eband * 1e3:.1f} ms")
            lengths = np.linspace(0.111, 0.169, n_cond)
            with httpx.Client(base_url=base_url, timeout=120) as c:
                c.get(PING).raise_for_status()
                results = {}
                cases = (("70 N, 12 m/s (stable), features=false", 70.0, False, lengths),
                         ("70 N, 12 m/s (stable), features=true", 70.0, True, lengths + 1e-5),
                         ("250 N, 12 m/s (unstable), features=true", 250.0, True,
                          np.linspace(0.112, 0.168, n_unstable)))
                for label, load_n, feats, ls in cases:
                    if not len(ls):
                        continue
                    times, verdicts, cut = [], set(), 0
                    for L in ls:
                        t, body = timed(c, PRED, {"gear": "bench-uav", "strut_outer_length": f"{L:.6f}", "speed": 12,
                                                  "load": load_n, "features": str(feats).lower()},
                                        over_budget_ok=load_n == 250.0)
                        times.append(t)
                        if body is None:
                            cut += 1
                        else:
                            verdicts.add(body["stable"])
                    results[label] = report(f"{label} {sorted(verdicts)}", times, e1)
                    if cut:
                        print(f"    {cut} of {len(ls)} cut off at the time budget (503): their time is the budget's")
                map_ratio = {}
                for load_n in (70.0, 150.0):
                    map_times, drawn = [], set()
                    for k in range(3):
                        t, body = timed(c, MAP, {"gear": "bench-uav", "x": f"speed:5:{20 - 0.01 * k:g}", "nx": GRID,
                                                 "ny": GRID, "load": load_n})
                        assert body["band"] is not None, body
                        drawn.add(body["band"]["samples"])
                        map_times.append(t)
                    m = statistics.median(map_times)
                    floor = eb + (eband if max(drawn) else 0.0)  # a band without a boundary draws no sample
                    map_ratio[load_n] = m / floor
                    print(f"{f'{GRID} x {GRID} banded map at {load_n:g} N (curves, {max(drawn)} band samples)':58s} "
                          f"median {m * 1e3:8.1f} ms  max {max(map_times) * 1e3:8.1f} ms  ratio {m / floor:5.2f} to "
                          f"its bare batched eigvals ({floor * 1e3:.1f} ms)")
                print(f"goals: features=false <= 2000x: {results[cases[0][0]] / e1:.0f}x; stable features=true "
                      f"<= 5000x: {results[cases[1][0]] / e1:.0f}x; maps <= 2x: "
                      + ", ".join(f"{r:.2f}x at {n:g} N" for n, r in map_ratio.items()))
                if not args.skip_load:
                    c.get(CACHED).raise_for_status()
            if not args.skip_load:
                print(f"load: {client_kind}, {connections} connections, {duration:g} s per endpoint, 127.0.0.1")
                out = {name: load(base_url + path, duration, connections, client_kind)
                       for name, path in (("cached prediction", CACHED), ("ping", PING))}
                for name, r in out.items():
                    print(f"{name:18s} {r['rps']:8.0f} req/s  p50 {r['p50']:6.2f} ms  p99 {r['p99']:6.2f} ms  "
                          f"{r['n']} requests, {r['errors']} errors")
                p = out["cached prediction"]
                met = p["rps"] >= 2000 and p["p99"] <= 20 and p["errors"] == 0
                print(f"goal (>= 2000 req/s, p99 <= 20 ms): {'met' if met else 'NOT met'}"
                      f"; ratio to ping: throughput {p['rps'] / out['ping']['rps']:.2f}")
        finally:
            server.send_signal(signal.SIGTERM)
            try:
                server.wait(20)
            except subprocess.TimeoutExpired:
                server.kill()


if __name__ == "__main__":
    main()

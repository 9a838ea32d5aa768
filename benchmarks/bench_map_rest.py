"""Benchmark: the 60 x 60 banded stability map over REST, a baseline tree against this one, interleaved in one run,
each against bare batched ``numpy.linalg.eigvals`` measured in the same run.

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_map_rest.py --db FILE [--before /path/to/main] [--rounds 20]

Starts the real server of each tree (``shimmylab serve --no-bootstrap`` with ``PYTHONPATH`` = the tree, the warm-up
awaited; :func:`bench_api_predictions.start_server`) on the prepared SQLite database of ``--db`` (made as
:mod:`bench_api_uncached` makes it when the file is missing), then, per round: the bare batched ``eigvals`` of
3600 random 6x6 matrices (median of 5; every third round also of the band's 24 x 3600), and
``GET /api/v1/stability-map`` (bench-uav, speed 5..20 - 0.01 * round m/s x the strut length over the envelope,
60 x 60, the latest calibration, Hopf curves, the band's 24 samples) at 70 N (no boundary in the box: the band
draws no sample) and at 150 N (a boundary across the box: 24 band maps), from each tree in alternating order
(every request uncached). Prints per map and tree the median [ms], its range, the ratio to the bare batched
eigenvalues of the grid (plus the band's when it draws samples), the median of the per-round ratios to that
round's eigenvalues, and whether the two trees' JSON bodies are byte-identical for every request.
"""

from __future__ import annotations

import argparse
import os
import shutil
import signal
import statistics
import sys
import tempfile
import time
from pathlib import Path

import httpx

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_api_predictions import free_port, prepare, start_server  # noqa: E402
from bench_api_uncached import BAND_SAMPLES, GRID, MAP, eigvals_batched, wait_warm  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
LOADS = (70.0, 150.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", type=Path, required=True, help="the prepared SQLite database (made when missing)")
    ap.add_argument("--before", type=Path, default=None, help="the baseline tree (default: none, only this tree)")
    ap.add_argument("--rounds", type=int, default=20, help="maps per load and tree (max 100)")
    args = ap.parse_args()
    rounds = min(max(args.rounds, 1), 100)
    trees = {"after": ROOT} if args.before is None else {"before": args.before.resolve(), "after": ROOT}
    if not args.db.exists():
        with tempfile.TemporaryDirectory(prefix="shimmylab-bench-") as tmp:
            prepare(Path(tmp))
            shutil.copy(Path(tmp) / "bench.db", args.db)
    url = f"sqlite:///{args.db.resolve()}"
    servers, clients, dirs = {}, {}, []
    saved = os.environ.get("PYTHONPATH")
    try:
        for tag, tree in trees.items():
            directory = Path(tempfile.mkdtemp(prefix="shimmylab-bench-"))
            dirs.append(directory)
            os.environ["PYTHONPATH"] = str(tree)
            port = free_port()
            servers[tag] = start_server(url, port, directory)
            wait_warm(directory)
            clients[tag] = httpx.Client(base_url=f"http://127.0.0.1:{port}", timeout=120)
        times = {(tag, load): [] for tag in trees for load in LOADS}
        bodies = {(tag, load): [] for tag in trees for load in LOADS}
        grid_eig, band_eig = [], []
        for r in range(rounds):
            grid_eig.append(eigvals_batched(GRID * GRID, repeats=5))
            if r % 3 == 0:
                band_eig.append(eigvals_batched(BAND_SAMPLES * GRID * GRID, repeats=1))
            order = list(trees) if r % 2 == 0 else list(trees)[::-1]
            for load in LOADS:
                params = {"gear": "bench-uav", "x": f"speed:5:{20 - 0.01 * r:g}", "nx": GRID, "ny": GRID, "load": load}
                for tag in order:
                    t0 = time.perf_counter()
                    resp = clients[tag].get(MAP, params=params)
                    times[(tag, load)].append(time.perf_counter() - t0)
                    if resp.status_code != 200:
                        raise SystemExit(f"{tag} {params}: {resp.status_code} {resp.text[:300]}")
                    bodies[(tag, load)].append(resp.content)
        e, eb = statistics.median(grid_eig), statistics.median(band_eig)
        print(f"{rounds} rounds; bare batched eigvals of {GRID * GRID} 6x6: {e * 1e3:.1f} ms (range "
              f"{min(grid_eig) * 1e3:.1f}-{max(grid_eig) * 1e3:.1f}), of the band's {BAND_SAMPLES} x {GRID * GRID}: "
              f"{eb * 1e3:.0f} ms")
        for load in LOADS:
            drawn = load != 70.0  # the 70 N box has no boundary: its band draws no sample
            floor = e + (eb if drawn else 0.0)
            for tag in trees:
                v = times[(tag, load)]
                m = statistics.median(v)
                per_round = statistics.median(t / g for t, g in zip(v, grid_eig, strict=True))
                print(f"  {load:g} N {tag:6s} median {m * 1e3:7.1f} ms [{min(v) * 1e3:.1f}-{max(v) * 1e3:.1f}]  ratio "
                      f"{m / floor:.2f} to {floor * 1e3:.1f} ms" + ("" if drawn else
                                                                   f"; per-round ratio median {per_round:.2f}"))
            if "before" in trees:
                pairs = zip(times[("after", load)], times[("before", load)], strict=True)
                print(f"  {load:g} N after / before, median of the rounds: "
                      f"{statistics.median(a / b for a, b in pairs):.2f}")
        if "before" in trees:
            same = all(a == b for load in LOADS
                       for a, b in zip(bodies[("before", load)], bodies[("after", load)], strict=True))
            print(f"JSON bodies byte-identical between the trees ({len(LOADS) * rounds} requests each): {same}")
    finally:
        if saved is None:
            os.environ.pop("PYTHONPATH", None)
        else:
            os.environ["PYTHONPATH"] = saved
        for c in clients.values():
            c.close()
        for s in servers.values():
            s.send_signal(signal.SIGTERM)
            s.wait(20)
        for d in dirs:
            shutil.rmtree(d, ignore_errors=True)


if __name__ == "__main__":
    main()

"""Benchmark: the stages of one uncached prediction request, each against a bare 6x6 ``numpy.linalg.eigvals``
measured in the same run: query model, envelope check, the compute budget's dispatch (a no-op task of the
answer's size), the computation in-process, and whole requests through the app (in-process ``TestClient``).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_prediction_stages.py [--db FILE]

Prepares (or reuses, ``--db``) a calibrated SQLite database as :mod:`bench_api_uncached` does; bench-uav, 70 N,
12 m/s, ``features=false``, each computation and uncached request a new strut length. Prints medians.
"""

from __future__ import annotations

import argparse
import shutil
import statistics
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))

from bench_api_predictions import prepare  # noqa: E402
from fastapi.testclient import TestClient  # noqa: E402

from service import predictions  # noqa: E402
from service.api.predictions import PredictionQuery  # noqa: E402
from service.app import create_app  # noqa: E402
from service.compute_limit import run_bounded, warm_up  # noqa: E402
from service.db import make_engine  # noqa: E402
from service.prediction_cache import CalibrationStore  # noqa: E402
from service.settings import Settings  # noqa: E402


def median_ms(f: Callable[[int], object], n: int) -> float:
    times = []
    for i in range(n):
        t0 = time.perf_counter()
        f(i)
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def run(url: str) -> None:
    warm_up()
    settings = Settings(database_url=url, rate_limit_per_minute=0, expensive_rate_limit_per_minute=0)
    engine = make_engine(url)
    loaded = CalibrationStore(engine, settings).resolve("bench-uav", "latest")
    src = predictions.Source(loaded.gear, loaded.gear_version, str(loaded.id), loaded)

    def q(L: float) -> predictions.Point:
        return PredictionQuery(gear="bench-uav", strut_outer_length=L, speed=12, load=70, features=False).point()

    body = predictions.compute(src, "bench-uav", q(0.13), "linearised", False, False)
    mats = np.random.default_rng(0).standard_normal((100, 6, 6))

    def eig(_: int) -> None:
        for a in mats:
            np.linalg.eigvals(a)

    base = median_ms(eig, 50) / 100
    raw = {"gear": "bench-uav", "strut_outer_length": "0.125", "speed": "12", "features": "false"}
    rows = {
        "query model (pydantic)": median_ms(lambda i: PredictionQuery.model_validate(raw), 300),
        "envelope + domain check": median_ms(lambda i: predictions.check_point(loaded.gear, q(0.13), False), 300),
        "budget dispatch (a no-op task returning the answer's bytes)":
            median_ms(lambda i: run_bounded(bytes, len(body), budget_s=30, what="x"), 30),
        "computation in-process (compute)": median_ms(lambda i: predictions.compute(
            src, "bench-uav", q(0.111 + 0.001 * (i % 50) + 1e-6 * i), "linearised", False, False), 30),
    }
    app = create_app(settings, engine=engine)
    cached = {"gear": "bench-uav", "strut_outer_length": 0.1301, "speed": 12, "features": "false"}
    with TestClient(app) as c:
        c.get("/api/v1/predictions", params=cached).raise_for_status()
        rows["GET /ping (TestClient)"] = median_ms(lambda i: c.get("/api/v1/ping"), 100)
        rows["GET /predictions cached (TestClient)"] = median_ms(lambda i: c.get("/api/v1/predictions",
                                                                                 params=cached), 100)
        rows["GET /predictions uncached (TestClient)"] = median_ms(lambda i: c.get("/api/v1/predictions", params={
            "gear": "bench-uav", "strut_outer_length": f"{0.1111 + 0.0011 * i:.6f}", "speed": 12, "load": 70,
            "features": "false"}).raise_for_status(), 30)
    engine.dispose()
    print(f"baseline: one bare 6x6 eigvals {base * 1e3:.1f} us")
    for name, ms in rows.items():
        print(f"{name:62s} {ms:9.3f} ms  ratio {ms / base:8.1f}")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--db", type=Path, help="keep the prepared SQLite database in this file and reuse it")
    args = ap.parse_args()
    if args.db is not None and args.db.exists():
        run(f"sqlite:///{args.db.resolve()}")
        return
    with tempfile.TemporaryDirectory(prefix="shimmylab-bench-") as tmp:
        url = prepare(Path(tmp))
        if args.db is not None:
            shutil.copy(Path(tmp) / "bench.db", args.db)
        run(url)


if __name__ == "__main__":
    main()

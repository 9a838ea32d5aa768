"""An uncached prediction with bench features at an unstable condition, this tree against another (``--before``),
interleaved in one run: in this process and through the service's pre-forked compute worker.

bench-uav, 250 N, 12 m/s (unstable: a stable limit cycle from the torsional Hopf point), strut lengths 0.121, 0.137,
0.152 m (shifted a little each round and for the worker: each prediction new), the synthetic calibration of
``bench_predict_unstable.py`` (k_lambda, c_theta, q; no fit). Each round runs a fresh interpreter per tree, alternating
(after, before, after, ...): it warms up (the kernels, the pool of workers, one prediction), then times each
prediction in-process (wall and CPU of :func:`calibration.predict.predict`) and through
:func:`service.compute_limit.run_bounded` (the round trip, and the wall and CPU inside the worker).

    PYTHONPATH=$PWD .venv/bin/python benchmarks/bench_unstable_interleaved.py --before /work/main [--rounds 2]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
LENGTHS = (0.121, 0.137, 0.152)


def _timed_predict(gear: object, cal: object, cond: object) -> tuple[float, float]:
    from calibration.predict import predict

    t, c = time.perf_counter(), time.process_time()
    predict(gear, cal, cond)
    return time.perf_counter() - t, time.process_time() - c


def _inner(shift: float) -> None:
    sys.path.insert(0, str(HERE))
    from bench_predict_unstable import _calibration

    from calibration.gear import load_gear
    from calibration.predict import Condition
    from service import compute_limit as cl

    gear, cal = load_gear("bench-uav"), _calibration()
    cl.warm_up()
    cl._refill()
    _timed_predict(gear, cal, Condition(0.13, 12.0, 250.0))
    rows = []
    for L in LENGTHS:
        w, c = _timed_predict(gear, cal, Condition(L + shift, 12.0, 250.0))
        t = time.perf_counter()
        ww, cc = cl.run_bounded(_timed_predict, gear, cal, Condition(L + shift + 5e-5, 12.0, 250.0), budget_s=60.0,
                                what="the prediction")
        rows.append({"wall": w, "cpu": c, "trip": time.perf_counter() - t, "worker_wall": ww, "worker_cpu": cc})
    cl.shutdown_pool()
    print(json.dumps(rows))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--before", type=Path, required=True, help="the other tree (its calibration/ and service/)")
    ap.add_argument("--rounds", type=int, default=2, help="rounds per tree (max 5)")
    ap.add_argument("--inner", type=float, default=None, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.inner is not None:
        _inner(args.inner)
        return
    trees = {"after": HERE.parent, "before": args.before.resolve()}
    out: dict[str, list[dict]] = {k: [] for k in trees}
    for r in range(min(max(args.rounds, 1), 5)):
        for name, tree in trees.items():
            env = dict(os.environ, PYTHONPATH=str(tree))
            res = subprocess.run([sys.executable, __file__, "--before", str(args.before), "--inner", f"{1e-4 * r}"],
                                 env=env, capture_output=True, text=True, check=True, cwd=tree)
            rows = json.loads(res.stdout.strip().splitlines()[-1])
            out[name] += rows
            load = os.getloadavg()[0]
            print(f"round {r + 1} {name:6s} (load {load:.1f}): " + "; ".join(
                f"{row['wall']:.3f}/{row['cpu']:.3f} s, worker {row['trip']:.3f} s (cpu {row['worker_cpu']:.3f})"
                for row in rows), flush=True)
    print("medians (in-process wall / CPU; through the worker: round trip / CPU inside):")
    med = {}
    for name, rows in out.items():
        med[name] = {k: statistics.median(row[k] for row in rows) for k in rows[0]}
        m = med[name]
        print(f"  {name:6s} {m['wall']:.3f} s / {m['cpu']:.3f} s; {m['trip']:.3f} s / {m['worker_cpu']:.3f} s "
              f"(range of the round trip {min(r['trip'] for r in rows):.3f}-{max(r['trip'] for r in rows):.3f} s)")
    print("ratio before/after: " + ", ".join(f"{k} {med['before'][k] / med['after'][k]:.2f}x"
                                               for k in ("wall", "cpu", "trip", "worker_cpu")))


if __name__ == "__main__":
    main()

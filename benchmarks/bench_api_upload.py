"""Benchmark: upload of a 180 s x 25 kHz UFF 58b record end to end through the real server.

    .venv/bin/python benchmarks/bench_api_upload.py [--backend sqlite|postgresql|all] [--repeat 3]

Makes a synthetic bench record with ``calibration.synth.synth_record(bench-uav, L1 = 0.17 m, V = 10 m/s,
fs = 25 kHz, 180 s)`` (4.5 M samples) written as a double-precision 58b file (36 MB) with
``service.bench_data.write_uff58b``, starts ``uvicorn service.app:create_app --factory`` in a subprocess on a
free loopback port (a migrated database, an uploader key), and measures in the same run, interleaved:

- **API upload**: ``POST /api/v1/runs`` with httpx (multipart, the file streamed from disk) until the 201
  response has arrived -- HTTP, the streamed multipart parse to a temporary file, then ``service.ingest.ingest``
  in a worker thread (hash, parse, validate, features, one transaction) and the JSON response;
- **in-process ingest**: ``service.ingest.ingest`` of the same file on the same database in this process;

each repeat stores a new run (the speed differs) so idempotency skips nothing. Prints both (best of
``--repeat``), their ratio from the best figures and the median of the per-repeat ratios.
"""

from __future__ import annotations

import argparse
import os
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

from service.auth import create_key  # noqa: E402
from service.db import make_engine  # noqa: E402
from service.ingest import ingest  # noqa: E402
from service.migrate import upgrade  # noqa: E402
from service.settings import Settings  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scratch_db import scratch_postgres  # noqa: E402

FS = 25_000
DURATION = 180.0
GIB = 1 << 30


def make_record(path: Path) -> int:
    from calibration.gear import load_gear
    from calibration.synth import synth_record
    from service.bench_data import write_uff58b

    samples, _ = synth_record(load_gear("bench-uav"), 0.17, 10.0, fs=FS, duration=DURATION, seed=7)
    write_uff58b(path, samples, FS)
    return int(samples.size)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    """``uvicorn service.app:create_app --factory`` in a subprocess."""

    def __init__(self, url: str) -> None:
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        env = {**os.environ, "SHIMMYLAB_DATABASE_URL": url, "SHIMMYLAB_MAX_UPLOAD_BYTES": str(GIB),
               "SHIMMYLAB_UPLOAD_RATE_LIMIT_PER_MINUTE": "0", "PYTHONPATH": str(ROOT)}
        self.proc = subprocess.Popen([sys.executable, "-m", "uvicorn", "service.app:create_app", "--factory",
                                      "--host", "127.0.0.1", "--port", str(self.port), "--log-level", "warning"],
                                     env=env, cwd=str(ROOT))

    def __enter__(self) -> Server:
        deadline = time.monotonic() + 60
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                raise RuntimeError(f"the server exited with {self.proc.returncode}")
            try:
                if httpx.get(f"{self.base}/health", timeout=2).status_code in (200, 503):
                    return self
            except httpx.HTTPError:
                time.sleep(0.1)
        raise RuntimeError("the server did not start")

    def __exit__(self, *exc: object) -> None:
        self.proc.terminate()
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def measure(url: str, path: Path, repeat: int) -> dict[str, object]:
    upgrade(url)
    engine = make_engine(url)
    key = create_key(engine, role="uploader", name="bench").key
    settings = Settings(database_url=url, max_upload_bytes=GIB)
    rows = []
    try:
        with Server(url) as server, httpx.Client(base_url=server.base, timeout=600) as client:
            for i in range(repeat):
                meta = {"gear": "bench-uav", "strut_outer_length": "0.17", "speed": f"{10 + 2 * i:g}"}
                t0 = time.perf_counter()
                with open(path, "rb") as fh:
                    r = client.post("/api/v1/runs", files={"file": (path.name, fh)}, data=meta,
                                    headers={"X-API-Key": key})
                api = time.perf_counter() - t0
                if r.status_code != 201:
                    raise RuntimeError(f"upload: {r.status_code} {r.text[:500]}")
                t0 = time.perf_counter()
                res = ingest(engine, path, {**meta, "speed": 11 + 2 * i}, settings=settings)
                local = time.perf_counter() - t0
                assert res.created
                rows.append((api, local))
    finally:
        engine.dispose()
    t = np.array(rows)
    return {"api": t[:, 0].min(), "ingest": t[:, 1].min(), "api_all": t[:, 0].tolist(),
            "ingest_all": t[:, 1].tolist(), "ratio_median": float(np.median(t[:, 0] / t[:, 1]))}


def report(name: str, m: dict) -> None:
    print(f"[{name}]")
    print(f"  API upload end to end   {m['api']:7.3f} s   (repeats: {', '.join(f'{x:.3f}' for x in m['api_all'])})")
    print(f"  in-process ingest       {m['ingest']:7.3f} s   (repeats: "
          f"{', '.join(f'{x:.3f}' for x in m['ingest_all'])})")
    print(f"  ratio API / in-process  {m['api'] / m['ingest']:7.2f}   (best of each; median of the per-repeat ratios "
          f"{m['ratio_median']:.2f})")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", choices=["sqlite", "postgresql", "all"], default="all")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="shimmylab-bench-") as tmp:
        path = Path(tmp) / "H1-V10-25kHz.uff"
        t0 = time.perf_counter()
        n = make_record(path)
        print(f"record: {n:,} samples ({DURATION:g} s x {FS:g} Hz), 58b double, {path.stat().st_size / 1e6:.1f} MB, "
              f"made in {time.perf_counter() - t0:.1f} s; best of {args.repeat}")
        if args.backend in ("sqlite", "all"):
            report("sqlite", measure(f"sqlite:///{Path(tmp) / 'bench.db'}", path, args.repeat))
        if args.backend in ("postgresql", "all"):
            with scratch_postgres() as url:
                if url is not None:
                    report("postgresql", measure(url, path, args.repeat))
    return 0


if __name__ == "__main__":
    sys.exit(main())

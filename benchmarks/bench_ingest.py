"""Benchmark: end-to-end ingestion of a 180 s x 25 kHz 58b record against its bare parts.

    .venv/bin/python benchmarks/bench_ingest.py [--backend sqlite|postgresql|all] [--repeat 3]

Makes a 180 s x 25 kHz double-precision 58b file (4.5 M samples, 36 MB; synthetic: a 10 Hz resonance driven
by white noise plus a 10 Hz tone and white measurement noise), then measures in the same run:

- **ingest**: ``service.ingest.ingest`` end to end -- size check, sha256 of the bytes, pyuff parse, validation,
  ``calibration.features.measure_features`` (Welch, peak fit, jackknife, flags), and the one transaction that
  stores the run, its raw samples (one bytea/BLOB) and its features; each repeat stores a new run (the speed
  differs, so the run is new and nothing is skipped by idempotency);
- **baseline**: the sum of ``pyuff.UFF(path).read_sets(0)``, ``scipy.signal.welch`` with the BENCH.md 5.1
  settings (Hann, 10 s segments, 50 % overlap, constant detrend, density, mean), and a raw insert of the
  samples' bytes into a one-column scratch table of the same database;

and prints each figure (best of ``--repeat``, the four measured interleaved in every repeat), ingest /
baseline from the best figures and the median of the per-repeat ratios (goal <= 2). PostgreSQL is used when
reachable (``SHIMMYLAB_TEST_POSTGRES_URL`` or ``postgresql+psycopg://postgres@127.0.0.1:5432/postgres``); a
scratch database is created and dropped.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import pyuff
import scipy.signal
from sqlalchemy import Column, Integer, LargeBinary, MetaData, Table, insert

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from service.db import make_engine  # noqa: E402
from service.ingest import ingest  # noqa: E402
from service.migrate import upgrade  # noqa: E402
from service.settings import Settings  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _scratch_db import scratch_postgres  # noqa: E402

FS = 25_000.0
DURATION = 180.0


def synthetic_record(fs: float = FS, duration: float = DURATION, seed: int = 4) -> np.ndarray:
    """A 10 Hz resonance (zeta 0.03) in white noise, plus a small 10.3 Hz tone and vibrometer noise [m/s]."""
    rng = np.random.default_rng(seed)
    n = int(round(fs * duration))
    w = 2 * np.pi * 10.0
    b, a = scipy.signal.bilinear([3e-5 * w, 0.0], [1.0, 2 * 0.03 * w, w * w], fs)
    t = np.arange(n) / fs
    return (scipy.signal.lfilter(b, a, rng.standard_normal(n)) + 2e-6 * np.sin(2 * np.pi * 10.3 * t)
            + 3e-5 * rng.standard_normal(n))


def write_58b(path: Path, data: np.ndarray, fs: float) -> None:
    """A double-precision 58b file through pyuff (mode 'add' on a new file: 'overwrite' breaks binaries)."""
    if path.exists():
        path.unlink()
    dset = pyuff.prepare_58(binary=1, func_type=1, rsp_node=1, rsp_dir=2, ref_node=0, ref_dir=0, data=data,
                            x=np.arange(data.size) / fs, id1="bench_ingest synthetic record", abscissa_spacing=1,
                            abscissa_spec_data_type=17, abscissa_axis_units_lab="s", ordinate_spec_data_type=11,
                            ordinate_axis_units_lab="m/s", orddenom_spec_data_type=0, z_axis_spec_data_type=0)
    pyuff.UFF(str(path)).write_sets(dset, mode="add")


def timed(fn, i: int) -> float:
    t0 = time.perf_counter()
    fn(i)
    return time.perf_counter() - t0


def measure(url: str, path: Path, repeat: int) -> dict[str, float]:
    upgrade(url)
    engine = make_engine(url)
    scratch = Table("bench_raw_insert", MetaData(), Column("id", Integer, primary_key=True),
                    Column("data", LargeBinary, nullable=False))
    try:
        scratch.drop(engine, checkfirst=True)
        scratch.create(engine)
        fs = FS
        nperseg = int(round(10.0 * fs))
        holder: dict[str, np.ndarray] = {}

        def read(_i: int) -> None:
            holder["x"] = np.asarray(pyuff.UFF(str(path)).read_sets(0)["data"])

        def welch(_i: int) -> None:
            scipy.signal.welch(holder["x"], fs=fs, window="hann", nperseg=nperseg, noverlap=nperseg // 2,
                               detrend="constant", scaling="density", average="mean")

        def raw_insert(i: int) -> None:
            blob = holder["x"].astype("<f8").tobytes()
            with engine.begin() as conn:
                conn.execute(insert(scratch).values(id=i + 1, data=blob))

        settings = Settings(max_upload_bytes=1 << 30)

        def end_to_end(i: int) -> None:
            r = ingest(engine, path, {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 5.0 + i},
                       settings=settings)
            assert r.created

        # Interleaved: each repeat times all four, so a noisy neighbour hits baseline and ingest alike.
        rows = []
        for i in range(repeat):
            rows.append([timed(fn, i) for fn in (read, welch, raw_insert, end_to_end)])
        t = np.array(rows)
        ratios = t[:, 3] / t[:, :3].sum(axis=1)
        return {"read": t[:, 0].min(), "welch": t[:, 1].min(), "insert": t[:, 2].min(), "ingest": t[:, 3].min(),
                "ingest_all": t[:, 3].tolist(), "ratio_median": float(np.median(ratios))}
    finally:
        scratch.drop(engine, checkfirst=True)
        engine.dispose()


def report(name: str, m: dict[str, float]) -> None:
    base = m["read"] + m["welch"] + m["insert"]
    print(f"[{name}]")
    print(f"  pyuff read_sets        {m['read']:7.3f} s")
    print(f"  scipy.signal.welch     {m['welch']:7.3f} s")
    print(f"  raw insert (36 MB)     {m['insert']:7.3f} s")
    print(f"  baseline (sum)         {base:7.3f} s")
    repeats = ", ".join(f"{t:.3f}" for t in m["ingest_all"])
    print(f"  ingest end to end      {m['ingest']:7.3f} s   (repeats: {repeats})")
    print(f"  ratio ingest/baseline  {m['ingest'] / base:7.2f}   (best of each; median of the per-repeat ratios "
          f"{m['ratio_median']:.2f}; goal <= 2)")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--backend", choices=["sqlite", "postgresql", "all"], default="all")
    ap.add_argument("--repeat", type=int, default=3)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="shimmylab-bench-") as tmp:
        path = Path(tmp) / "H1-V05-25kHz.uff"
        t0 = time.perf_counter()
        data = synthetic_record()
        write_58b(path, data, FS)
        print(f"record: {data.size:,} samples ({DURATION:g} s x {FS:g} Hz), 58b double, "
              f"{path.stat().st_size / 1e6:.1f} MB, made in {time.perf_counter() - t0:.1f} s; best of {args.repeat}")
        if args.backend in ("sqlite", "all"):
            report("sqlite", measure(f"sqlite:///{Path(tmp) / 'bench.db'}", path, args.repeat))
        if args.backend in ("postgresql", "all"):
            with scratch_postgres() as url:
                if url is not None:
                    report("postgresql", measure(url, path, args.repeat))
    return 0


if __name__ == "__main__":
    sys.exit(main())

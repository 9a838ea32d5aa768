"""``ingest data/bench``: the bundled 12 runs load into SQLite and PostgreSQL with identical features."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from service import tables
from service.db import make_engine
from service.ingest import ingest_manifest, read_manifest
from tests.service.conftest import _truncate, row_counts

#: The bundled dataset; ``SHIMMYLAB_TEST_BENCH_DIR`` points the test at a regenerated copy instead.
BENCH = Path(os.environ.get("SHIMMYLAB_TEST_BENCH_DIR") or Path(__file__).resolve().parents[3] / "data" / "bench")

pytestmark = pytest.mark.skipif(not (BENCH / "manifest.json").is_file(),
                                reason="data/bench/manifest.json not there yet (the bundled dataset)")


def _features(engine) -> dict[str, tuple]:
    with Session(engine) as s:
        rows = s.execute(select(tables.Run.label, tables.Features).join(tables.Features)).all()
        return {label: (f.frequency_hz, f.frequency_std, f.amplitude, f.amplitude_std, f.zeta, f.zeta_std,
                        f.resolved, tuple(f.flags), f.n_segments, f.psd_freq, f.psd) for label, f in rows}


def _load(url: str) -> dict[str, tuple]:
    engine = make_engine(url)
    try:
        outcomes = ingest_manifest(engine, BENCH)
        errors = [f"{o.label}: {o.error}" for o in outcomes if o.error is not None]
        assert not errors, errors
        n = len(read_manifest(BENCH)["runs"])
        assert n == 12 and row_counts(engine) == {"features": n, "raw_samples": n, "runs": n, "gears": 1}
        again = ingest_manifest(engine, BENCH)
        assert all(o.result is not None and not o.result.created for o in again)
        assert row_counts(engine)["runs"] == n
        return _features(engine)
    finally:
        engine.dispose()


def test_bench_dataset_same_features_on_sqlite_and_postgresql(tmp_path, request):
    from service.migrate import upgrade

    sqlite_url = f"sqlite:///{tmp_path / 'bench.db'}"
    upgrade(sqlite_url)
    on_sqlite = _load(sqlite_url)
    assert len(on_sqlite) == 12
    for label, f in on_sqlite.items():
        assert 9.0 < f[0] < 11.5, (label, f[0])  # BENCH.md 1.3: f_d 9.78-10.73 Hz
        assert np.isfinite(f[1]) and f[2] > 0
    try:
        pg_url = request.getfixturevalue("pg_session_url")
    except pytest.skip.Exception as exc:
        pytest.skip(f"SQLite checked; PostgreSQL comparison skipped: {exc}")
    engine = make_engine(pg_url)
    try:
        _truncate(engine)
    finally:
        engine.dispose()
    on_pg = _load(pg_url)
    assert on_pg == on_sqlite  # bit-identical floats and PSD bytes

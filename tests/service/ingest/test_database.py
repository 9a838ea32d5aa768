"""Ingestion into the database, on SQLite and PostgreSQL: refusals leave the database unchanged, idempotency,
atomicity, concurrency, lossless samples, unit conversion."""

from __future__ import annotations

import json
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import pytest
from sqlalchemy import select
from sqlalchemy.orm import Session

from calibration import features
from calibration.features import main_peak
from service import tables
from service.ingest import (
    FileTooLargeError,
    IngestError,
    InvalidContentError,
    InvalidMetadataError,
    RecordSelectionError,
    UnsupportedFormatError,
    ingest,
    list_runs,
    load_samples,
    persistence,
)
from service.settings import Settings
from tests.service.conftest import row_counts
from tests.service.records import (
    FS,
    dataset,
    velocity,
    write_58b_single,
    write_58b_with,
    write_csv,
    write_txt,
    write_uff,
)

META = {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 5.0}


@pytest.fixture(scope="module")
def v() -> np.ndarray:
    return velocity(seed=11)


@pytest.fixture
def good(tmp_path, v):
    return write_uff(tmp_path / "good.uff", [dataset(v)])


@pytest.fixture
def seeded(engine, good, settings):
    """A database holding one run, so that "unchanged" is checked against non-empty tables."""
    result = ingest(engine, good, META, settings=settings)
    assert result.created
    return result


# --------------------------------------------------------------------------------------- refusals


def _nan_58b(tmp_path, v):
    return write_58b_with(tmp_path / "nan.uff", v, 500, np.nan), META


def _inf_58b(tmp_path, v):
    return write_58b_with(tmp_path / "inf.uff", v, 600, -np.inf), META


def _inf_pyuff(tmp_path, v):
    x = v.copy()
    x[700] = np.inf  # pyuff writes it as 1.797e308
    return write_uff(tmp_path / "inf_pyuff.uff", [dataset(x, binary=False)]), META


def _inf_csv(tmp_path, v):
    x = v.copy()
    x[700] = np.inf
    return write_csv(tmp_path / "inf.csv", x), META


def _nan_csv_text(tmp_path, v):
    p = write_csv(tmp_path / "nan.csv", v)
    lines = p.read_text().splitlines()
    lines[10] = lines[10].split(",")[0] + ",nan"
    p.write_text("\n".join(lines) + "\n")
    return p, META


def _truncated(tmp_path, v):
    p = write_uff(tmp_path / "trunc.uff", [dataset(v)])
    raw = p.read_bytes()
    p.write_bytes(raw[: len(raw) - 1000])
    return p, META


def _corrupt(tmp_path, v):
    p = write_uff(tmp_path / "corrupt.uff", [dataset(v[:2000], binary=False)])
    lines = p.read_text().splitlines(keepends=True)
    lines[8] = "not a record seven\n"
    p.write_text("".join(lines))
    return p, META


def _empty(tmp_path, v):
    p = tmp_path / "empty.csv"
    p.write_bytes(b"")
    return p, META


def _unsupported(tmp_path, v):
    p = tmp_path / "record.npy"
    np.save(p, v)
    return p, META


def _psd(tmp_path, v):
    return write_uff(tmp_path / "psd.uff", [dataset(np.abs(v[:5000]) + 1e-9, func_type=9)]), META


def _microphone(tmp_path, v):
    return write_uff(tmp_path / "mic.uff", [dataset(v, spec_type=15, unit="Pa")]), META


def _uneven(tmp_path, v):
    t = np.arange(v.size) / FS
    t[20_000:] += 0.3 / FS
    return write_csv(tmp_path / "uneven.csv", v, times=t), META


def _short(tmp_path, v):
    return write_uff(tmp_path / "short.uff", [dataset(v[:25_000])]), META


def _low_fs(tmp_path, v):
    return write_txt(tmp_path / "low.txt", v[:8000]), {**META, "sampling_rate": 100.0}


def _multi(tmp_path, v):
    return write_uff(tmp_path / "multi.uff", [dataset(v), dataset(v, direction=3)]), META


def _fs_mismatch(tmp_path, v):
    return write_uff(tmp_path / "fs.uff", [dataset(v)]), {**META, "sampling_rate": 1100.0}


def _meta(**kw):
    def build(tmp_path, v):
        return write_uff(tmp_path / "ok.uff", [dataset(v)]), {**META, **kw}
    return build


CASES = {
    "too_large": (lambda tp, v: (write_uff(tp / "big.uff", [dataset(v)]), META), FileTooLargeError, "too_large"),
    "unsupported_format": (_unsupported, UnsupportedFormatError, "unsupported_format"),
    "empty": (_empty, InvalidContentError, "empty"),
    "truncated": (_truncated, InvalidContentError, "truncated"),
    "corrupt": (_corrupt, InvalidContentError, "corrupt"),
    "not_time_response": (_psd, InvalidContentError, "not_time_response"),
    "microphone": (_microphone, InvalidContentError, "unsupported_quantity"),
    "nan_58b": (_nan_58b, InvalidContentError, "non_finite"),
    "inf_58b": (_inf_58b, InvalidContentError, "non_finite"),
    "inf_pyuff": (_inf_pyuff, InvalidContentError, "non_finite"),
    "nan_csv": (_nan_csv_text, InvalidContentError, "non_finite"),
    "inf_csv": (_inf_csv, InvalidContentError, "non_finite"),
    "uneven": (_uneven, InvalidContentError, "uneven_sampling"),
    "too_short": (_short, InvalidContentError, "too_short"),
    "fs_below_band": (_low_fs, InvalidContentError, "fs_below_band"),
    "multi_no_selector": (_multi, RecordSelectionError, "record_selection"),
    "fs_mismatch": (_fs_mismatch, InvalidMetadataError, "fs_mismatch"),
    "speed": (_meta(speed=0.0), InvalidMetadataError, "speed"),
    "strut_length": (_meta(strut_outer_length=-0.17), InvalidMetadataError, "strut_outer_length"),
    "unknown_gear": (_meta(gear="no-such-gear"), InvalidMetadataError, "unknown_gear"),
    "z_m_missing": (_meta(gear="paper-nlg"), InvalidMetadataError, "z_m_missing"),
}


@pytest.mark.parametrize("case", list(CASES))
def test_refused_input_leaves_database_unchanged(case, engine, seeded, tmp_path, v):
    build, error_type, code = CASES[case]
    path, meta = build(tmp_path, v)
    settings = Settings(max_upload_bytes=1000 if case == "too_large" else 50 * 1024 * 1024)
    before = row_counts(engine)
    with pytest.raises(error_type) as exc:
        ingest(engine, path, meta, settings=settings)
    assert exc.value.code == code, str(exc.value)
    assert isinstance(exc.value, IngestError) and str(exc.value)
    assert row_counts(engine) == before
    assert before["runs"] == 1


# --------------------------------------------------------------------------------------- storage


def test_ingest_stores_run_samples_and_features(engine, good, v, settings):
    result = ingest(engine, good, {**META, "notes": "first", "operator": "tester", "label": "H1-V05",
                                   "start_time": "2025-03-01T10:15:00+01:00"}, settings=settings)
    assert result.created and result.run_id == 1
    assert row_counts(engine) == {"features": 1, "raw_samples": 1, "runs": 1, "gears": 1}
    with Session(engine) as s:
        samples, run = load_samples(s, result.run_id)
        assert samples.dtype.str == "<f8" and np.array_equal(samples, v)
        raw = s.get(tables.RawSamples, result.run_id)
        assert (raw.dtype, raw.byte_order, raw.n_samples) == ("<f8", "little", v.size)
        assert run.gear.name == "bench-uav" and run.gear.content.startswith("# bench-uav.toml")
        assert (run.load, run.p_L, run.p_R, run.z_m) == (70.0, 1.0, 1.0, 0.08)
        assert run.metadata_json["defaults"] == ["load", "p_L", "p_R", "z_m"]
        assert run.start_time.isoformat().startswith("2025-03-01T09:15:00")
        assert (run.sampling_rate, run.quantity, run.unit, run.source_format) == (FS, "velocity", "m/s", "uff58b")
        feats = run.features[0]
        assert feats.algorithm_version == features.ALGORITHM_VERSION
        assert feats.params == json.loads(persistence.canonical_json(features.ANALYSIS_PARAMS))
        f, p = feats.psd_arrays()
        assert f.size == p.size == feats.psd_n and f[0] == pytest.approx(0.1) and f[-1] == pytest.approx(60.0)
    direct = features.measure_features(v, FS)
    got = result.summary["features"]
    assert got["frequency_hz"] == direct.frequency_hz and got["amplitude"] == direct.amplitude
    assert abs(got["frequency_hz"] - 10.0) < 0.3


def test_single_precision_samples_stored_as_float32(engine, tmp_path, v, settings):
    path = write_58b_single(tmp_path / "single.uff", v)
    result = ingest(engine, path, META, settings=settings)
    with Session(engine) as s:
        samples, _ = load_samples(s, result.run_id)
    assert samples.dtype.str == "<f4" and np.array_equal(samples, v.astype(np.float32))


def test_idempotent_same_file_twice(engine, good, settings):
    first = ingest(engine, good, META, settings=settings)
    second = ingest(engine, good, {**META, "notes": "other notes do not make a new run"}, settings=settings)
    assert first.created and not second.created and second.existing
    assert first.run_id == second.run_id
    assert row_counts(engine) == {"features": 1, "raw_samples": 1, "runs": 1, "gears": 1}
    assert second.summary["notes"] is None  # the stored run is never edited


def test_same_bytes_under_another_name_is_the_same_run(engine, good, tmp_path, settings):
    copy = tmp_path / "renamed.uff"
    copy.write_bytes(good.read_bytes())
    assert ingest(engine, good, META, settings=settings).run_id == ingest(engine, copy, META, settings=settings).run_id


@pytest.mark.parametrize("change", [{"speed": 10.0}, {"strut_outer_length": 0.14}, {"z_m": 0.07}, {"load": 65.0},
                                    {"p_L": 0.9}])
def test_metadata_change_makes_a_new_run(engine, good, settings, change):
    a = ingest(engine, good, META, settings=settings)
    b = ingest(engine, good, {**META, **change}, settings=settings)
    assert a.created and b.created and a.run_id != b.run_id
    assert row_counts(engine) == {"features": 2, "raw_samples": 2, "runs": 2, "gears": 1}


def test_explicit_default_values_are_the_same_run(engine, good, settings):
    a = ingest(engine, good, META, settings=settings)
    b = ingest(engine, good, {**META, "load": 70.0, "z_m": 0.08, "p_L": 1.0, "p_R": 1.0, "sampling_rate": FS},
               settings=settings)
    assert b.run_id == a.run_id and not b.created


def test_record_selection_is_part_of_identity(engine, tmp_path, v, settings):
    path = write_uff(tmp_path / "two.uff", [dataset(v, direction=2), dataset(v * 2, direction=3)])
    a = ingest(engine, path, {**META, "record": 1}, settings=settings)
    b = ingest(engine, path, {**META, "node": 1, "direction": "+Z"}, settings=settings)
    c = ingest(engine, path, {**META, "record": 2}, settings=settings)
    assert a.run_id != b.run_id and c.run_id == b.run_id and not c.created
    assert b.summary["record_number"] == 2


def test_failure_after_run_insert_leaves_nothing(engine, good, settings, monkeypatch):
    def boom(*args, **kwargs):
        raise RuntimeError("features insert failed (injected)")

    monkeypatch.setattr(persistence, "_insert_features", boom)
    with pytest.raises(RuntimeError, match="injected"):
        ingest(engine, good, META, settings=settings)
    assert row_counts(engine) == {"features": 0, "raw_samples": 0, "runs": 0, "gears": 0}
    monkeypatch.undo()
    assert ingest(engine, good, META, settings=settings).created


def test_failure_of_the_features_leaves_nothing(engine, good, settings, monkeypatch):
    def bad(*args, **kwargs):
        raise features.SpectrumError("analysis failed (injected)", "spectrum")

    monkeypatch.setattr(main_peak, "measure_features", bad)
    with pytest.raises(InvalidContentError, match="injected"):
        ingest(engine, good, META, settings=settings)
    assert row_counts(engine)["runs"] == 0


def test_inside_callers_transaction(engine, good, settings):
    with Session(engine) as s:
        s.begin()
        result = ingest(s, good, META, settings=settings)
        assert result.created and s.scalar(select(tables.Run.id)) == result.run_id
        s.rollback()  # the caller owns the transaction
    assert row_counts(engine)["runs"] == 0
    with Session(engine) as s:
        result = ingest(s, good, META, settings=settings)  # no open transaction: committed here
    assert result.created and row_counts(engine)["runs"] == 1


def test_concurrent_duplicate_uploads_make_one_run(engine, good, settings, monkeypatch):
    n = 4
    barrier = threading.Barrier(n, timeout=60)
    real = persistence.compute_features

    def synchronised(prepared):
        out = real(prepared)
        barrier.wait()  # every upload passed the existence check: all insert together
        return out

    monkeypatch.setattr(persistence, "compute_features", synchronised)
    with ThreadPoolExecutor(n) as pool:
        results = list(pool.map(lambda _: ingest(engine, good, META, settings=settings), range(n)))
    assert len({r.run_id for r in results}) == 1
    assert sum(r.created for r in results) == 1
    assert row_counts(engine) == {"features": 1, "raw_samples": 1, "runs": 1, "gears": 1}


def test_concurrent_distinct_uploads(engine, good, settings):
    import sys

    stdout = sys.stdout
    speeds = [5.0, 10.0, 15.0, 20.0, 5.0, 10.0, 15.0, 20.0]
    with ThreadPoolExecutor(8) as pool:
        results = list(pool.map(lambda s: ingest(engine, good, {**META, "speed": s}, settings=settings), speeds))
    assert sum(r.created for r in results) == 4 and len({r.run_id for r in results}) == 4
    assert row_counts(engine) == {"features": 4, "raw_samples": 4, "runs": 4, "gears": 1}
    assert sys.stdout is stdout  # no thread left stdout redirected


# --------------------------------------------------------------------------------------- quantities


def _integrate(v: np.ndarray) -> np.ndarray:
    return np.cumsum(v) / FS


@pytest.mark.parametrize("kind", ["displacement_um", "acceleration_g", "velocity_mm_s"])
def test_other_quantities_converted(engine, tmp_path, v, settings, kind):
    if kind == "displacement_um":
        data, spec, unit, scale = _integrate(v) / 1e-6, 8, "µm", 1e-6
    elif kind == "acceleration_g":
        data, spec, unit, scale = np.gradient(v, 1 / FS) / 9.80665, 12, "g", 9.80665
    else:
        data, spec, unit, scale = v / 1e-3, 11, "mm/s", 1e-3
    path = write_uff(tmp_path / f"{kind}.uff", [dataset(data, spec_type=spec, unit=unit)])
    result = ingest(engine, path, META, settings=settings)
    s = result.summary
    assert s["unit"] == unit and s["si_scale"] == scale
    with Session(engine) as session:
        stored, _ = load_samples(session, result.run_id)
    assert np.array_equal(stored, data)  # stored as given, in the file's unit
    f_vel = features.measure_features(v, FS)
    f = s["features"]
    assert abs(f["frequency_hz"] - f_vel.frequency_hz) < 3 * f_vel.frequency_std
    assert f["amplitude"] == pytest.approx(f_vel.amplitude, rel=0.1)


def test_csv_and_txt_ingest(engine, tmp_path, v, settings):
    a = ingest(engine, write_csv(tmp_path / "r.csv", v), META, settings=settings)
    b = ingest(engine, write_txt(tmp_path / "r.txt", v), {**META, "sampling_rate": FS}, settings=settings)
    assert a.summary["source_format"] == "csv" and b.summary["source_format"] == "txt"
    assert a.summary["features"] == b.summary["features"]
    with Session(engine) as session:
        rows = list_runs(session)
    assert [r["run_id"] for r in rows] == [a.run_id, b.run_id]


def test_unique_constraint_is_enforced_by_the_database(engine, good, settings):
    from sqlalchemy.exc import IntegrityError

    result = ingest(engine, good, META, settings=settings)
    with Session(engine) as s:
        run = s.get(tables.Run, result.run_id)
        clone = tables.Run(**{c.key: getattr(run, c.key) for c in tables.Run.__mapper__.column_attrs if c.key != "id"})
        s.add(clone)
        with pytest.raises(IntegrityError):
            s.flush()


def test_edge_record_stored_with_null_uncertainties(engine, tmp_path, settings):
    rng = np.random.default_rng(2)
    brown = np.cumsum(rng.standard_normal(int(35 * FS))) * 1e-6  # PSD falls as 1/f^2: the peak is the 2 Hz edge
    result = ingest(engine, write_uff(tmp_path / "edge.uff", [dataset(brown)]), META, settings=settings)
    f = result.summary["features"]
    assert "edge" in f["flags"] and f["frequency_std"] is None and f["amplitude_std"] is None and f["zeta"] is None
    assert result.summary["flags"] == f["flags"]

"""Runs with channels (the service side): migration 0007 on a populated database, scan files
as one run (explicit mapping, geometry, CSV value columns), idempotency, and bad input refused with nothing
stored -- on SQLite and PostgreSQL."""

from __future__ import annotations

import hashlib
import json
import shutil
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from service import tables
from service.db import make_engine
from service.ingest import IngestError, InvalidMetadataError, RunMetadata, ingest, prepare
from service.ingest.channels import GEOMETRY_RULE, parse_channel_option
from service.ingest.persistence import _insert_features, _insert_run, _insert_samples, get_or_create_gear
from service.ingest.preparation import compute_features
from service.migrate import upgrade
from tests.service.conftest import row_counts
from tests.service.records import dataset, velocity, write_uff

REPO = Path(__file__).resolve().parents[3]
BENCH = REPO / "data" / "bench"
SCAN = BENCH / "scan"
META = {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 5.0}


def _channel_rows(engine) -> int:
    with engine.connect() as conn:
        return conn.execute(text("SELECT COUNT(*) FROM run_channels")).scalar_one()


# ------------------------------------------------------------------------------------------ migration


def _ingest_old_way(engine, path: Path, meta: dict) -> int:
    """What ingestion stored before channels existed: gear, run, raw samples, features (no channel row)."""
    prepared = prepare(path, meta)
    feats = compute_features(prepared)
    with Session(engine) as session, session.begin():
        run = _insert_run(session, prepared, get_or_create_gear(session, prepared.meta.gear))
        _insert_samples(session, run, prepared.record)
        _insert_features(session, run, feats, prepared.flags)
        session.flush()
        return run.id


def _snapshot(engine) -> dict:
    with engine.connect() as conn:
        feats = [tuple(r) for r in conn.execute(text(
            "SELECT id, run_id, frequency_hz, frequency_std, amplitude, amplitude_std, zeta, zeta_std, resolved, "
            "n_segments, psd FROM features ORDER BY id"))]
        raw = {r.run_id: (r.sha256, hashlib.sha256(bytes(r.data)).hexdigest(), r.dtype, r.n_samples)
               for r in conn.execute(text("SELECT run_id, sha256, data, dtype, n_samples FROM raw_samples"))}
        runs = [tuple(r) for r in conn.execute(text(
            "SELECT id, z_m, record_number, quantity, unit, si_scale, metadata_sha256 FROM runs ORDER BY id"))]
    return {"features": feats, "raw": raw, "runs": runs}


def test_migration_0007_turns_every_run_into_one_lateral_channel_losing_nothing(empty_db_url):
    upgrade(empty_db_url, "0006_run_exclusion")
    engine = make_engine(empty_db_url)
    try:
        for name, l1, v in (("H1-V05", 0.17, 5.0), ("H2-V10", 0.14, 10.0), ("H3-V20", 0.11, 20.0)):
            _ingest_old_way(engine, BENCH / f"{name}.uff", {"gear": "bench-uav", "strut_outer_length": l1,
                                                            "speed": v, "label": name})
        before = _snapshot(engine)
        upgrade(engine=engine)
        after = _snapshot(engine)
        assert after == before  # nothing changed in runs, samples or features
        with Session(engine) as session:
            runs = session.scalars(select(tables.Run).order_by(tables.Run.id)).all()
            assert len(runs) == 3
            for run, feat in zip(runs, before["features"], strict=True):
                (ch,) = run.channels
                assert (ch.role, ch.primary, ch.number, ch.position) == ("lateral", True, 1, run.z_m)
                assert (ch.record_number, ch.quantity, ch.unit, ch.si_scale) == (run.record_number, run.quantity,
                                                                                 run.unit, run.si_scale)
                assert ch.sha256 == before["raw"][run.id][0]
                assert hashlib.sha256(ch.array().tobytes()).hexdigest() == before["raw"][run.id][1]
                main = ch.features["main"]
                assert main["features_id"] == feat[0]
                assert (main["frequency_hz"], main["amplitude"], main["zeta"]) == (feat[2], feat[4], feat[6])
                assert ch.features["bending"]["available"] is False
                assert "bending_unavailable" in ch.features["flags"]
        # The same file again is the same run after the upgrade (the identity hash did not change).
        again = ingest(engine, BENCH / "H1-V05.uff", {**META, "label": "H1-V05"})
        assert again.created is False and again.run_id == 1
    finally:
        engine.dispose()


# --------------------------------------------------------------------------------------- scan files


@pytest.fixture
def scan_file(tmp_path) -> Path:
    return Path(shutil.copy(SCAN / "H1-V05.uff", tmp_path / "H1-V05.uff"))


def test_scan_file_by_geometry_is_one_run_with_two_channels(engine, scan_file):
    result = ingest(engine, scan_file, META)
    assert result.created
    with Session(engine) as session:
        run = session.get(tables.Run, result.run_id)
        lateral, torsion = run.channels
        assert (lateral.role, lateral.position, lateral.primary, lateral.record_node) == ("lateral", 0.08, True, 1)
        assert (torsion.role, torsion.primary, torsion.record_node) == ("torsion", False, 2)
        assert torsion.position == pytest.approx(0.05)
        assert run.z_m == 0.08 and run.record_number == 1
        assert run.metadata_json["channels"]["rule"] == GEOMETRY_RULE
        # Main features on both, bending on the lateral only; the primary's main features are the run's row.
        assert lateral.features["main"]["features_id"] == run.features[0].id
        assert lateral.features["main"]["frequency_hz"] == run.features[0].frequency_hz
        assert lateral.features["bending"]["available"] is True
        assert 100.0 < lateral.features["bending"]["frequency_hz"] < 500.0
        assert torsion.features["bending"] is None and torsion.features["main"]["frequency_hz"] > 0
        # Samples: the torsion channel's as stored equal the file's second dataset 58, bit for bit.
        import pyuff

        d = pyuff.UFF(str(scan_file)).read_sets(2)
        assert np.array_equal(torsion.array(), np.asarray(d["data"], dtype="<f8"))
        assert hashlib.sha256(torsion.data).hexdigest() == torsion.sha256
    assert _channel_rows(engine) == 2
    again = ingest(engine, scan_file, META)
    assert again.created is False and again.run_id == result.run_id and _channel_rows(engine) == 2


def test_explicit_mapping_cli_and_form_are_the_same_run(engine, scan_file):
    cli = [parse_channel_option("1:lateral:0.08", 0), parse_channel_option("2:torsion:0.05", 1)]
    first = ingest(engine, scan_file, RunMetadata(**META, channels=cli))
    form = json.dumps([{"record": 1, "role": "lateral", "position": 0.08},
                       {"record": 2, "role": "torsion", "position": 0.05}])
    second = ingest(engine, scan_file, {**META, "channels": form})
    assert first.created and not second.created and second.run_id == first.run_id
    # Another mapping is another run (the mapping is part of the identity).
    other = ingest(engine, scan_file, {**META, "channels": [{"record": 1, "role": "lateral", "position": 0.08},
                                                             {"record": 2, "role": "other"}]})
    assert other.created and other.run_id != first.run_id
    with Session(engine) as session:
        roles = [c.role for c in session.get(tables.Run, other.run_id).channels]
        assert roles == ["lateral", "other"]


def test_single_record_files_still_ingest_as_one_lateral_channel(engine):
    result = ingest(engine, BENCH / "H1-V05.uff", META)
    with Session(engine) as session:
        (ch,) = session.get(tables.Run, result.run_id).channels
        assert (ch.role, ch.position, ch.primary, ch.data) == ("lateral", 0.08, True, None)
    assert row_counts(engine)["runs"] == 1


def _csv(path: Path, columns: list[np.ndarray], fs: float) -> Path:
    t = np.arange(columns[0].size) / fs
    with open(path, "w") as fh:
        fh.write("time [s]," + ",".join(f"v{i + 1} [mm/s]" for i in range(len(columns))) + "\n")
        for k in range(t.size):
            fh.write(f"{float(t[k])!r}," + ",".join(repr(float(c[k] * 1e3)) for c in columns) + "\n")
    return path


def test_csv_with_several_value_columns(engine, tmp_path):
    fs = 1000.0
    path = _csv(tmp_path / "scan.csv", [velocity(1, fs), velocity(2, fs), velocity(3, fs)], fs)
    with pytest.raises(IngestError, match="columns") as exc:
        ingest(engine, path, META)  # several value columns and no mapping: refused, as before
    assert exc.value.code == "columns"
    result = ingest(engine, path, {**META, "channels": [{"record": 2, "role": "lateral", "position": 0.08},
                                                        {"record": 3, "role": "torsion", "position": 0.04}]})
    with Session(engine) as session:
        lateral, torsion = session.get(tables.Run, result.run_id).channels
        assert (lateral.record_number, torsion.record_number) == (2, 3)
        assert lateral.unit == "mm/s" and lateral.si_scale == pytest.approx(1e-3)
        assert lateral.features["bending"] == {**lateral.features["bending"], "available": False}
        assert "bending_unavailable" in lateral.features["flags"] and lateral.features["bending"]["reason"]


# --------------------------------------------------------------------------------------- bad input


def _two_records(path: Path, first: dict, second: dict) -> Path:
    return write_uff(path, [first, second])


FS = 250.0


@pytest.mark.parametrize("case, field", [
    ("fs", "channels[1].fs"),
    ("length", "channels[1].samples"),
    ("two_roles", "channels[1].record"),
    ("no_position", "channels[0].position"),
    ("outside_strut", "channels[0].position"),
    ("on_axis", "channels[1].position"),
    ("pascal", "channels[1].record"),
])
def test_bad_channels_are_refused_naming_the_field_and_nothing_is_stored(engine, tmp_path, case, field):
    v1, v2 = velocity(1, FS, 40.0), velocity(2, FS, 40.0)
    second = dataset(v2, FS, node=2)
    mapping = [{"record": 1, "role": "lateral", "position": 0.08}, {"record": 2, "role": "torsion", "position": 0.05}]
    if case == "fs":
        second = dataset(velocity(2, 2 * FS, 40.0), 2 * FS, node=2)
    elif case == "length":
        second = dataset(velocity(2, FS, 45.0), FS, node=2)
    elif case == "two_roles":
        mapping[1]["record"] = 1
    elif case == "no_position":
        del mapping[0]["position"]
    elif case == "outside_strut":
        mapping[0]["position"] = 0.5
    elif case == "on_axis":
        mapping[1]["position"] = 0.0
    elif case == "pascal":
        second = dataset(v2, FS, node=2, spec_type=15, unit="Pa")
    path = _two_records(tmp_path / "bad.uff", dataset(v1, FS, node=1), second)
    before = row_counts(engine)
    with pytest.raises(IngestError) as exc:
        ingest(engine, path, {**META, "channels": mapping})
    assert exc.value.field == field, str(exc.value)
    assert field.split(".")[0] in str(exc.value) or field in str(exc.value)
    assert row_counts(engine) == before and _channel_rows(engine) == 0


def test_multi_record_file_without_mapping_or_geometry_is_refused_with_the_listing(engine, tmp_path):
    path = _two_records(tmp_path / "two.uff", dataset(velocity(1, FS, 40.0), FS, node=1),
                        dataset(velocity(2, FS, 40.0), FS, node=2))
    with pytest.raises(InvalidMetadataError, match="holds 2 records") as exc:
        ingest(engine, path, META)
    assert exc.value.field == "record" and row_counts(engine)["runs"] == 0


def test_a_failing_channel_feature_rolls_back_the_whole_run(engine, scan_file, monkeypatch):
    from calibration.features import bending

    def bad(*args, **kwargs):
        raise RuntimeError("bending failed (injected)")

    monkeypatch.setattr(bending, "measure_bending", bad)
    with pytest.raises(RuntimeError, match="injected"):
        ingest(engine, scan_file, META)
    with engine.connect() as conn:
        assert conn.execute(select(func.count()).select_from(tables.Run)).scalar_one() == 0
    assert _channel_rows(engine) == 0

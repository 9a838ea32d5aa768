"""PSV-500 scan exports as a lab has them: the PSV layout writer, the record listing (label, point, signal kind),
channels by scan point with their reference record, refusals naming the field with nothing stored, a geometry in
the scanning head's frame, and the bench properties (rim radius, mains frequency) -- ingestion, CLI and REST API.

The files are written by :func:`service.bench_data.write_psv_scan` into ``tmp_path``: one synthetic run
(:func:`calibration.synth.synth_run`, lateral and torsion spots) and a tacho pulse train per point."""

from __future__ import annotations

import json
import re
from pathlib import Path

import numpy as np
import pytest
import pyuff

from calibration.errors import GearFileError
from calibration.gear import load_gear
from service.bench_data import PSV_AP_ID1, PSV_REF_ID1, PSV_VIB_ID1, ScanPoint, tacho_signal, write_psv_scan
from service.ingest import IngestError, InvalidMetadataError, RunMetadata, ingest, list_records, prepare
from service.ingest.channels import parse_channel_option
from service.ingest.metadata import validate_metadata
from service.ingest.uff import format_listing
from service.settings import Settings
from tests.service.conftest import row_counts
from tests.service.records import velocity

FS = 1000.0
DURATION = 35.0
L1, SPEED, RIM = 0.17, 10.0, 0.3
META = {"gear": "bench-uav", "strut_outer_length": L1, "speed": SPEED}
#: Scan points: 3 = lateral spot, 5 = torsion spot, 8 = another spot (numbers as a lab's scan grid has them).
LATERAL, TORSION, OTHER = 3, 5, 8


@pytest.fixture(scope="module")
def signals() -> dict[str, np.ndarray]:
    from calibration.synth import synth_run

    y, _ = synth_run("bench-uav", L1, SPEED, channels=[("lateral", 0.08), ("torsion", 0.05)], fs=FS,
                     duration=DURATION, seed=11)
    n = y.shape[0]
    return {"lateral": y[:, 0], "torsion": y[:, 1], "other": velocity(3, FS, DURATION)[:n],
            "tacho": tacho_signal(n, FS, SPEED / (2 * np.pi * RIM))}


def psv_file(directory: Path, signals: dict[str, np.ndarray], name: str = "scan.uff") -> Path:
    points = [ScanPoint(LATERAL, signals["lateral"], signals["tacho"]),
              ScanPoint(TORSION, signals["torsion"], signals["tacho"]),
              ScanPoint(OTHER, signals["other"], None)]
    path = directory / name
    write_psv_scan(path, points, FS)
    return path


@pytest.fixture
def scan(tmp_path, signals) -> Path:
    return psv_file(tmp_path, signals)


BY_POINT = [{"point": LATERAL, "role": "lateral", "position": 0.08},
            {"point": TORSION, "role": "torsion", "position": 0.05}]


# ---------------------------------------------------------------------------------------- the file


def test_psv_layout_and_its_listing_shows_label_point_and_kind(scan, signals):
    assert [int(t) for t in pyuff.UFF(str(scan)).get_set_types()] == [151, 164, 2411, 82] + [58] * 8
    geometry = pyuff.UFF(str(scan)).read_sets(2)
    assert list(geometry["node_nums"]) == [LATERAL, TORSION, OTHER] and not np.any(geometry["z"])
    infos = list_records(scan)
    assert [(i.number, i.node, i.label, i.kind) for i in infos] == [
        (1, LATERAL, PSV_VIB_ID1, "response"), (2, LATERAL, PSV_REF_ID1, "reference"),
        (3, LATERAL, PSV_AP_ID1, "spectrum"),
        (4, TORSION, PSV_VIB_ID1, "response"), (5, TORSION, PSV_REF_ID1, "reference"),
        (6, TORSION, PSV_AP_ID1, "spectrum"),
        (7, OTHER, PSV_VIB_ID1, "response"), (8, OTHER, PSV_AP_ID1, "spectrum")]
    assert PSV_VIB_ID1 == "Vib  Velocity" and PSV_REF_ID1 == "Ref1  Voltage"  # two blanks, as PSV writes them
    n = signals["lateral"].size
    assert [(i.quantity, i.unit, i.n_samples) for i in infos[:2]] == [("velocity", "m/s", n), ("voltage", "V", n)]
    assert (infos[2].function_type, infos[2].step_unit) == (2, "Hz")
    table = format_listing(infos).splitlines()
    assert len(table) == 9 and "point" in table[0] and "kind" in table[0] and "label" in table[0]
    assert "Ref1  Voltage" in table[2] and "reference time record" in table[2] and "voltage [V]" in table[2]
    assert "spectrum" in table[3] and "auto spectrum (2)" in table[3]


# -------------------------------------------------------------------------------- channels by point


def test_channel_option_by_point():
    spec = parse_channel_option("p7:lateral:0.08", 0)
    assert (spec.point, spec.record, spec.role, spec.position) == (7, None, "lateral", 0.08)
    assert parse_channel_option("P12:torsion:0.05", 1).point == 12
    assert parse_channel_option("7:lateral:0.08", 0).record == 7
    with pytest.raises(InvalidMetadataError) as exc:
        parse_channel_option("x7:lateral:0.08", 2)
    assert exc.value.field == "channels[2]" and "pPOINT" in str(exc.value)


def test_mapping_by_point_reads_the_velocity_records_and_carries_the_reference(engine, scan, signals):
    prepared = prepare(scan, {**META, "channels": BY_POINT})
    lateral, torsion = prepared.channels
    assert (lateral.record.number, lateral.record.node, torsion.record.number) == (1, LATERAL, 4)
    assert np.array_equal(lateral.record.samples, signals["lateral"])
    assert lateral.reference is not None and lateral.reference.number == 2 and lateral.reference.unit == "V"
    assert np.array_equal(lateral.reference.samples, signals["tacho"]) and torsion.reference.number == 5
    # the same mapping by record number is the same run
    first = ingest(engine, scan, {**META, "channels": json.dumps(BY_POINT)})
    by_record = [{"record": 1, "role": "lateral", "position": 0.08}, {"record": 4, "role": "torsion", "position": 0.05}]
    again = ingest(engine, scan, {**META, "channels": by_record})
    assert first.created and not again.created and again.run_id == first.run_id
    chans = first.summary["channels"]
    assert [(c["record"], c["node"], c["role"]) for c in chans] == [(1, LATERAL, "lateral"), (4, TORSION, "torsion")]
    # a point without a reference record: the channel has none
    other = prepare(scan, {**META, "channels": [BY_POINT[0], {"point": OTHER, "role": "other"}]})
    assert other.channels[1].record.number == 7 and other.channels[1].reference is None


@pytest.mark.parametrize("mapping, field, words", [
    ([{"record": 2, "role": "lateral", "position": 0.08}], "channels[0].record", "reference time record"),
    ([BY_POINT[0], {"record": 6, "role": "torsion", "position": 0.05}], "channels[1].record", "spectrum"),
    ([BY_POINT[0], {"point": 9, "role": "torsion", "position": 0.05}], "channels[1].point", "no scan point 9"),
    ([BY_POINT[0], {"point": TORSION, "record": 4, "role": "other"}], "channels[1]", "one of the two"),
])
def test_reference_spectrum_or_missing_point_is_refused_naming_the_field_and_nothing_is_stored(
        engine, scan, mapping, field, words):
    before = row_counts(engine)
    with pytest.raises(InvalidMetadataError) as exc:
        ingest(engine, scan, {**META, "channels": mapping})
    assert exc.value.field == field and words in str(exc.value), str(exc.value)
    assert row_counts(engine) == before


def test_head_frame_geometry_is_not_mapped_by_the_rule(engine, scan):
    before = row_counts(engine)
    with pytest.raises(InvalidMetadataError) as exc:
        ingest(engine, scan, META)
    msg = str(exc.value)
    assert (exc.value.code, exc.value.field) == ("geometry_frame", "channels")
    assert "scanning head" in msg and "clamp frame" in msg and "channels" in msg
    assert f"point {LATERAL} = record 1" in msg and f"point {OTHER} = record 7" in msg
    assert row_counts(engine) == before


# -------------------------------------------------------------------------------- bench properties


def _gear_with_bench(tmp_path: Path, **keys: float) -> Path:
    gear = load_gear("bench-uav")
    text = re.sub(r"(?m)^\[bench\][^\n]*\n", lambda m: m.group(0) + "".join(f"{k} = {v}\n" for k, v in keys.items()),
                  gear.text, count=1)
    path = tmp_path / "bench-lab.toml"
    path.write_text(text)
    return path


def test_bench_properties_resolve_run_then_gear_then_setting(tmp_path):
    gear_path = _gear_with_bench(tmp_path, rim_radius=0.45, mains_frequency=60.0)
    base = {"strut_outer_length": L1, "speed": SPEED}
    on_60 = Settings(mains_frequency=60.0)
    plain = validate_metadata(RunMetadata(gear="bench-uav", **base), settings=on_60)
    assert (plain.rim_radius, plain.mains_frequency) == (None, 60.0)
    assert plain.bench_sources == {"rim_radius": None, "mains_frequency": "setting"}
    assert validate_metadata(RunMetadata(gear="bench-uav", **base), settings=Settings()).mains_frequency == 50.0
    from_gear = validate_metadata(RunMetadata(gear=str(gear_path), **base), settings=Settings())
    assert (from_gear.rim_radius, from_gear.mains_frequency) == (0.45, 60.0)
    assert {"rim_radius", "mains_frequency"} <= set(from_gear.defaults)
    given = validate_metadata(RunMetadata(gear=str(gear_path), rim_radius=0.3, mains_frequency=50, **base))
    assert (given.rim_radius, given.mains_frequency) == (0.3, 50.0)
    assert given.bench_sources == {"rim_radius": "run", "mains_frequency": "run"}
    with pytest.raises(InvalidMetadataError) as exc:
        RunMetadata(gear="bench-uav", rim_radius=8.0, **base)
    assert exc.value.field == "rim_radius"
    with pytest.raises(GearFileError, match="rim_radius"):
        load_gear(_gear_with_bench(tmp_path, rim_radius=0.01))
    assert load_gear("bench-uav").bench.get("rim_radius") is None  # the bundled gear files are unchanged


def test_bench_properties_are_stored_with_the_run(engine, scan):
    result = ingest(engine, scan, {**META, "channels": BY_POINT, "rim_radius": RIM, "mains_frequency": 60})
    assert (result.summary["rim_radius"], result.summary["mains_frequency"]) == (RIM, 60.0)
    other = ingest(engine, scan, {**META, "channels": BY_POINT})
    assert other.created and other.run_id != result.run_id  # stated properties are part of the run's identity
    assert (other.summary["rim_radius"], other.summary["mains_frequency"]) == (None, 50.0)


# ------------------------------------------------------------------------------------------- CLI


def test_cli_lists_the_records_and_ingests_by_point(tmp_path, scan):
    from typer.testing import CliRunner

    from service.cli import app

    url = ["--url", f"sqlite:///{tmp_path / 'cli.db'}"]
    out = CliRunner().invoke(app, ["ingest", str(scan), "--list"])
    assert out.exit_code == 0, out.output
    assert "reference time record" in out.stdout and "Vib  AP Velocity^2" in out.stdout and "p1:lateral" in out.stdout
    base = ["ingest", str(scan), "--gear", "bench-uav", "--strut-outer-length", str(L1), "--speed", str(SPEED)]
    bad = CliRunner().invoke(app, [*base, "--channel", "2:lateral:0.08", *url])
    assert bad.exit_code != 0 and "channels[0].record" in str(bad.exception) + bad.output
    ok = CliRunner().invoke(app, [*base, "--channel", f"p{LATERAL}:lateral:0.08", "--channel",
                                  f"p{TORSION}:torsion:0.05", "--rim-radius", "0.3", "--json", *url])
    assert ok.exit_code == 0, (ok.output, ok.exception)
    body = json.loads(ok.stdout)
    assert [c["record"] for c in body["channels"]] == [1, 4] and body["rim_radius"] == 0.3


def test_text_file_has_no_points(tmp_path):
    from tests.service.records import write_csv

    path = write_csv(tmp_path / "r.csv", velocity(1, FS, DURATION), FS)
    with pytest.raises(IngestError) as exc:
        prepare(path, {**META, "channels": [{"point": 1, "role": "lateral", "position": 0.08}]})
    assert exc.value.field == "channels[0].point"


def test_scan_set_in_the_psv_layout_maps_by_point_from_its_manifest(tmp_path):
    from service.bench_data import write_scan_dataset
    from service.ingest.manifest import _manifest_channels

    manifest = write_scan_dataset(tmp_path, duration=2.0, fs=500, layout="psv")
    entry = manifest["runs"][0]
    infos = list_records(tmp_path / entry["file"])
    assert [i.kind for i in infos] == ["response", "reference", "spectrum"] * 2
    assert [c["point"] for c in entry["channels"]] == [1, 2]
    assert _manifest_channels(tmp_path / entry["file"], entry["channels"]) == [
        {"record": 1, "role": "lateral", "position": 0.08}, {"record": 4, "role": "torsion", "position": 0.05}]

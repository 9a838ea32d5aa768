"""REST API of PSV scan exports: ``POST /runs/inspect`` lists a file's records (nothing stored), ``POST /runs``
maps channels by scan point, and refuses a reference record, a spectrum or a point the file lacks with 422
naming the field, storing nothing."""

from __future__ import annotations

import json

import pytest

from service.bench_data import ScanPoint, tacho_signal, write_psv_scan
from tests.service.api_support import auth
from tests.service.conftest import row_counts
from tests.service.records import velocity

RUNS = "/api/v1/runs"
FS = 1000.0
META = {"gear": "bench-uav", "strut_outer_length": "0.17", "speed": "10"}


@pytest.fixture(scope="module")
def psv(tmp_path_factory):
    """Two scan points (4 and 9), each with a velocity record, a tacho and an auto-power spectrum."""
    n = int(35 * FS)
    tacho = tacho_signal(n, FS, 5.3)
    path = tmp_path_factory.mktemp("psv") / "scan.uff"
    write_psv_scan(path, [ScanPoint(4, velocity(1, FS, 35.0), tacho), ScanPoint(9, velocity(2, FS, 35.0), tacho)],
                   FS, trace_lines=False)
    return path


def _post(client, url, key, path, data):
    with open(path, "rb") as fh:
        return client.post(url, files={"file": (path.name, fh)}, data=data, headers=auth(key))


def test_inspect_lists_the_records_and_stores_nothing(client, keys, engine, psv):
    before = row_counts(engine)
    r = _post(client, f"{RUNS}/inspect", keys["uploader"], psv, {})
    assert r.status_code == 200, r.text
    body = r.json()
    assert (body["format"], body["n_records"], body["points"], body["geometry"]) == ("uff", 6, [4, 9],
                                                                                    "scanning_head")
    assert [(x["record"], x["point"], x["kind"], x["vibration"]) for x in body["records"]] == [
        (1, 4, "response", True), (2, 4, "reference", False), (3, 4, "spectrum", False),
        (4, 9, "response", True), (5, 9, "reference", False), (6, 9, "spectrum", False)]
    assert body["records"][0]["label"] == "Vib  Velocity" and body["records"][0]["reference_record"] == 2
    assert body["records"][0]["role"] is None and body["rule"] is None  # head frame: the rule does not apply
    assert row_counts(engine) == before
    assert _post(client, f"{RUNS}/inspect", keys["reader"], psv, {}).status_code == 403
    bad = _post(client, f"{RUNS}/inspect", keys["uploader"], psv, {"speed": "3"})
    assert bad.status_code == 422 and bad.json()["error"]["field"] == "speed"


def test_upload_by_point(client, keys, psv):
    mapping = [{"point": 4, "role": "lateral", "position": 0.08}, {"point": 9, "role": "torsion", "position": 0.05}]
    r = _post(client, RUNS, keys["uploader"], psv, {**META, "channels": json.dumps(mapping)})
    assert r.status_code == 201, r.text
    got = client.get(f"{RUNS}/{r.json()['run_id']}", headers=auth(keys["reader"])).json()
    assert [(c["record"], c["node"], c["role"], c["position"]) for c in got["channels"]] == [
        (1, 4, "lateral", 0.08), (4, 9, "torsion", 0.05)]
    assert got["mains_frequency"] == 50.0 and got["rim_radius"] is None


@pytest.mark.parametrize("mapping, field", [
    ([{"record": 2, "role": "lateral", "position": 0.08}], "channels[0].record"),
    ([{"point": 4, "role": "lateral", "position": 0.08}, {"record": 3, "role": "other"}], "channels[1].record"),
    ([{"point": 4, "role": "lateral", "position": 0.08}, {"point": 7, "role": "other"}], "channels[1].point"),
    (None, "channels"),  # no mapping: the geometry is in the scanning head's frame
])
def test_upload_refusals_name_the_field_and_store_nothing(client, keys, engine, psv, mapping, field):
    data = {**META, **({"channels": json.dumps(mapping)} if mapping else {})}
    r = _post(client, RUNS, keys["uploader"], psv, data)
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == field, r.text
    stored = row_counts(engine)  # the bundled gear is registered on first use; no run, sample or feature row
    assert {k: v for k, v in stored.items() if k != "gears"} == dict.fromkeys(stored.keys() - {"gears"}, 0)


def test_a_tacho_without_pulses_is_refused_naming_its_channel_and_nothing_is_stored(client, keys, engine, tmp_path):
    """The flywheel speed is read from a scan point's tacho reference; a reference that holds no
    once-per-revolution pulses (a disconnected or noise-only channel) is a 422 naming that channel."""
    import numpy as np

    n = int(35 * FS)
    noise = 0.01 * np.random.default_rng(3).standard_normal(n)
    path = tmp_path / "dead-tacho.uff"
    write_psv_scan(path, [ScanPoint(4, velocity(1, FS, 35.0), tacho_signal(n, FS, 5.3)),
                          ScanPoint(9, velocity(2, FS, 35.0), noise)], FS, trace_lines=False)
    mapping = [{"point": 4, "role": "lateral", "position": 0.08}, {"point": 9, "role": "torsion", "position": 0.05}]
    r = _post(client, RUNS, keys["uploader"], path, {**META, "channels": json.dumps(mapping)})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == "channels[1].reference" and "no pulses" in err["message"], err
    stored = row_counts(engine)
    assert {k: v for k, v in stored.items() if k != "gears"} == dict.fromkeys(stored.keys() - {"gears"}, 0)


def test_the_lines_taken_out_are_stored_and_served_with_the_channel(client, keys, tmp_path):
    """A rotation order and the mains line in a scan point's record are taken out before its features are
    read; the channel's features in the API list them (frequency, amplitude, source) and the tacho reading."""
    import numpy as np

    n = int(35 * FS)
    t = np.arange(n) / FS
    rev = 10.0 / (2 * np.pi * 0.3)  # flywheel revolutions per second at 10 m/s on a 0.3 m rim
    x = velocity(1, FS, 35.0) + 5e-5 * np.cos(2 * np.pi * 3 * rev * t) + 3e-5 * np.cos(2 * np.pi * 50.0 * t)
    path = tmp_path / "lines.uff"
    write_psv_scan(path, [ScanPoint(4, x, tacho_signal(n, FS, rev))], FS, trace_lines=False)
    r = _post(client, RUNS, keys["uploader"], path, {**META, "rim_radius": "0.3",
                                                     "channels": json.dumps([{"point": 4, "role": "lateral",
                                                                              "position": 0.08}])})
    assert r.status_code == 201, r.text
    got = client.get(f"{RUNS}/{r.json()['run_id']}", headers=auth(keys["reader"])).json()
    cond = got["channels"][0]["features"]["conditioning"]
    lines = {ln["source"]: ln for ln in cond["lines"]}
    assert lines["rim k=3"]["frequency_hz"] == pytest.approx(3 * rev, abs=0.01)
    assert lines["rim k=3"]["amplitude"] == pytest.approx(5e-5, rel=0.05)
    assert lines["mains k=1"]["frequency_hz"] == pytest.approx(50.0, abs=0.01)
    assert cond["tacho"]["speed"] == pytest.approx(10.0, rel=1e-3)
    spec = client.get(f"{RUNS}/{r.json()['run_id']}/channels/1/spectrum", headers=auth(keys["reader"])).json()
    assert spec["channel"]["features"]["conditioning"]["lines"] == cond["lines"]


@pytest.mark.parametrize("radius", [60.0, 1e300])
def test_a_torsion_spot_off_the_gear_is_refused_and_nothing_is_stored(client, keys, engine, psv, radius):
    """A torsion radius of 60 m on a gear whose wheel track is 0.15 m (or 1e300 m) is a unit or typing error:
    once stored it would corrupt every later calibration of the gear, so the upload is refused."""
    mapping = [{"point": 4, "role": "lateral", "position": 0.08}, {"point": 9, "role": "torsion", "position": radius}]
    r = _post(client, RUNS, keys["uploader"], psv, {**META, "channels": json.dumps(mapping)})
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == "channels[1].position", r.text
    stored = row_counts(engine)
    assert {k: v for k, v in stored.items() if k != "gears"} == dict.fromkeys(stored.keys() - {"gears"}, 0)

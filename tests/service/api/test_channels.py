"""REST API of multi-channel runs, SQLite and PostgreSQL: upload with a ``channels`` mapping,
``GET /runs/{id}`` lists the channels and their features, a spectrum and the raw samples per channel (JSON and PNG;
CSV and .npy), refusals."""

from __future__ import annotations

import io
import json
from pathlib import Path

import numpy as np

from tests.service.api_support import auth
from tests.service.conftest import row_counts
from tests.service.records import FS, dataset, velocity, write_uff

RUNS = "/api/v1/runs"
SCAN = Path(__file__).resolve().parents[3] / "data" / "bench" / "scan" / "H1-V05.uff"
META = {"gear": "bench-uav", "strut_outer_length": "0.17", "speed": "5"}
MAPPING = [{"record": 1, "role": "lateral", "position": 0.08}, {"record": 2, "role": "torsion", "position": 0.05}]


def _upload(client, key, meta):
    with open(SCAN, "rb") as fh:
        return client.post(RUNS, files={"file": (SCAN.name, fh)}, data=meta, headers=auth(key))


def test_upload_with_channels_lists_them_and_serves_a_spectrum_per_channel(client, keys, engine):
    r = _upload(client, keys["uploader"], {**META, "channels": json.dumps(MAPPING)})
    assert r.status_code == 201, r.text
    body = r.json()
    assert body["channel_rule"] == "explicit"
    lateral, torsion = body["channels"]
    assert (lateral["role"], lateral["position"], lateral["primary"]) == ("lateral", 0.08, True)
    assert (torsion["role"], torsion["position"], torsion["primary"]) == ("torsion", 0.05, False)
    assert lateral["features"]["main"]["frequency_hz"] == body["features"]["frequency_hz"]
    assert lateral["features"]["bending"]["available"] and torsion["features"]["bending"] is None
    got = client.get(f"{RUNS}/{body['run_id']}", headers=auth(keys["reader"]))
    assert got.status_code == 200 and got.json()["channels"] == body["channels"]

    spec = client.get(f"{RUNS}/{body['run_id']}/channels/1/spectrum", headers=auth(keys["reader"]))
    assert spec.status_code == 200, spec.text
    s = spec.json()
    assert s["channel"]["number"] == 1 and len(s["psd"]["frequency"]) == len(s["psd"]["psd"]) > 100
    fb = lateral["features"]["bending"]["frequency_hz"]
    f, p = s["bending_psd"]["frequency"], s["bending_psd"]["psd"]
    assert abs(f[max(range(len(p)), key=p.__getitem__)] - fb) < 5.0  # the stored f_b is the PSD's peak
    t = client.get(f"{RUNS}/{body['run_id']}/channels/2/spectrum", headers=auth(keys["reader"])).json()
    assert t["bending_psd"] is None and t["channel"]["role"] == "torsion"
    png = client.get(f"{RUNS}/{body['run_id']}/channels/1/spectrum?format=png", headers=auth(keys["reader"]))
    assert png.status_code == 200 and png.headers["content-type"] == "image/png" and png.content[:4] == b"\x89PNG"
    missing = client.get(f"{RUNS}/{body['run_id']}/channels/3/spectrum", headers=auth(keys["reader"]))
    assert missing.status_code == 404 and missing.json()["error"]["field"] == "number"


def test_upload_by_geometry_states_the_rule(client, keys):
    r = _upload(client, keys["uploader"], META)
    assert r.status_code == 201, r.text
    body = r.json()
    assert "geometry" in body["channel_rule"] and [c["role"] for c in body["channels"]] == ["lateral", "torsion"]


def test_bad_mapping_is_refused_naming_the_field_and_nothing_stored(client, keys, engine):
    from service.gears import register_bundled

    register_bundled(engine)  # as `serve` does: the bundled gear is registered before any upload
    before = row_counts(engine)
    bad = [{"record": 1, "role": "lateral", "position": 0.08}, {"record": 1, "role": "torsion", "position": 0.05}]
    r = _upload(client, keys["uploader"], {**META, "channels": json.dumps(bad)})
    assert r.status_code == 422 and r.json()["error"]["field"] == "channels[1].record", r.text
    r = _upload(client, keys["uploader"], {**META, "channels": "[{\"record\": 1, \"role\": \"sideways\"}]"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "channels[0].role", r.text
    r = _upload(client, keys["uploader"], {**META, "channels": "not json"})
    assert r.status_code == 422 and r.json()["error"]["field"] == "channels", r.text
    assert row_counts(engine) == before


# ------------------------------------------------------------------------------------------- samples

#: A scan file's records: lateral [m/s], torsion [mm/s], other [µm/s] (distinct signals, so a mix-up shows).
SCAN_RECORDS = [(velocity(1), "m/s"), (velocity(2, f0=11.0) * 1e3, "mm/s"), (velocity(3, f0=9.0) * 1e6, "µm/s")]
SCAN3_MAPPING = [*MAPPING, {"record": 3, "role": "other"}]


def _samples(client, key, rid, number=None, fmt="csv"):
    path = f"{RUNS}/{rid}/samples" if number is None else f"{RUNS}/{rid}/channels/{number}/samples"
    r = client.get(path, params={"format": fmt}, headers=auth(key))
    assert r.status_code == 200, r.text
    return r


def test_every_channel_downloads_its_own_samples_exactly(client, keys, tmp_path):
    path = write_uff(tmp_path / "scan3.uff", [dataset(data, node=i, unit=unit)
                                              for i, (data, unit) in enumerate(SCAN_RECORDS, start=1)])
    with open(path, "rb") as fh:
        r = client.post(RUNS, files={"file": (path.name, fh)}, data={**META, "channels": json.dumps(SCAN3_MAPPING)},
                        headers=auth(keys["uploader"]))
    assert r.status_code == 201, r.text
    run = r.json()
    rid, reader = run["run_id"], keys["reader"]
    assert [c["number"] for c in run["channels"]] == [1, 2, 3] and run["channels"][0]["primary"]
    for ch, (data, unit) in zip(run["channels"], SCAN_RECORDS, strict=True):
        n = ch["number"]
        assert ch["unit"] == unit
        csv = _samples(client, reader, rid, n)
        assert csv.headers["content-type"].startswith("text/csv")
        ascii_unit = unit.replace("µ", "u")     # headers carry ASCII: µm/s as um/s
        assert f'filename="run-{rid}-channel-{n}-samples-{ascii_unit.replace("/", "_")}.csv"' \
            in csv.headers["content-disposition"]
        header, _, _ = csv.text.partition("\n")
        assert header == f"time [s],{ch['quantity']} [{unit}]"
        table = np.loadtxt(io.StringIO(csv.text), delimiter=",", skiprows=1)
        assert np.array_equal(table[:, 1], data)  # repr values: exact
        assert np.allclose(table[:, 0], np.arange(data.size) / FS, rtol=0, atol=1e-9)
        npy = _samples(client, reader, rid, n, "npy")
        assert npy.headers["content-type"] == "application/octet-stream"
        assert f'filename="run-{rid}-channel-{n}-samples.npy"' in npy.headers["content-disposition"]
        assert npy.headers["x-sample-unit"] == ascii_unit and int(npy.headers["content-length"]) == len(npy.content)
        arr = np.load(io.BytesIO(npy.content), allow_pickle=False)
        assert arr.dtype == np.float64 and np.array_equal(arr, data)
        if ch["primary"]:  # the primary channel's samples are the run's: the same bytes
            assert csv.content == _samples(client, reader, rid).content
            assert npy.content == _samples(client, reader, rid, fmt="npy").content


def test_a_missing_channel_or_run_is_404_naming_the_field(client, keys):
    r = _upload(client, keys["uploader"], {**META, "channels": json.dumps(MAPPING)})
    rid = r.json()["run_id"]
    for fmt in ("csv", "npy"):
        missing = client.get(f"{RUNS}/{rid}/channels/3/samples", params={"format": fmt}, headers=auth(keys["reader"]))
        assert missing.status_code == 404, missing.text
        assert missing.json()["error"] == {"code": "not_found", "field": "number",
                                           "message": f"run {rid} has no channel 3 (it has 2)"}
    gone = client.get(f"{RUNS}/{rid + 1}/channels/1/samples", headers=auth(keys["reader"]))
    assert gone.status_code == 404 and gone.json()["error"]["field"] == "run_id"
    assert client.get(f"{RUNS}/{rid}/channels/0/samples", headers=auth(keys["reader"])).status_code == 422


def test_single_channel_run_channel_1_is_the_run_download(client, keys, records):
    with open(records.uff58b(), "rb") as fh:
        r = client.post(RUNS, files={"file": ("run.uff", fh)}, data=META, headers=auth(keys["uploader"]))
    assert r.status_code == 201, r.text
    rid, reader = r.json()["run_id"], keys["reader"]
    for fmt in ("csv", "npy"):
        channel, whole = _samples(client, reader, rid, 1, fmt), _samples(client, reader, rid, fmt=fmt)
        assert channel.content == whole.content and channel.headers["content-type"] == whole.headers["content-type"]
    assert np.array_equal(np.load(io.BytesIO(channel.content)), records.samples)

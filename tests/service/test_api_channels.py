"""REST API of multi-channel runs (issue 10 item 7), SQLite and PostgreSQL: upload with a ``channels`` mapping,
``GET /runs/{id}`` lists the channels and their features, a spectrum per channel (JSON and PNG), refusals."""

from __future__ import annotations

import json
from pathlib import Path

from tests.service.api_support import auth
from tests.service.conftest import row_counts

pytest_plugins = ["tests.service.conftest_api"]

RUNS = "/api/v1/runs"
SCAN = Path(__file__).resolve().parents[2] / "data" / "bench" / "scan" / "H1-V05.uff"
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

"""Predictions and stability maps over the API, on SQLite and PostgreSQL, against a stored calibration: the answer
names its calibration, carries std and 95 % intervals, equals :func:`calibration.predict.predict` called
directly, is cached, and 404s without a calibration; the map's JSON shape, its band and its pictures."""

from __future__ import annotations

import math
import time

import pytest
from fastapi.testclient import TestClient

from calibration.predict import Condition, predict
from service import tables
from service.app import create_app
from service.calibrations import gear_of_row, get_calibration, result_of_row
from service.db import make_engine, session_scope
from tests.service.jobs_support import fast_settings

pytest_plugins = ["tests.service.conftest_jobs"]

#: A condition with a critical speed in its search range (V = 30 m/s -> 7.5-120 m/s).
SHIMMY = {"strut_outer_length": 0.2, "speed": 30.0, "load": 200.0}


@pytest.fixture(scope="module")
def client(calibrated):
    engine = make_engine(calibrated.url)
    app = create_app(fast_settings(calibrated.url, max_batch_predictions=3, latest_calibration_ttl_s=5.0,
                                   map_band_samples=8), engine=engine)
    with TestClient(app) as c:
        yield c
    engine.dispose()


def _direct(url: str, cid: int, condition: Condition, **kw) -> dict:
    engine = make_engine(url)
    try:
        with session_scope(engine) as s:
            row = get_calibration(s, cid)
            cal, gear = result_of_row(row), gear_of_row(s.get(tables.Gear, row.gear_id))
    finally:
        engine.dispose()
    return predict(gear, cal, condition, **kw)


def _close(a, b, path="") -> None:
    """Equal JSON trees, floats to 1e-9 relative (the API's JSON round trip)."""
    if isinstance(a, dict):
        assert set(a) == set(b), path
        for k in a:
            _close(a[k], b[k], f"{path}.{k}")
    elif isinstance(a, list | tuple):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            _close(x, y, f"{path}[{i}]")
    elif isinstance(a, float) or isinstance(b, float):
        if a is None or b is None or (isinstance(b, float) and not math.isfinite(b)):
            assert a is None and (b is None or not math.isfinite(b)), path
        else:
            assert a == pytest.approx(b, rel=1e-9, abs=1e-15), path
    else:
        assert a == b, path


def test_prediction_names_its_calibration_and_equals_predict(client, calibrated):
    r = client.get("/api/v1/predictions", params={"gear": "bench-uav", **SHIMMY})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["calibration_id"] == calibrated.calibration_id and out["gear"] == "bench-uav"
    assert out["condition"] == {"strut_outer_length": 0.2, "speed": 30.0, "load": 200.0, "p_L": 1.0, "p_R": 1.0}
    assert isinstance(out["stable"], bool) and 0.0 <= out["probability_stable"] <= 1.0
    assert out["modes"] and {"frequency_hz", "damping_ratio", "label"} <= set(out["modes"][0])
    assert out["critical_speeds"], out
    for c in out["critical_speeds"]:
        assert c["std"] > 0 and c["ci95"][0] < c["speed"] < c["ci95"][1] and c["label"] in ("torsional", "lateral")
    p = out["predicted"]
    assert p["frequency_hz"] > 0 and p["frequency_std"] > 0 and p["amplitude"] > 0 and p["amplitude_std"] > 0
    direct = _direct(calibrated.url, calibrated.calibration_id, Condition(0.2, 30.0, 200.0))
    _close({k: v for k, v in out.items() if k not in ("calibration_id", "gear", "variant", "condition")}, direct)
    # by id, and the other uncertainty
    by_id = client.get("/api/v1/predictions", params={"gear": "bench-uav", "calibration": calibrated.calibration_id,
                                                      **SHIMMY}).json()
    assert by_id == out


def test_repeated_prediction_is_served_from_the_cache(client, calibrated):
    params = {"gear": "bench-uav", "strut_outer_length": 0.125, "speed": 12.0}
    t0 = time.perf_counter()
    first = client.get("/api/v1/predictions", params=params)
    cold = time.perf_counter() - t0
    store = client.app.state.calibration_store
    hits = store.predictions.hits
    t0 = time.perf_counter()
    for _ in range(20):
        again = client.get("/api/v1/predictions", params={**params, "strut_outer_length": 0.1250000001})  # same rounded
    warm = (time.perf_counter() - t0) / 20
    assert again.content == first.content and store.predictions.hits >= hits + 20
    assert warm < max(0.02, cold / 5), (cold, warm)
    direct = _direct(calibrated.url, calibrated.calibration_id, Condition(0.125, 12.0))
    assert first.json()["stable"] == direct["stable"]


def test_batch_predictions(client, calibrated):
    conds = [{"strut_outer_length": 0.125, "speed": 12.0}, {**SHIMMY}, {"strut_outer_length": 0.15, "speed": 8.0,
                                                                   "speed_min": 2.0, "speed_max": 40.0}]
    r = client.post("/api/v1/predictions", json={"gear": "bench-uav", "conditions": conds})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["calibration_id"] == calibrated.calibration_id and len(out["items"]) == 3
    assert all(i["calibration_id"] == calibrated.calibration_id for i in out["items"])
    single = client.get("/api/v1/predictions", params={"gear": "bench-uav", **SHIMMY}).json()
    assert out["items"][1] == single
    assert out["items"][2]["speed_range"] == [2.0, 40.0]
    r = client.post("/api/v1/predictions", json={"gear": "bench-uav", "conditions": conds + conds[:1]})
    assert r.status_code == 422 and r.json()["error"]["field"] == "conditions"
    r = client.post("/api/v1/predictions",
                    json={"gear": "bench-uav", "conditions": [{"strut_outer_length": -1, "speed": 1}]})
    assert r.status_code == 422 and r.json()["error"]["field"].startswith("conditions.0")


def test_prediction_errors(client, calibrated):
    get = client.get
    r = get("/api/v1/predictions", params={"gear": "paper-nlg", "strut_outer_length": 1.6, "speed": 50})
    assert r.status_code == 404 and r.json()["error"]["code"] == "no_calibration"
    assert "no succeeded calibration" in r.json()["error"]["message"]
    r = get("/api/v1/predictions",
            params={"gear": "bench-uav", "strut_outer_length": 0.1, "speed": 5, "calibration": 9999})
    assert r.status_code == 404
    r = client.post("/api/v1/predictions",
                    json={"gear": "nope", "conditions": [{"strut_outer_length": 0.1, "speed": 5}]})
    assert r.status_code == 404
    for params, field in (({"strut_outer_length": 0, "speed": 5}, "strut_outer_length"),
                          ({"strut_length": 0, "speed": 5}, "strut_length"),  # the deprecated alias, named as sent
                          ({"strut_outer_length": 0.1, "speed": 5, "pressure": 3.5}, "pressure"),
                          ({"strut_outer_length": 0.1}, "speed"),
                          ({"strut_outer_length": 0.1, "speed": 5, "speed_min": 3}, "speed_min"),
                          ({"strut_outer_length": 0.1, "speed": 5, "calibration": "newest"}, "calibration"),
                          ({"strut_outer_length": 0.1, "speed": "inf"}, "speed")):
        r = get("/api/v1/predictions", params={"gear": "bench-uav", **params})
        assert r.status_code == 422 and r.json()["error"]["field"] == field, (params, r.text)
    repeated = [("gear", "bench-uav"), ("strut_outer_length", "0.1"), ("strut_outer_length", "0.2"), ("speed", "5")]
    r = get("/api/v1/predictions", params=repeated)
    assert r.status_code == 422 and r.json()["error"]["field"] == "strut_outer_length", r.text


def test_deprecated_strut_length_alias_still_predicts(client, calibrated):
    new = client.get("/api/v1/predictions", params={"gear": "bench-uav", "strut_outer_length": 0.1, "speed": 5})
    old = client.get("/api/v1/predictions", params={"gear": "bench-uav", "strut_length": 0.1, "speed": 5})
    assert new.status_code == old.status_code == 200 and new.json() == old.json()


def test_schema_bounds_are_the_validation_bounds(client):
    params = {p["name"]: p["schema"] for p in client.get("/openapi.json").json()["paths"]["/api/v1/predictions"]
              ["get"]["parameters"]}
    top = params["pressure"]["anyOf"][0]["exclusiveMaximum"]
    ok = client.get("/api/v1/predictions", params={"gear": "bench-uav", "strut_outer_length": 0.1, "speed": 5,
                                                   "pressure": top})
    assert ok.status_code == 422 and ok.json()["error"]["field"] == "pressure"


def test_prediction_needs_a_succeeded_calibration(client, calibrated):
    from service.calibrations import CalibrationRequest, run_calibration

    engine = make_engine(calibrated.url)
    try:
        failed = run_calibration(engine, CalibrationRequest(gear="bench-uav", runs=[1], vary=("k_lambda", "c_theta")))
    finally:
        engine.dispose()
    r = client.get("/api/v1/predictions", params={"gear": "bench-uav", "strut_outer_length": 0.1, "speed": 5,
                                                  "calibration": failed})
    assert r.status_code == 422 and r.json()["error"]["code"] == "calibration_not_succeeded"
    latest = client.get("/api/v1/predictions",
                        params={"gear": "bench-uav", "strut_outer_length": 0.1, "speed": 5}).json()
    assert latest["calibration_id"] == calibrated.calibration_id  # latest = newest *succeeded*


def test_stability_map_json_with_band(client, calibrated):
    params = {"gear": "bench-uav", "x": "speed:1:60", "y": "load:10:400", "nx": 31, "ny": 21}
    r = client.get("/api/v1/stability-map", params=params)
    assert r.status_code == 200, r.text
    m = r.json()
    assert m["calibration_id"] == calibrated.calibration_id and set(m["coefficients"]) >= {"k_lambda", "c_theta"}
    assert m["x"]["name"] == "speed" and len(m["x"]["values"]) == 31 and m["y"]["name"] == "load"
    assert len(m["classification"]) == 21 and len(m["classification"][0]) == 31
    assert 0 < m["fractions"]["stable"] < 1 and m["curves"]
    band = m["band"]
    assert band["along"] == "speed" and band["across"] == "load" and band["samples"] == 8
    assert band["boundaries"]
    b0 = band["boundaries"][0]
    rows = [i for i, (lo, hi) in enumerate(zip(b0["lo"], b0["hi"], strict=True)) if lo is not None]
    assert rows
    for i in rows:
        assert b0["lo"][i] <= b0["hi"][i] and b0["n"][i] > 0
    nominal = client.get("/api/v1/stability-map", params={**params, "calibration": "none"}).json()
    assert nominal["calibration_id"] is None and nominal["band"] is None and nominal["coefficients"] == "nominal"


def test_stability_map_pictures_and_errors(client):
    base = {"gear": "bench-uav", "x": "speed:1:60", "y": "pressure:0.4:1.4", "nx": 21, "ny": 15}
    png = client.get("/api/v1/stability-map", params={**base, "format": "png"})
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    svg = client.get("/api/v1/stability-map", params={**base, "format": "svg"})
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml") and b"<svg" in svg.content
    default = client.get("/api/v1/stability-map", params={"gear": "bench-uav", "nx": 11, "ny": 11}).json()
    assert default["x"]["name"] == "speed" and default["y"]["name"] == "strut_outer_length"
    for params, field in (({"nx": 300, "ny": 300}, "nx"), ({"x": "speed:5"}, "x"), ({"x": "speed:9:5"}, "x"),
                          ({"y": "bogus:1:2"}, "y"), ({"y": "speed:1:3"}, "y"), ({"speed": 5}, "speed"),
                          ({"calibration": "first"}, "calibration")):
        r = client.get("/api/v1/stability-map", params={**base, **params})
        assert r.status_code == 422 and r.json()["error"]["field"] == field, (params, r.text)
    assert client.get("/api/v1/stability-map", params={**base, "gear": "no-such"}).status_code == 404
    assert client.get("/api/v1/ping").json() == {"ok": True}

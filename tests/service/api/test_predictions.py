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

#: A condition with a critical speed in its search range (V = 30 m/s -> 7.5-120 m/s); outside the bench gear's
#: envelope (L1 0.11-0.17 m, V 5-20 m/s), so asked for with extrapolate=true.
SHIMMY = {"strut_outer_length": 0.2, "speed": 30.0, "load": 200.0}
EXTRA = {"extrapolate": "true"}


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
    r = client.get("/api/v1/predictions", params={"gear": "bench-uav", **SHIMMY, **EXTRA})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["calibration_id"] == calibrated.calibration_id and out["gear"] == "bench-uav"
    assert out["gear_version"] == 1 and out["extrapolated"] is True and out["calibration"] == str(out["calibration_id"])
    assert out["condition"] == {"strut_outer_length": 0.2, "speed": 30.0, "load": 200.0, "p_L": 1.0, "p_R": 1.0}
    assert isinstance(out["stable"], bool) and 0.0 <= out["probability_stable"] <= 1.0
    assert out["modes"] and {"frequency_hz", "damping_ratio", "label"} <= set(out["modes"][0])
    assert out["critical_speeds"], out
    for c in out["critical_speeds"]:
        assert c["std"] > 0 and c["ci95"][0] < c["speed"] < c["ci95"][1] and c["label"] in ("torsional", "lateral")
    p = out["predicted"]
    assert p["frequency_hz"] > 0 and p["frequency_std"] > 0 and p["amplitude"] > 0 and p["amplitude_std"] > 0
    direct = _direct(calibrated.url, calibrated.calibration_id, Condition(0.2, 30.0, 200.0))
    _close({k: v for k, v in out.items() if k not in ("calibration_id", "calibration", "gear", "gear_version",
                                                        "extrapolated", "variant", "condition")}, direct)
    # by id
    by_id = client.get("/api/v1/predictions", params={"gear": "bench-uav", "calibration": calibrated.calibration_id,
                                                      **SHIMMY, **EXTRA}).json()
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
    r = client.post("/api/v1/predictions", json={"gear": "bench-uav", "conditions": conds, "extrapolate": True})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["calibration_id"] == calibrated.calibration_id and len(out["items"]) == 3
    assert all(i["calibration_id"] == calibrated.calibration_id for i in out["items"])
    single = client.get("/api/v1/predictions", params={"gear": "bench-uav", **SHIMMY, **EXTRA}).json()
    assert out["items"][1] == single and [i["extrapolated"] for i in out["items"]] == [False, True, False]
    assert out["items"][2]["speed_range"] == [2.0, 40.0]
    r = client.post("/api/v1/predictions", json={"gear": "bench-uav", "conditions": conds})  # SHIMMY is outside
    assert r.status_code == 422 and r.json()["error"]["code"] == "outside_envelope", r.text
    assert r.json()["error"]["field"] == "conditions.1.strut_outer_length"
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
                          ({"l1": 0, "speed": 5}, "l1"),  # an alias, named as sent
                          ({"strut_outer_length": 0.1, "speed": 5, "pressure": 3.6}, "pressure"),  # over 3.5 x rated
                          ({"strut_outer_length": 0.1}, "speed"),
                          ({"strut_outer_length": 0.1, "speed": 5, "speed_min": 3}, "speed_min"),
                          ({"strut_outer_length": 0.1, "speed": 5, "calibration": "newest"}, "calibration"),
                          ({"strut_outer_length": 0.1, "speed": "inf"}, "speed")):
        r = get("/api/v1/predictions", params={"gear": "bench-uav", **params})
        assert r.status_code == 422 and r.json()["error"]["field"] == field, (params, r.text)
    repeated = [("gear", "bench-uav"), ("strut_outer_length", "0.1"), ("strut_outer_length", "0.2"), ("speed", "5")]
    r = get("/api/v1/predictions", params=repeated)
    assert r.status_code == 422 and r.json()["error"]["field"] == "strut_outer_length", r.text


def test_the_alias_l1_predicts_and_the_removed_strut_length_is_refused(client, calibrated):
    new = client.get("/api/v1/predictions", params={"gear": "bench-uav", "strut_outer_length": 0.12, "speed": 5})
    alias = client.get("/api/v1/predictions", params={"gear": "bench-uav", "l1": 0.12, "speed": 5})
    assert new.status_code == alias.status_code == 200 and new.json() == alias.json()
    old = client.get("/api/v1/predictions", params={"gear": "bench-uav", "strut_length": 0.12, "speed": 5})
    assert old.status_code == 422 and old.json()["error"]["field"] in ("strut_outer_length", "strut_length")


def test_schema_bounds_are_the_validation_bounds(client):
    params = {p["name"]: p["schema"] for p in client.get("/openapi.json").json()["paths"]["/api/v1/predictions"]
              ["get"]["parameters"]}
    top = params["pressure"]["anyOf"][0]["maximum"]  # inclusive: calibration.parameters.BOUNDS
    query = {"gear": "bench-uav", "calibration": "nominal", "strut_outer_length": 0.14, "speed": 10}
    over = client.get("/api/v1/predictions", params={**query, "pressure": top * (1 + 1e-9)})
    assert over.status_code == 422 and over.json()["error"]["field"] == "pressure"
    assert over.json()["error"]["code"] == "invalid_request"
    at = client.get("/api/v1/predictions", params={**query, "pressure": top})  # valid, outside the gear's envelope
    assert at.status_code == 422 and at.json()["error"]["code"] == "outside_envelope"
    assert at.json()["error"]["field"] == "pressure"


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
                        params={"gear": "bench-uav", "strut_outer_length": 0.12, "speed": 5}).json()
    assert latest["calibration_id"] == calibrated.calibration_id  # latest = newest *succeeded*


def test_stability_map_json_with_band(client, calibrated):
    params = {"gear": "bench-uav", "x": "speed:1:60", "y": "load:10:400", "nx": 31, "ny": 21, **EXTRA}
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
    assert m["extrapolated"] is True and m["gear_version"] == 1
    nominal = client.get("/api/v1/stability-map", params={**params, "calibration": "nominal"}).json()
    assert nominal["calibration_id"] is None and nominal["band"] is None and nominal["coefficients"] == "nominal"
    assert nominal["calibration"] == "nominal"
    removed = client.get("/api/v1/stability-map", params={**params, "calibration": "none"})  # removed before 0.1.0
    assert removed.status_code == 422 and removed.json()["error"]["field"] == "calibration"


def test_stability_map_pictures_and_errors(client):
    base = {"gear": "bench-uav", "x": "speed:1:60", "y": "pressure:0.4:1.4", "nx": 21, "ny": 15, **EXTRA}
    png = client.get("/api/v1/stability-map", params={**base, "format": "png"})
    assert png.status_code == 200 and png.headers["content-type"] == "image/png"
    assert png.content[:8] == b"\x89PNG\r\n\x1a\n"
    svg = client.get("/api/v1/stability-map", params={**base, "format": "svg"})
    assert svg.status_code == 200 and svg.headers["content-type"].startswith("image/svg+xml") and b"<svg" in svg.content
    default = client.get("/api/v1/stability-map", params={"gear": "bench-uav", "nx": 11, "ny": 11}).json()
    assert default["x"]["name"] == "speed" and default["y"]["name"] == "strut_outer_length"
    ys = default["y"]["values"]
    assert (ys[0], ys[-1]) == pytest.approx((0.11, 0.17))  # the envelope's strut range (bench-uav.toml)
    assert default["extrapolated"] is False
    for params, field in (({"nx": 300, "ny": 300}, "nx"), ({"x": "speed:5"}, "x"), ({"x": "speed:9:5"}, "x"),
                          ({"y": "bogus:1:2"}, "y"), ({"y": "speed:1:3"}, "y"), ({"speed": 5}, "speed"),
                          ({"calibration": "first"}, "calibration")):
        r = client.get("/api/v1/stability-map", params={**base, **params})
        assert r.status_code == 422 and r.json()["error"]["field"] == field, (params, r.text)
    assert client.get("/api/v1/stability-map", params={**base, "gear": "no-such"}).status_code == 404
    assert client.get("/api/v1/ping").json() == {"ok": True}


# ------------------------------------------------------------------------------------------------------ envelope


@pytest.mark.parametrize("params, field", [({"strut_outer_length": 5.0, "speed": 10.0}, "strut_outer_length"),
                                           ({"strut_outer_length": 0.14, "speed": 10.0, "load": 1e7}, "load"),
                                           ({"strut_outer_length": 0.14, "speed": 40.0}, "speed")])
def test_prediction_outside_the_envelope_is_422_within_100_ms(client, calibrated, params, field):
    client.get("/api/v1/predictions", params={"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0,
                                              "features": "false"})  # warm: the calibration is loaded
    t0 = time.perf_counter()
    r = client.get("/api/v1/predictions", params={"gear": "bench-uav", **params})
    elapsed = time.perf_counter() - t0
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "outside_envelope" and err["field"] == field
    assert "0.11..0.17 m" in err["message"] and "extrapolate=true" in err["message"]
    assert err["violations"] and err["violations"][0]["field"] == field
    assert elapsed < 0.1, elapsed


def test_map_outside_the_envelope_names_the_axis(client):
    r = client.get("/api/v1/stability-map", params={"gear": "bench-uav", "x": "speed:1:60", "nx": 5, "ny": 5})
    assert r.status_code == 422 and r.json()["error"]["code"] == "outside_envelope"
    assert r.json()["error"]["field"] == "x" and "pass extrapolate=true" in r.json()["error"]["message"]
    r = client.get("/api/v1/stability-map", params={"gear": "bench-uav", "nx": 5, "ny": 5, "load": 1e7})
    assert r.status_code == 422 and r.json()["error"]["field"] == "load"


# ------------------------------------------------------------------------------------------------------ nominal


def test_nominal_prediction_equals_the_cli_critical_speeds(client, tmp_path):
    import json
    import subprocess
    import sys

    r = client.get("/api/v1/predictions", params={"gear": "paper-nlg", "calibration": "nominal",
                                                  "strut_outer_length": 1.4, "speed": 100, "load": 160000})
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["calibration"] == "nominal" and out["calibration_id"] is None and out["uncertainty"] is None
    assert "no uncertainty" in out["note"] and out["extrapolated"] is False and out["predicted"] is None
    lo, hi = out["speed_range"]
    args = ["critical-speeds", "--gear", "paper-nlg", "--strut-outer-length", "1.4", "--load", "160000",
            "--speed-range", f"{lo}:{hi}", "--json"]
    cli = subprocess.run([sys.executable, "-c", "from service.cli import main; main()", *args],
                         capture_output=True, text=True, timeout=300, check=True)
    crossings = json.loads(cli.stdout)["crossings"]
    assert crossings, "the condition has critical speeds in its range"
    assert [c["speed"] for c in out["critical_speeds"]] == pytest.approx([c["speed"] for c in crossings], rel=1e-9)
    assert [c["label"] for c in out["critical_speeds"]] == [c["label"] for c in crossings]
    assert all(c["std"] is None and c["ci95"] is None for c in out["critical_speeds"])


def test_paper_figure_planes_over_rest(client):
    """Figure 6's (V, L1) plane at 160 kN (docs/img/make_figures.py), on a coarse grid: JSON and PNG."""
    params = {"gear": "paper-nlg", "calibration": "nominal", "x": "speed:2:250", "y": "strut_outer_length:1.2:1.8",
              "load": 160000, "nx": 13, "ny": 9}
    r = client.get("/api/v1/stability-map", params=params)
    assert r.status_code == 200, r.text
    m = r.json()
    assert m["coefficients"] == "nominal" and m["fixed"]["load"] == 160000 and m["extrapolated"] is False
    assert m["x"]["values"][0] == 2 and m["x"]["values"][-1] == 250 and len(m["y"]["values"]) == 9
    assert 0 < m["fractions"]["stable"] < 1  # the plane holds both stable and shimmy regions
    png = client.get("/api/v1/stability-map", params={**params, "format": "png"})
    assert png.status_code == 200 and png.content[:8] == b"\x89PNG\r\n\x1a\n"
    fig5 = client.get("/api/v1/stability-map", params={"gear": "paper-nlg", "calibration": "nominal",
                                                       "x": "speed:2:200", "y": "load:10000:600000",
                                                       "strut_outer_length": 1.388, "nx": 9, "ny": 7})
    assert fig5.status_code == 200 and fig5.json()["fixed"]["strut_outer_length"] == 1.388


# ------------------------------------------------------------------------------------------------------ bounded cost


def test_request_over_the_time_budget_answers_503_in_about_the_budget(calibrated):
    engine = make_engine(calibrated.url)
    # 20 ms: with the kernels compiled, a 201 x 201 map with its Hopf curves takes well over that, but under 0.5 s
    app = create_app(fast_settings(calibrated.url, compute_time_budget_s=0.02), engine=engine)
    try:
        with TestClient(app) as c:
            from service.compute_limit import warm_up

            warm_up()  # the once-per-process compilation is not part of any budget (service.compute_limit)
            t0 = time.perf_counter()
            r = c.get("/api/v1/stability-map", params={"gear": "paper-nlg", "calibration": "nominal",
                                                       "x": "speed:2:250", "y": "strut_outer_length:1.2:1.8",
                                                       "load": 160000, "nx": 201, "ny": 201})
            elapsed = time.perf_counter() - t0
            assert r.status_code == 503, r.text
            assert r.json()["error"]["code"] == "over_budget" and r.headers["Retry-After"] == "1"
            assert "time budget of 0.02 s" in r.json()["error"]["message"]
            assert elapsed < 2.0, elapsed
            import multiprocessing

            assert not multiprocessing.active_children()  # the computation was killed, not left running
            # the limits of size are 422 naming them
            r = c.get("/api/v1/stability-map", params={"gear": "paper-nlg", "calibration": "nominal",
                                                       "nx": 3000, "ny": 2})
            assert r.status_code == 422 and r.json()["error"]["field"] == "nx"
    finally:
        engine.dispose()


def test_limit_cycle_of_a_prediction_carries_its_band_or_says_why_not(client, calibrated):
    """At an unstable condition (bench gear, 150 N, 9 m/s: the stable cycle of the 14.5 m/s Hopf point) the
    calibrated prediction's limit_cycle has the standard deviations of calibration.cycles.amplitude_band; the
    nominal one the same orbit shape with null standard deviations and a band_note."""
    from calibration.cycles import amplitude_band, orbit_at
    from calibration.predict import limit_cycle_range

    cond = {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 9.0, "load": 150.0}
    out = client.get("/api/v1/predictions", params=cond).json()
    assert out["stable"] is False
    lc = out["limit_cycle"]
    engine = make_engine(calibrated.url)
    try:
        with session_scope(engine) as s:
            row = get_calibration(s, calibrated.calibration_id)
            cal, gear = result_of_row(row), gear_of_row(s.get(tables.Gear, row.gear_id))
    finally:
        engine.dispose()
    from calibration.bench import calibrated_overrides

    fixed = {"strut_outer_length": 0.17, "load": 150.0, "p_L": float(gear.params["p_L"]),
             "p_R": float(gear.params["p_R"])}
    rng = limit_cycle_range(gear, 9.0, tuple(out["speed_range"]))
    orbit = orbit_at(gear, 9.0, rng, variant=cal.variant, fast=True, **fixed, **calibrated_overrides(cal.values()))
    band = amplitude_band(gear, cal, 9.0, rng, orbit=orbit, hysteresis=False, **fixed)
    assert lc["amplitudes"] == pytest.approx(band["amplitudes"], rel=1e-6)
    assert lc["amplitude_std"] == pytest.approx(band["amplitude_std"], rel=1e-6) and lc["amplitude_std"]["theta"] > 0
    assert lc["period_std"] == pytest.approx(band["period_std"], rel=1e-6) and lc["band_method"] == "linearised"
    nominal = client.get("/api/v1/predictions", params={**cond, "calibration": "nominal"}).json()
    nlc = nominal["limit_cycle"]
    assert nominal["stable"] is False and nlc["amplitudes"]["theta"] > 0 and nlc["stable"] is True
    assert nlc["amplitude_std"] is None and nlc["period_std"] is None and "no covariance" in nlc["band_note"]
    assert set(nlc) == set(lc)
    without = client.get("/api/v1/predictions", params={**cond, "calibration": "nominal", "features": "false"}).json()
    assert "limit_cycle" not in without            # as a calibrated prediction: with the features only
    stable = client.get("/api/v1/predictions", params={**cond, "calibration": "nominal", "load": 70.0}).json()
    assert stable["stable"] is True and "limit_cycle" not in stable

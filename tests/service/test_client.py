"""``service.client`` against a real server (uvicorn in a thread, SQLite, jobs in-process): its DataFrames
against the API's JSON (same numbers, names, dtypes), the CSV exports against the frames, its errors, and
that it uses the API's own response models."""

from __future__ import annotations

import html
import io
import math
import re
from pathlib import Path

import httpx
import numpy as np
import pandas as pd
import pytest

from service import tables_export as tx
from service.api.calibrations import CalibrationDetail
from service.api.predictions import PredictionBatchOut, PredictionOut
from service.api.runs import RunOut, RunPage, UploadOut
from service.app import create_app
from service.auth import create_key
from service.client import Calibration, Client, Prediction, Predictions, Run, Runs, ShimmylabError, Upload
from service.db import make_engine
from service.migrate import upgrade
from tests.service.api_support import FS, LiveServer
from tests.service.jobs_support import FAST_VARY, fast_settings, ingest_labels

LABELS = ("H1-V10", "H1-V20", "H3-V10")
GRID_L, GRID_V = (0.12, 0.15), (10.0,)


@pytest.fixture(scope="module")
def lab(tmp_path_factory):
    """A server with three bundled runs, an uploader key, and a client calibrated once (2 parameters)."""
    path = tmp_path_factory.mktemp("client") / "client.db"
    url = f"sqlite:///{path}"
    upgrade(url)
    engine = make_engine(url)
    ingest_labels(engine, LABELS)
    key = create_key(engine, role="uploader", name="client test").key
    with LiveServer(create_app(fast_settings(url), engine=engine)) as server:
        with Client(server.url, api_key=key) as client:
            client.calibration_id = client.calibrate("bench-uav", vary=FAST_VARY).wait(timeout=120).id
            client.key = key
            yield client
    engine.dispose()


def raw(lab: Client, method: str, path: str, **kw) -> httpx.Response:
    r = lab.http.request(method, path, **kw)
    assert r.status_code == 200, r.text
    return r


def csv_frame(r: httpx.Response) -> pd.DataFrame:
    return pd.read_csv(io.StringIO(r.text), float_precision="round_trip")


def same(value, expected) -> bool:
    """Exactly equal, NaN standing for null."""
    if expected is None:
        return value is None or (isinstance(value, float) and math.isnan(value))
    return value == expected


def test_answers_are_the_api_models_not_copies():
    for mine, api in ((Runs, RunPage), (Run, RunOut), (Upload, UploadOut), (Calibration, CalibrationDetail),
                      (Prediction, PredictionOut), (Predictions, PredictionBatchOut)):
        assert issubclass(mine, api) and mine.__bases__ == (api,)
        # no field redefined: one definition
        assert {k: repr(v) for k, v in mine.model_fields.items()} == {k: repr(v) for k, v in api.model_fields.items()}
        assert set(vars(mine)) & set(api.model_fields) == set()


def test_runs_frame_is_the_json(lab):
    body = raw(lab, "GET", "/runs").json()
    df = lab.runs().to_frame()
    assert df.shape == (len(LABELS), len(tx.RUN_COLUMNS)) and list(df.columns) == [c.name for c in tx.RUN_COLUMNS]
    assert df["run_id"].dtype == np.int64 and df["speed_m_s"].dtype == np.float64
    assert df["excluded"].dtype == bool and df["label"].dtype == object
    for row, run in zip(df.to_dict("records"), body["items"], strict=True):
        assert row["run_id"] == run["run_id"] and row["label"] == run["label"]
        assert row["strut_outer_length_m"] == run["strut_outer_length"] and row["speed_m_s"] == run["speed"]
        assert row["load_N"] == run["load"] and row["sampling_rate_Hz"] == run["sampling_rate"]
        for col, key in (("frequency_Hz", "frequency_hz"), ("frequency_std_Hz", "frequency_std"),
                         ("amplitude_m_s", "amplitude"), ("amplitude_std_m_s", "amplitude_std"),
                         ("zeta", "zeta"), ("zeta_std", "zeta_std")):
            assert same(row[col], run["features"][key]), col  # the same double, not rounded


def test_channel_frame_is_the_json(lab):
    run = raw(lab, "GET", "/runs/1").json()
    df = lab.run(1).to_frame()
    assert list(df.columns) == [c.name for c in tx.CHANNEL_COLUMNS] and len(df) == len(run["channels"])
    ch = run["channels"][0]
    assert df.loc[0, "role"] == ch["role"] and df.loc[0, "position_m"] == ch["position"]
    assert df.loc[0, "bending_frequency_Hz"] == ch["features"]["bending"]["frequency_hz"]
    assert df.loc[0, "frequency_Hz"] == ch["features"]["main"]["frequency_hz"]


def test_calibration_frames_are_the_json(lab):
    body = raw(lab, "GET", f"/calibrations/{lab.calibration_id}").json()
    cal = lab.calibration(lab.calibration_id)
    coef = cal.to_frame("coefficients")
    assert list(coef["parameter"]) == list(body["parameters"]) + list(body["fixed"])
    fitted = coef[coef["varied"]].set_index("parameter")
    for name, est in body["parameters"].items():
        assert fitted.loc[name, "value"] == est["value"] and fitted.loc[name, "stderr"] == est["stderr"]
    cov = cal.to_frame("covariance").set_index(["parameter", "other"])
    a, b = FAST_VARY
    se = {n: body["parameters"][n]["stderr"] for n in FAST_VARY}
    assert cov.loc[(a, b), "correlation"] == body["correlation"][a][b]
    assert cov.loc[(a, b), "covariance"] == body["correlation"][a][b] * se[a] * se[b]
    assert cov.loc[(a, a), "covariance"] == pytest.approx(se[a] ** 2, rel=1e-12)
    res = cal.to_frame("residuals")
    n = sum(len(ch["residuals"]) for r in body["residuals"] for ch in r["channels"])
    assert res.shape == (n, len(tx.RESIDUAL_COLUMNS)) and res["residual"].dtype == np.float64
    first = body["residuals"][0]["channels"][0]["residuals"]
    assert res.loc[0, "feature"] == next(iter(first)) and res.loc[0, "residual"] == next(iter(first.values()))


def test_prediction_grid_frame_is_the_json(lab):
    conds = [{"strut_outer_length": L, "speed": V} for L in GRID_L for V in GRID_V]
    body = raw(lab, "POST", "/predictions", json={"gear": "bench-uav", "conditions": conds}).json()
    df = lab.predict_grid("bench-uav", strut_outer_length=GRID_L, speed=GRID_V).to_frame()
    assert df.shape == (len(conds), len(tx.PREDICTION_COLUMNS))
    assert df["stable"].dtype == bool and df["frequency_Hz"].dtype == np.float64
    for row, item in zip(df.to_dict("records"), body["items"], strict=True):
        assert (row["strut_outer_length_m"], row["speed_m_s"]) == (item["condition"]["strut_outer_length"],
                                                                   item["condition"]["speed"])
        assert row["frequency_Hz"] == item["predicted"]["frequency_hz"]
        assert row["amplitude_std_m_s"] == item["predicted"]["amplitude_std"]
        assert row["probability_stable"] == item["probability_stable"] and row["stable"] == item["stable"]
        assert row["calibration_id"] == lab.calibration_id
    one = lab.predict("bench-uav", strut_outer_length=GRID_L[0], speed=GRID_V[0]).to_frame()
    pd.testing.assert_frame_equal(one, df.iloc[:1], check_exact=True)


def test_limit_cycle_frame_is_the_json(lab):
    """Every orbit of every branch is one row, with the JSON's numbers and the speed's unit in its name."""
    q = {"gear": "bench-uav", "calibration": "nominal", "speed_min": 5.0, "speed_max": 20.0, "load": 150.0,
         "points": 6}
    body = raw(lab, "GET", "/limit-cycles", params=q).json()
    df = lab.limit_cycles("bench-uav", calibration="nominal", speed_min=5.0, speed_max=20.0, load=150.0,
                          points=6).to_frame()
    points = [(k, p) for k, b in enumerate(body["branches"]) for p in b["points"]]
    assert len(points) >= 2 and df.shape == (len(points), 9)
    assert df["speed_m_s"].dtype == np.float64 and df["stable"].dtype == bool
    for row, (k, p) in zip(df.to_dict("records"), points, strict=True):
        assert row["branch"] == k and row["speed_m_s"] == p["parameter"]
        assert row["theta_amplitude_rad"] == p["amplitudes"]["theta"] and row["period_s"] == p["period"]
        assert row["stable"] == p["stable"]


def test_csv_exports_read_back_as_the_frames(lab):
    def check(frame: pd.DataFrame, r: httpx.Response, name: str) -> None:
        assert r.headers["content-type"].startswith("text/csv")
        assert f'filename="{name}' in r.headers["content-disposition"]
        pd.testing.assert_frame_equal(csv_frame(r), frame, check_exact=True)

    runs = lab.runs()
    check(runs.to_frame(), raw(lab, "GET", "/runs", params={"format": "csv"}), "runs.csv")
    check(runs.to_frame("channel"), raw(lab, "GET", "/runs", params={"format": "csv", "per": "channel"}),
          "run-channels.csv")
    part = lab.runs(limit=1, offset=1).to_frame()
    check(part.reset_index(drop=True), raw(lab, "GET", "/runs", params={"format": "csv", "limit": 1, "offset": 1}),
          "runs.csv")
    cal = lab.calibration(lab.calibration_id)
    for table in ("coefficients", "covariance", "residuals"):
        check(cal.to_frame(table), raw(lab, "GET", f"/calibrations/{cal.id}", params={"format": "csv",
                                                                                      "table": table}),
              f"calibration-{cal.id}-{table}.csv")
    conds = [{"strut_outer_length": L, "speed": V} for L in GRID_L for V in GRID_V]
    check(lab.predict_batch("bench-uav", conds).to_frame(),
          raw(lab, "POST", "/predictions", params={"format": "csv"}, json={"gear": "bench-uav", "conditions": conds}),
          "predictions-bench-uav.csv")
    pd.testing.assert_frame_equal(pd.read_csv(io.BytesIO(lab.export("predictions", gear="bench-uav", conditions=conds)),
                                              float_precision="round_trip"),
                                  lab.predict_batch("bench-uav", conds).to_frame(), check_exact=True)
    query = {"gear": "bench-uav", "x": "speed:5:20", "y": "strut_outer_length:0.11:0.17", "nx": 4, "ny": 3}
    smap = lab.stability_map(**query)
    frame = smap.to_frame()
    assert list(frame.columns[:2]) == ["speed_m_s", "strut_outer_length_m"] and len(frame) == 12
    assert frame.loc[5, "speed_m_s"] == smap["x"]["values"][1] and frame.loc[5, "strut_outer_length_m"] == \
        smap["y"]["values"][1]
    assert frame.loc[5, "least_damping_ratio"] == smap["least_damping_ratio"][1][1]
    check(frame, raw(lab, "GET", "/stability-map", params={**query, "format": "csv"}), "stability-map-bench-uav.csv")


def test_parquet_export(lab):
    if tx.parquet_available():
        data = lab.export("runs", "parquet")
        pd.testing.assert_frame_equal(pd.read_parquet(io.BytesIO(data)), lab.runs().to_frame(), check_exact=True)
    else:
        with pytest.raises(ShimmylabError) as err:
            lab.export("runs", "parquet")
        assert (err.value.status, err.value.code, err.value.field) == (422, "parquet_unavailable", "format")


def test_errors_carry_the_api_code_and_field(lab, tmp_path):
    with Client(lab.url, api_key="shm_not_a_key") as wrong:
        with pytest.raises(ShimmylabError) as err:
            wrong.runs()
    assert (err.value.status, err.value.code, err.value.field) == (401, "invalid_api_key", "X-API-Key")
    with pytest.raises(ShimmylabError) as err:
        lab.predict("bench-uav", strut_outer_length=0.3, speed=10)
    assert (err.value.status, err.value.code, err.value.field) == (422, "outside_envelope", "strut_outer_length")
    assert err.value.body["envelope"]["strut_outer_length"]["hi"] == 0.17
    with pytest.raises(ShimmylabError) as err:
        lab.predict_batch("bench-uav", [{"strut_outer_length": 0.14, "speed": 10}, {"strut_outer_length": 0.3,
                                                                                    "speed": 10}])
    assert (err.value.code, err.value.field) == ("outside_envelope", "conditions.1.strut_outer_length")
    bad = tmp_path / "bad.uff"
    bad.write_bytes(b"    -1\n    58\nnot a dataset 58 record\n")
    with pytest.raises(ShimmylabError) as err:
        lab.upload(bad, {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 10})
    assert err.value.status == 422 and err.value.field == "file", err.value
    with pytest.raises(ShimmylabError) as err:
        lab.upload(bad, {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": -1})
    assert (err.value.status, err.value.field) == (422, "speed"), err.value
    with pytest.raises(ShimmylabError) as err:
        Client("http://127.0.0.1:9", timeout=2).gears()
    assert err.value.status is None and err.value.code == "connection_error"


def test_upload_reports_progress_and_registers_gear(lab, tmp_path):
    from calibration.gear import GEAR_DIR
    from calibration.synth import synth_record
    from service.bench_data import write_uff58b

    samples, _ = synth_record("bench-uav", 0.14, 10.0, fs=FS, duration=35.0, seed=5)
    path = tmp_path / "new.uff"
    write_uff58b(path, samples, FS)
    seen: list[tuple[int, int]] = []
    up = lab.upload(path, {"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0},
                    progress=lambda sent, total: seen.append((sent, total)))
    size = Path(path).stat().st_size
    assert up.created and seen[-1] == (size, size) and [s for s, _ in seen] == sorted(s for s, _ in seen)
    assert up.strut_outer_length == 0.14 and up.to_frame().loc[0, "run_id"] == up.run_id
    again = lab.upload(path, {"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0})
    assert not again.created and again.run_id == up.run_id
    text = (Path(GEAR_DIR) / "bench-uav.toml").read_text().replace('name = "bench-uav"', 'name = "client-gear"')
    (tmp_path / "g.toml").write_text(text)
    reg = lab.register_gear(tmp_path / "g.toml")
    assert (reg.name, reg.version, reg.created) == ("client-gear", 1, True)
    assert "client-gear" in {g.name for g in lab.gears().items}


def test_dashboard_download_buttons_give_the_exports(lab):
    """Signed in on the dashboard, the runs page's and the calibration page's download links answer the CSV of
    the frames (the session cookie stands in for the key); the map page has its button."""
    with httpx.Client(base_url=lab.url, timeout=60) as web:
        token = re.search(r'name="csrf_token" value="([^"]+)"', web.get("/login").text).group(1)
        r = web.post("/login", data={"api_key": lab.key, "csrf_token": token, "next": "/runs"})
        assert r.status_code in (200, 303), r.text

        def link(page: str, ident: str) -> str:
            m = re.search(rf'id="{ident}" download\s+href="([^"]+)"', web.get(page).text)
            assert m, f"{ident} not on {page}"
            return html.unescape(m.group(1))

        href = link("/runs?gear=bench-uav&speed_min=9", "runs-csv-run")
        assert "gear=bench-uav" in href and "speed_min=9" in href
        pd.testing.assert_frame_equal(csv_frame(web.get(href)), lab.runs(gear="bench-uav", speed_min=9).to_frame(),
                                      check_exact=True)
        href = link(f"/calibrations/{lab.calibration_id}", "cal-csv-residuals")
        pd.testing.assert_frame_equal(csv_frame(web.get(href)),
                                      lab.calibration(lab.calibration_id).to_frame("residuals"), check_exact=True)
        assert 'id="m-csv"' in web.get("/map").text


# ------------------------------------------------------------------ without a server (httpx.MockTransport)


def mock_client(handler) -> Client:
    return Client("http://lab.invalid", api_key="shm_test", transport=httpx.MockTransport(handler))


def test_upload_sends_numpy_and_pandas_values_as_numbers(tmp_path):
    """Metadata read from a test plan in pandas (numpy scalars) goes out as the numbers, not as their repr
    (``np.float64(0.17)``, which the API refuses); a channel mapping with numpy integers is JSON."""
    sent: list[bytes] = []

    def handler(request: httpx.Request) -> httpx.Response:
        sent.append(request.read())
        return httpx.Response(422, json={"error": {"code": "stop", "message": "seen", "field": None}})

    path = tmp_path / "r.uff"
    path.write_bytes(b"record bytes")
    plan = pd.DataFrame({"L1": [0.17], "V": [10.0], "point": [7]})
    row = plan.iloc[0]
    with mock_client(handler) as lab, pytest.raises(ShimmylabError):
        lab.upload(path, {"gear": "bench-uav", "strut_outer_length": row["L1"], "speed": np.float32(12.5),
                          "record": np.int64(3)},
                   channels=[{"point": plan["point"][0], "role": "lateral", "position": np.float64(0.08)}])
    body = sent[0].decode()
    assert "np." not in body
    for name, text in (("strut_outer_length", "0.17"), ("speed", "12.5"), ("record", "3")):
        assert f'name="{name}"\r\n\r\n{text}\r\n' in body
    assert '[{"point": 7, "role": "lateral", "position": 0.08}]' in body
    with mock_client(handler) as lab, pytest.raises(ShimmylabError):  # the mapping as a field of the metadata
        lab.upload(path, {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 10.0, "extra": True,
                          "channels": ({"record": np.int64(1), "role": "lateral", "position": 0.08},)})
    body = sent[1].decode()
    assert 'name="channels"\r\n\r\n[{"record": 1, "role": "lateral", "position": 0.08}]\r\n' in body
    assert 'name="extra"\r\n\r\ntrue\r\n' in body


def test_answers_that_are_not_json_or_come_late_raise_the_client_error():
    html_page = mock_client(lambda r: httpx.Response(200, text="<html>proxy sign-in</html>",
                                                     headers={"content-type": "text/html"}))
    with pytest.raises(ShimmylabError) as err:
        html_page.runs()
    assert (err.value.status, err.value.code) == (200, "invalid_response") and "text/html" in err.value.message

    def late(request: httpx.Request) -> httpx.Response:
        raise httpx.ReadTimeout("timed out", request=request)

    with pytest.raises(ShimmylabError) as err:
        mock_client(late).gears()
    assert (err.value.status, err.value.code) == (None, "timeout")
    with pytest.raises(ShimmylabError) as err:
        mock_client(lambda r: httpx.Response(502, text="<html>Bad gateway</html>")).gears()
    assert (err.value.status, err.value.code) == (502, "http_502")
    with pytest.raises(ValueError, match="limit"):
        html_page.runs(limit=-1)


def job_doc(status: str, calibration_id: int | None = None, error: str | None = None) -> dict:
    return {"id": 7, "kind": "calibration", "gear": "bench-uav", "status": status, "calibration_id": calibration_id,
            "error": error, "attempts": 1, "progress": {"stage": status}, "message": None, "request": {},
            "queue_job_id": None, "created_at": None, "started_at": None, "finished_at": None, "links": {},
            "cancelled": False}


def test_job_wait_reports_failure_and_timeout():
    accepted = {"job_id": 7, "status": "queued", "location": "/api/v1/jobs/7", "job": job_doc("queued")}

    def failing(request: httpx.Request) -> httpx.Response:
        if request.method == "POST":
            return httpx.Response(202, json=accepted)
        return httpx.Response(200, json=job_doc("failed", error="the fit did not converge"))

    with mock_client(failing) as lab:
        seen: list[str] = []
        with pytest.raises(ShimmylabError) as err:
            lab.calibrate("bench-uav").wait(poll=0.01, progress=lambda job: seen.append(job.status))
    assert (err.value.code, err.value.field) == ("job_failed", "job_id") and "did not converge" in err.value.message
    assert seen == ["failed"]
    with mock_client(lambda r: httpx.Response(202 if r.method == "POST" else 200,
                                              json=accepted if r.method == "POST" else job_doc("running"))) as lab:
        with pytest.raises(ShimmylabError) as err:
            lab.calibrate("bench-uav").wait(timeout=0.05, poll=0.01)
    assert err.value.code == "timeout"


def test_csv_export_keeps_formulas_out_of_spreadsheets():
    """A label or note that a spreadsheet would run as a formula is written with a leading quote; the server's
    own text (the unit ``-``) and negative numbers are written as they are."""
    runs = [{"run_id": 1, "label": '=HYPERLINK("http://x","y")', "notes": "- rerun", "operator": "@me",
             "gear": "bench-uav", "speed": -0.0, "unit": "-"}]
    text = tx.csv_text(tx.RUN_COLUMNS, runs)
    back = pd.read_csv(io.StringIO(text))
    assert back.loc[0, "label"] == "'=HYPERLINK(\"http://x\",\"y\")"
    assert (back.loc[0, "notes"], back.loc[0, "operator"], back.loc[0, "gear"]) == ("'- rerun", "'@me", "bench-uav")
    assert back.loc[0, "unit"] == "-" and back.loc[0, "speed_m_s"] == 0.0
    cal = {"id": 1, "parameters": {"k_lambda": {"value": -1.5, "stderr": 0.1}}, "fixed": {}}
    assert tx.csv_text(tx.COEFFICIENT_COLUMNS, tx.coefficient_rows(cal)).splitlines()[1].split(",")[4:7] == \
        ["-1.5", "0.1", "-"]
    assert tx.frame(tx.RUN_COLUMNS, runs).loc[0, "label"] == runs[0]["label"]  # the frame keeps the text


def test_coefficient_table_states_each_coefficients_unit():
    """c_theta = C_theta + C_sh is a damping [N m s/rad] and q a length [m] (BENCH.md sections 1-2), k_lambda a
    ratio [-]: the unit column of the coefficients table (CSV and frame) says so."""
    cal = {"id": 1, "parameters": {"k_lambda": {"value": 1.0, "stderr": 0.1}, "c_theta": {"value": 0.3,
                                                                                         "stderr": 0.01}},
           "fixed": {"C_phi": 3.0, "q": 1e-6}}
    units = {r["parameter"]: r["unit"] for r in tx.coefficient_rows(cal)}
    assert units == {"k_lambda": "-", "c_theta": "N m s/rad", "C_phi": "N m s/rad", "q": "m"}


def test_rate_limited_reads_wait_and_retry_uploads_do_not(tmp_path):
    """An anonymous client over the expensive-read limit waits the answer's Retry-After and asks again (a large
    grid finishes instead of failing half-way), within ``rate_limit_wait``; an upload is never sent twice."""
    calls: list[str] = []
    limited = {"error": {"code": "rate_limited", "message": "too many", "field": None, "retry_after": 0.01}}
    gears = {"items": [], "total": 0, "limit": 100, "offset": 0}

    def handler(request: httpx.Request) -> httpx.Response:
        calls.append(request.method)
        if len(calls) <= 2:
            return httpx.Response(429, json=limited, headers={"Retry-After": "0.01"})
        return httpx.Response(200, json=gears)

    with mock_client(handler) as lab:
        assert lab.gears().items == [] and calls == ["GET"] * 3
    calls.clear()
    with Client("http://lab.invalid", transport=httpx.MockTransport(handler), rate_limit_wait=0) as lab:
        with pytest.raises(ShimmylabError) as err:
            lab.gears()
    assert (err.value.status, err.value.code, err.value.body["retry_after"]) == (429, "rate_limited", 0.01)
    calls.clear()
    path = tmp_path / "r.uff"
    path.write_bytes(b"record bytes")
    with mock_client(lambda r: (calls.append(r.method), httpx.Response(429, json=limited))[1]) as lab:
        with pytest.raises(ShimmylabError) as err:
            lab.upload(path, {"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 10.0})
    assert err.value.code == "rate_limited" and calls == ["POST"]

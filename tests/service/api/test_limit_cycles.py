"""Limit-cycle branches over the API, on SQLite and PostgreSQL: the answer equals calibration.cycles called
directly (nominal and under a stored calibration), the PNG diagram, and every bad input a 4xx with its field."""

from __future__ import annotations

import pytest
from fastapi.testclient import TestClient

from calibration.bench import calibrated_overrides
from calibration.cycles import limit_cycles
from calibration.gear import load_gear
from calibration.hopf import critical_speeds
from service import tables
from service.app import create_app
from service.calibrations import get_calibration, result_of_row
from service.db import make_engine, session_scope
from tests.service.jobs_support import fast_settings

PAPER = {"gear": "paper-nlg", "calibration": "nominal", "speed_min": 2.0, "speed_max": 120.0, "points": 12}
#: The bench gear where straight rolling shimmies (150 N: Hopf points at 1.3 and 14.5 m/s).
BENCH = {"gear": "bench-uav", "speed_min": 5.0, "speed_max": 20.0, "load": 150.0, "points": 8}


@pytest.fixture(scope="module")
def client(calibrated):
    engine = make_engine(calibrated.url)
    app = create_app(fast_settings(calibrated.url), engine=engine)
    with TestClient(app) as c:
        yield c
    engine.dispose()


def _amplitudes(doc: dict) -> list[float]:
    """theta amplitudes of every orbit of every branch, in order (with each branch's length)."""
    return [x for b in doc["branches"] for x in [len(b["points"]), *(pt["amplitudes"]["theta"] for pt in b["points"])]]


def test_nominal_branches_equal_the_science_layer(client):
    r = client.get("/api/v1/limit-cycles", params=PAPER)
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["calibration"] == "nominal" and doc["calibration_id"] is None and doc["extrapolated"] is False
    assert doc["band"] is None and "no covariance" in doc["band_note"]      # nominal: no band
    gear = load_gear("paper-nlg")
    hopf = [c.value for c in critical_speeds(gear, (2.0, 120.0), strut_outer_length=1.688)]
    assert [b["hopf"]["parameter"] for b in doc["branches"]] == pytest.approx(hopf, rel=1e-9)
    assert [b["hopf"]["criticality"] for b in doc["branches"]] == ["supercritical", "supercritical", "subcritical"]
    direct = limit_cycles(gear, (2.0, 120.0), max_points=12, strut_outer_length=1.688).to_dict()
    assert _amplitudes(doc) == pytest.approx(_amplitudes(direct), rel=1e-9)
    first = doc["branches"][0]
    assert first["stop_reason"] == "max_points" and len(first["points"]) == 12
    pt = first["points"][-1]
    assert set(pt) >= {"parameter", "period", "frequency_hz", "amplitudes", "stable", "multipliers"}
    assert pt["stable"] is True and len(pt["multipliers"]) == 5   # the torsional cycle below 24 m/s is stable
    assert doc["hysteresis_intervals"] == [] and doc["hysteresis_speed"] is None


def test_diagram_png(client):
    r = client.get("/api/v1/limit-cycles", params={**PAPER, "format": "png", "output": "phi"})
    assert r.status_code == 200 and r.headers["content-type"] == "image/png"
    assert r.content[:8] == b"\x89PNG\r\n\x1a\n"


def test_subcritical_hysteresis_interval_over_rest(client):
    params = {"gear": "paper-nlg", "calibration": "nominal", "speed_min": 4.0, "speed_max": 6.0, "load": 400e3,
              "points": 40}
    doc = client.get("/api/v1/limit-cycles", params=params).json()
    (branch,) = doc["branches"]
    assert branch["hopf"]["criticality"] == "subcritical"
    lo, hi = branch["hysteresis_interval"]
    assert doc["hysteresis_intervals"] == [[lo, hi]]
    # the cycle past the fold is unstable (the lateral pair is unstable there): no hysteresis speed, and why
    assert doc["hysteresis_speed"] is None and "unstable" in doc["hysteresis_reason"]
    assert lo < hi == pytest.approx(branch["hopf"]["parameter"]) and branch["folds"] == [lo]


def test_calibrated_branches_use_the_fitted_coefficients(client, calibrated):
    r = client.get("/api/v1/limit-cycles", params=BENCH)      # default: the gear's latest calibration
    assert r.status_code == 200, r.text
    doc = r.json()
    assert doc["calibration_id"] == calibrated.calibration_id and doc["calibration"] == str(calibrated.calibration_id)
    assert set(doc["coefficients"]) >= {"k_lambda", "c_theta"} and doc["z_m"] == 0.08
    engine = make_engine(calibrated.url)
    try:
        with session_scope(engine) as s:
            row = get_calibration(s, calibrated.calibration_id)
            cal = result_of_row(row)
            gear_row = s.get(tables.Gear, row.gear_id)
            assert gear_row is not None
    finally:
        engine.dispose()
    gear = load_gear("bench-uav")
    direct = limit_cycles(gear, (5.0, 20.0), variant=cal.variant, max_points=8, strut_outer_length=0.17, load=150.0,
                          **calibrated_overrides(cal.values())).to_dict()
    assert _amplitudes(doc) == pytest.approx(_amplitudes(direct), rel=1e-9)
    assert all(pt["amplitudes"]["velocity"] > 0 for b in doc["branches"] for pt in b["points"])
    # the band of the Hopf speed is the critical speed's standard deviation of /predictions (same linearisation)
    (branch,) = doc["branches"]
    (band,) = doc["band"]
    pred = client.get("/api/v1/predictions", params={"gear": "bench-uav", "strut_outer_length": 0.17, "speed": 10.0,
                                                     "load": 150.0, "features": "false"}).json()
    crit = min(pred["critical_speeds"], key=lambda c: abs(c["speed"] - branch["hopf"]["parameter"]))
    assert crit["speed"] == pytest.approx(branch["hopf"]["parameter"], rel=1e-8)
    assert band["hopf_std"] == pytest.approx(crit["std"], rel=2e-2) and band["fold_std"] is None


@pytest.mark.parametrize("params,status,code,field", [
    ({"speed_min": 30.0, "speed_max": 80.0}, 422, "no_hopf_point", "speed_min"),
    ({"speed_min": 50.0, "speed_max": 10.0}, 422, "invalid_request", "speed_max"),
    ({"speed_max": 300.0}, 422, "outside_envelope", "speed_max"),
    ({"strut_outer_length": 2.5}, 422, "outside_envelope", "strut_outer_length"),
    ({"points": 1}, 422, "invalid_request", "points"),
    ({"points": 100000}, 422, "invalid_request", "points"),
    ({"format": "svg"}, 422, "invalid_request", "format"),
    ({"speed_min": "nan"}, 422, "invalid_request", "speed_min"),
    ({"speed_min": 1e-9, "extrapolate": "true"}, 422, "invalid_request", "speed_min"),  # under BOUNDS["speed"]
    ({"load": 1e7, "extrapolate": "true"}, 422, "outside_model_domain", "load"),  # past the tyre law
    ({"gear": "no-such-gear"}, 404, "unknown_gear", "gear"),
])
def test_bad_input_is_a_4xx_naming_the_field(client, params, status, code, field):
    r = client.get("/api/v1/limit-cycles", params={**PAPER, **params})
    assert r.status_code == status, r.text
    err = r.json()["error"]
    assert err["code"] == code and err["field"] == field


def _stored(calibrated):
    """The stored calibration of the ``calibrated`` database, as a CalibrationResult."""
    engine = make_engine(calibrated.url)
    try:
        with session_scope(engine) as s:
            return result_of_row(get_calibration(s, calibrated.calibration_id))
    finally:
        engine.dispose()


def test_the_time_budget_cuts_the_branches_or_answers_503(calibrated):
    engine = make_engine(calibrated.url)
    app = create_app(fast_settings(calibrated.url, compute_time_budget_s=3.0), engine=engine)
    try:
        with TestClient(app) as c:
            r = c.get("/api/v1/limit-cycles", params={**PAPER, "points": 400, "speed_max": 250.0})
    finally:
        engine.dispose()
    assert r.status_code in (200, 503), r.text
    if r.status_code == 200:          # each branch stopped by itself, saying where and why
        reasons = {b["stop_reason"] for b in r.json()["branches"]}
        assert reasons <= {"time_budget", "range_end", "amplitude_zero", "diverged", "step_too_small"}
        assert "time_budget" in reasons
    else:
        assert r.json()["error"]["code"] == "over_budget" and "Retry-After" in r.headers


def test_a_tight_budget_answers_the_diagram_with_a_band_note(calibrated, monkeypatch):
    """With the Hopf and fold speeds' band made slower than the budget (each Hopf search 0.5 s longer), the answer is
    still 200 with every branch and orbit within the budget, the band of what did not fit null and its note saying
    that the band's share of the budget ran out (before, the band ran past the budget: 503 over_budget).
    The use case called in-process, so that the slowed search is the one used."""
    import time

    import calibration.hopf as hopf
    import service.limit_cycles as slc

    real = hopf.critical_values

    def slow(*args, **kwargs):
        time.sleep(0.5)
        return real(*args, **kwargs)

    cal = _stored(calibrated)
    gear = load_gear("bench-uav")
    req = slc.CycleRequest(gear="bench-uav", speed_min=5.0, speed_max=20.0, load=150.0, points=20,
                           calibration=str(calibrated.calibration_id))
    fixed = slc.cycle_conditions(gear, req)
    loaded = type("Loaded", (), {"id": calibrated.calibration_id, "result": cal})()
    monkeypatch.setattr(hopf, "critical_values", slow)
    t0 = time.perf_counter()
    entry = slc.build_cycles(gear, loaded, 1, req, fixed, False, 3.0, None)
    elapsed = time.perf_counter() - t0
    monkeypatch.undo()
    doc = entry["doc"]
    assert elapsed < 3.0, elapsed
    (branch,) = doc["branches"]
    assert len(branch["points"]) == 20 and branch["stop_reason"] == "max_points"
    (band,) = doc["band"]
    assert band["hopf_std"] is None and "the band's share of the budget (" in band["note"] and "ran out" in band["note"]
    assert any(pt["amplitude_std"] is not None for pt in branch["points"])     # the orbits' band has its own share


def test_limit_cycles_count_as_expensive_reads():
    from service.ratelimit import is_expensive

    assert is_expensive("GET", "/api/v1/limit-cycles", "gear=paper-nlg&format=png", "")
    assert not is_expensive("OPTIONS", "/api/v1/limit-cycles", "", "")


def test_every_calibrated_orbit_carries_its_amplitude_band(client, calibrated):
    """Under the stored calibration each orbit's amplitude_std, period_std and frequency_std are those of
    calibration.cycles.branch_band (the linearisation of amplitude_band), none near the Hopf point (with the reason);
    nominal orbits have none, and say why."""
    from calibration.cycles import branch_band

    doc = client.get("/api/v1/limit-cycles", params={**BENCH, "points": 20}).json()
    cal = _stored(calibrated)
    gear = load_gear("bench-uav")
    fixed = {"strut_outer_length": 0.17, "load": 150.0}
    d = limit_cycles(gear, (5.0, 20.0), variant=cal.variant, max_points=20, keep_orbits=True, **fixed,
                     **calibrated_overrides(cal.values()))
    (want,) = branch_band(gear, cal, d, **fixed)
    (branch,) = doc["branches"]
    assert doc["band_note"] is None and doc["band"][0]["amplitude_note"] == want["note"]
    for pt, q in zip(branch["points"], want["points"], strict=True):
        assert pt["amplitude_note"] == q["amplitude_note"]
        if q["amplitude_std"] is None:
            assert pt["amplitude_std"] is pt["period_std"] is pt["frequency_std"] is None
            continue
        assert pt["amplitude_std"] == pytest.approx(q["amplitude_std"], rel=1e-9)
        assert pt["period_std"] == pytest.approx(q["period_std"], rel=1e-9)
        assert pt["frequency_std"] == pytest.approx(q["frequency_std"], rel=1e-9)
    first, last = branch["points"][0], branch["points"][-1]
    assert first["amplitude_std"] is None and "of the Hopf point" in first["amplitude_note"]
    assert last["amplitude_std"]["theta"] > 0 and last["amplitude_note"] is None
    off = client.get("/api/v1/limit-cycles", params={**BENCH, "band": "false"}).json()
    assert off["band"] is None and "band=false" in off["band_note"]
    assert all(pt["amplitude_std"] is None for b in off["branches"] for pt in b["points"])
    nominal = client.get("/api/v1/limit-cycles", params={**BENCH, "calibration": "nominal"}).json()
    assert "no covariance" in nominal["band_note"]
    assert all(pt["amplitude_std"] is None and pt["period_std"] is None for b in nominal["branches"]
               for pt in b["points"])
    # the PNG shades the band: the calibrated picture is not the one without a band
    png = client.get("/api/v1/limit-cycles", params={**BENCH, "points": 20, "format": "png"}).content
    plain = client.get("/api/v1/limit-cycles", params={**BENCH, "points": 20, "format": "png", "band": "false"}).content
    assert png[:8] == plain[:8] == b"\x89PNG\r\n\x1a\n" and png != plain


def test_a_branch_that_cannot_start_is_an_answer_unless_none_starts(calibrated, monkeypatch):
    """The paper gear's 2-120 m/s range with its middle Hopf point made degenerate (l1 = 0): 200 with that branch
    empty (stop reason singular_jacobian, its message), the other two computed; all three degenerate: 422
    singular_jacobian. In-process (budget 0), so that the patched Hopf search is the one used."""
    import dataclasses

    import calibration.hopf as hopf

    real = hopf.critical_values
    which: set[int] = {1}

    def degenerate(*args, **kwargs):
        return [dataclasses.replace(c, first_lyapunov=0.0) if k in which else c
                for k, c in enumerate(real(*args, **kwargs))]

    monkeypatch.setattr(hopf, "critical_values", degenerate)
    engine = make_engine(calibrated.url)
    app = create_app(fast_settings(calibrated.url, compute_time_budget_s=0.0), engine=engine)
    try:
        with TestClient(app) as c:
            r = c.get("/api/v1/limit-cycles", params={**PAPER, "points": 4})
            assert r.status_code == 200, r.text
            branches = r.json()["branches"]
            assert [len(b["points"]) for b in branches] == [4, 0, 4]
            assert branches[1]["stop_reason"] == "singular_jacobian" and "did not start" in branches[1]["stop_message"]
            which.update({0, 2})
            r = c.get("/api/v1/limit-cycles", params={**PAPER, "points": 5})
    finally:
        engine.dispose()
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["code"] == "singular_jacobian" and err["field"] == "speed_min"
    assert "no limit-cycle branch could start" in err["message"]


def test_the_openapi_schema_documents_the_json_and_the_answers_validate(client):
    """GET /limit-cycles declares its JSON (LimitCyclesOut, with the orbits' band fields) beside the PNG, and real
    answers, nominal and calibrated, validate against it (the body itself is not reshaped by the model)."""
    from service.api.limit_cycles import LimitCyclesOut

    spec = client.get("/openapi.json").json()
    content = spec["paths"]["/api/v1/limit-cycles"]["get"]["responses"]["200"]["content"]
    assert content["application/json"]["schema"]["$ref"].endswith("/LimitCyclesOut") and "image/png" in content
    orbit = spec["components"]["schemas"]["OrbitOut"]["properties"]
    assert {"amplitude_std", "period_std", "frequency_std", "amplitude_note"} <= set(orbit)
    assert {"band_note", "band", "branches"} <= set(spec["components"]["schemas"]["LimitCyclesOut"]["properties"])
    for params in (PAPER, {**BENCH, "points": 20}):
        body = client.get("/api/v1/limit-cycles", params=params).json()
        LimitCyclesOut.model_validate(body)
        assert LimitCyclesOut.model_validate(body).model_dump(mode="json") == body

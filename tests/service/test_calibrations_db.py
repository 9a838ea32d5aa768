"""Persisted calibrations and the calibrate/predict CLI, on SQLite and PostgreSQL."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from sqlalchemy import func, select

from calibration.bench import bench_parameters
from calibration.predict import Condition, predict
from calibration.stability import modes
from service import tables
from service.calibrations import (
    CalibrationRequest,
    gear_of_row,
    get_calibration,
    latest_calibration,
    result_of_row,
    run_calibration,
    summary,
)
from service.db import make_engine, session_scope

BENCH = Path(__file__).resolve().parents[2] / "data" / "bench"
#: A quick calibration: 6 runs, two parameters (the fit itself is tested in tests/calibration/test_fit.py)
QUICK = {"vary": ("c_theta", "q")}


@pytest.fixture
def db_url(bench_db_url):
    """This module's database (the CLI's ``--url``): every bundled bench run, as ``loaded``."""
    return bench_db_url


@pytest.fixture
def loaded(bench_db_url):
    """(engine, run ids) of a database holding every bundled bench run (``bench_db_url``: a copy of a database
    the manifest was ingested into once per session, with no ingest error)."""
    engine = make_engine(bench_db_url)
    with session_scope(engine) as s:
        ids = list(s.scalars(select(tables.Run.id).order_by(tables.Run.id)))
    yield engine, ids
    engine.dispose()


def _count(engine, table) -> int:
    with session_scope(engine) as s:
        return s.scalar(select(func.count()).select_from(table))


def test_calibration_is_persisted_whole(loaded):
    engine, ids = loaded
    cid = run_calibration(engine, CalibrationRequest(gear="bench-uav", runs=ids[:6], **QUICK))
    with session_scope(engine) as s:
        row = get_calibration(s, cid)
        assert row.status == "succeeded" and [cr.run_id for cr in row.runs] == ids[:6]
        assert all(cr.features_id is not None for cr in row.runs)
        assert row.varied == ["c_theta", "q"] and row.variant == "paper" and row.feature_algorithm
        assert row.gear_sha256 == s.get(tables.Gear, row.gear_id).sha256 and len(row.inputs_sha256) == 64
        cal = result_of_row(row)
        assert set(cal.parameters) == {"c_theta", "q"}
        assert row.parameters["c_theta"]["value"] == cal.parameters["c_theta"].value
        assert row.redchi == pytest.approx(cal.redchi) and row.nfev == cal.nfev > 0
        assert row.code_version and row.wall_time > 0
        assert cal.njev > 0          # the analytic Jacobian drove the fit
        assert summary(row)["njev"] == cal.njev
        # a result stored by another version loads: without a newer field (njev), with one this version lacks
        older, newer = dict(row.result), {**row.result, "a_later_field": [1, 2]}
        older.pop("njev")
        older.pop("left_out")
        for stored in (older, newer):
            again = result_of_row(tables.Calibration(status="succeeded", result=stored))
            assert again.parameters["c_theta"].value == cal.parameters["c_theta"].value
        assert result_of_row(tables.Calibration(status="succeeded", result=older)).njev == 0
        assert result_of_row(tables.Calibration(status="succeeded", result=older)).left_out == []
        assert cal.left_out == [] and row.result["left_out"] == []      # ideal records: nothing left out


def test_latest_is_a_query_and_failures_do_not_replace_it(loaded):
    engine, ids = loaded
    first = run_calibration(engine, CalibrationRequest(gear="bench-uav", runs=ids[:6], **QUICK))
    second = run_calibration(engine, CalibrationRequest(gear="bench-uav", runs=ids[6:], **QUICK))
    failed = run_calibration(engine, CalibrationRequest(gear="bench-uav", runs=ids[:2],
                                                        vary=("c_theta", "q", "k_lambda")))
    with session_scope(engine) as s:
        assert get_calibration(s, failed).status == "failed"
        assert "cannot determine" in get_calibration(s, failed).error
        assert latest_calibration(s, "bench-uav").id == second != first
        assert get_calibration(s, "latest", "bench-uav").id == second
        with pytest.raises(LookupError, match="no succeeded calibration"):
            get_calibration(s, "latest", "paper-nlg")


def test_recalibration_without_new_runs_is_skipped(loaded):
    engine, ids = loaded
    req = CalibrationRequest(gear="bench-uav", runs=ids[:6], **QUICK)
    first = run_calibration(engine, req)
    skipped = run_calibration(engine, req, skip_if_unchanged=True)
    with session_scope(engine) as s:
        row = get_calibration(s, skipped)
        assert row.status == "skipped" and f"calibration {first}" in row.warnings[0]
        assert latest_calibration(s, "bench-uav").id == first


def test_a_fit_that_dies_leaves_no_row(loaded):
    engine, ids = loaded

    def crash(n: int, chi2: float) -> None:
        if n == 3:
            raise RuntimeError("worker killed")

    before = (_count(engine, tables.Calibration), _count(engine, tables.CalibrationRun))
    with pytest.raises(RuntimeError, match="worker killed"):
        run_calibration(engine, CalibrationRequest(gear="bench-uav", runs=ids[:6], **QUICK), crash)
    assert (_count(engine, tables.Calibration), _count(engine, tables.CalibrationRun)) == before


def test_prediction_at_calibrated_parameters_equals_modes(loaded):
    engine, ids = loaded
    cid = run_calibration(engine, CalibrationRequest(gear="bench-uav", runs=ids[:6], **QUICK))
    with session_scope(engine) as s:
        row = get_calibration(s, cid)
        cal, gear = result_of_row(row), gear_of_row(s.get(tables.Gear, row.gear_id))
    cond = Condition(strut_outer_length=0.125, speed=12.0)
    out = predict(gear, cal, cond, features=False)
    direct = modes(bench_parameters(gear, cond.runs(gear), cal.values())).point(0)
    assert out["modes"] == direct["modes"] and out["stable"] == direct["stable"]
    assert 0.0 <= out["probability_stable"] <= 1.0


def _cli(*args: str, url: str) -> subprocess.CompletedProcess:
    env = dict(os.environ, SHIMMYLAB_DATABASE_URL=url)
    return subprocess.run([sys.executable, "-c", "from service.cli import main; main()", *args], env=env,
                          capture_output=True, text=True, timeout=300)


@pytest.mark.parametrize("backend", ["sqlite"])  # calibration maths: one backend (storage: both, elsewhere)
def test_cli_calibrate_features_choose_the_default_vary_set(loaded, db_url):
    """--features selects the features; without --vary the coefficients they identify are fitted
    (main: k_lambda, c_theta, q; with the bending peak also C_phi); an unknown feature is refused by name."""
    engine, ids = loaded
    runs = ",".join(map(str, ids[:5]))   # four coefficients need at least five runs
    main = _cli("calibrate", "--gear", "bench-uav", "--runs", runs, "--features", "main", "--json", url=db_url)
    assert main.returncode == 0, main.stderr
    assert set(json.loads(main.stdout)["parameters"]) == {"k_lambda", "c_theta", "q"}
    both = _cli("calibrate", "--gear", "bench-uav", "--runs", runs, "--features", "main,bending", "--json",
                url=db_url)
    assert both.returncode == 0, both.stderr
    assert set(json.loads(both.stdout)["parameters"]) == {"k_lambda", "c_theta", "q", "C_phi"}
    bad = _cli("calibrate", "--gear", "bench-uav", "--features", "main,wobble", url=db_url)
    assert bad.returncode != 0 and "--features" in bad.stderr and "wobble" in bad.stderr


@pytest.mark.parametrize("backend", ["sqlite"])  # calibration maths: one backend (storage: both, elsewhere)
def test_cli_calibrate_and_predict_json(loaded, db_url):
    engine, ids = loaded
    out = _cli("calibrate", "--gear", "bench-uav", "--runs", ",".join(map(str, ids[:6])), "--vary", "c_theta,q",
               "--json", url=db_url)
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert {"id", "parameters", "redchi", "aic", "bic", "warnings"} <= set(d)
    assert set(d["parameters"]) == {"c_theta", "q"} and all({"value", "stderr"} <= set(v)
                                                             for v in d["parameters"].values())
    assert "evaluations" in out.stderr  # progress on stderr
    for length, outside in (("0.125", ()), ("0.20", ("--extrapolate",))):  # between and outside the tested 0.11-0.17 m
        pr = _cli("predict", "--gear", "bench-uav", "--strut-outer-length", length, "--speed", "12", "--calibration",
                  "latest", "--json", *outside, url=db_url)
        assert pr.returncode == 0, pr.stderr
        p = json.loads(pr.stdout)
        assert p["extrapolated"] is bool(outside)
        assert p["calibration_id"] == d["id"]
        assert {"stable", "probability_stable", "modes", "critical_speeds", "predicted"} <= set(p)
        assert {"frequency_hz", "frequency_std", "amplitude", "amplitude_std"} <= set(p["predicted"])
        assert p["predicted"]["frequency_std"] > 0 and p["predicted"]["amplitude_std"] > 0
        assert np.isfinite(p["predicted"]["frequency_hz"])
    refused = _cli("predict", "--gear", "bench-uav", "--strut-outer-length", "0.20", "--speed", "12",
                   url=db_url)  # without --extrapolate
    assert refused.returncode == 2 and "outside the envelope" in refused.stderr, refused.stderr
    bad = _cli("predict", "--gear", "bench-uav", "--strut-outer-length", "0.1", "--speed", "12", "--calibration", "999",
               url=db_url)
    assert bad.returncode != 0 and "not found" in bad.stderr and "Traceback" not in bad.stderr


@pytest.mark.study   # two full calibrations
@pytest.mark.parametrize("backend", ["sqlite"])  # calibration maths: one backend (storage: both, elsewhere)
def test_compare_variants_side_by_side(loaded):
    """The same runs under `paper` and `physical`, chi-square / AIC / BIC side by side."""
    from service.calibrations import compare_variants

    engine, ids = loaded
    rows = compare_variants(engine, CalibrationRequest(gear="bench-uav", runs=ids[:6], **QUICK))
    assert [r["variant"] for r in rows] == ["paper", "physical"]  # best (lowest AIC) first: the data's own variant
    assert all(r["status"] == "succeeded" and r["runs"] == ids[:6] for r in rows)
    assert rows[0]["delta_aic"] == 0.0 and rows[1]["delta_aic"] > 10.0
    assert rows[1]["chisqr"] > rows[0]["chisqr"] and rows[1]["delta_bic"] == pytest.approx(rows[1]["delta_aic"])
    # the other reading's fit, stored last, does not become "latest": that follows the gear's own variant
    with session_scope(engine) as s:
        assert latest_calibration(s, "bench-uav").variant == "paper"
        assert latest_calibration(s, "bench-uav", "physical").id == rows[1]["id"]

"""Runs can be excluded from new calibrations: kept, listed with their flag, left out of new
calibrations, still named by earlier ones; through the API, the CLI; on SQLite and PostgreSQL."""

from __future__ import annotations

import json

import pytest
from sqlalchemy import select

from service import tables
from service.calibrations import CalibrationRequest, RunSelectionError, get_calibration, run_calibration, select_runs
from service.db import session_scope
from service.exclusions import exclude_run, include_run
from tests.service.api_support import META, auth
from tests.service.test_calibrations_db import QUICK, loaded  # noqa: F401 - the fixture

RUNS = "/api/v1/runs"


def test_exclude_and_include_through_the_api(client, keys, records):
    with records.uff58b().open("rb") as fh:
        r = client.post(RUNS, files={"file": ("a.uff", fh)}, data=META, headers=auth(keys["uploader"]))
    assert r.status_code == 201, r.text
    run_id = r.json()["run_id"]
    assert r.json()["excluded"] is False and r.json()["exclusion"] is None
    url = f"{RUNS}/{run_id}/exclusion"
    body = {"reason": "load mistyped"}
    assert client.post(url, json=body).status_code == 401
    assert client.post(url, json=body, headers=auth(keys["reader"])).status_code == 403
    for bad in ({}, {"reason": ""}, {"reason": "   "}, {"reason": "x" * 2001}, {"reason": "ok", "extra": 1}):
        assert client.post(url, json=bad, headers=auth(keys["uploader"])).status_code == 422, bad
    assert client.post(f"{RUNS}/999999/exclusion", json=body, headers=auth(keys["uploader"])).status_code == 404
    r = client.post(url, json=body, headers=auth(keys["uploader"]))
    assert r.status_code == 200, r.text
    out = r.json()
    assert out["excluded"] is True and out["exclusion"]["reason"] == "load mistyped"
    assert out["exclusion"]["by"] == "test uploader" and out["exclusion"]["at"].endswith("+00:00")
    again = client.post(url, json=body, headers=auth(keys["admin"]))
    assert again.status_code == 409 and again.json()["error"]["code"] == "conflict"
    listed = client.get(RUNS).json()["items"]
    assert [(x["run_id"], x["excluded"]) for x in listed] == [(run_id, True)]  # kept and listed with its flag
    assert client.get(f"{RUNS}/{run_id}").json()["exclusion"]["reason"] == "load mistyped"
    r = client.delete(url, headers=auth(keys["admin"]))
    assert r.status_code == 200 and r.json()["excluded"] is False and r.json()["exclusion"] is None
    assert client.delete(url, headers=auth(keys["admin"])).status_code == 409
    engine = client.app.state.engine
    with session_scope(engine) as s:
        log = s.get(tables.Run, run_id).exclusion_log
    assert [(e["action"], e["by"]) for e in log] == [("exclude", "test uploader"), ("include", "test admin")]


@pytest.mark.parametrize("backend", ["sqlite"])  # one real (quick) calibration; the selection is plain SQL
def test_excluded_runs_are_left_out_of_new_calibrations_only(loaded):  # noqa: F811
    engine, ids = loaded
    earlier = run_calibration(engine, CalibrationRequest(gear="bench-uav", runs=ids[:6], **QUICK))
    exclude_run(engine, ids[0], "suspect load", by="test")
    with session_scope(engine) as s:
        _, runs = select_runs(s, CalibrationRequest(gear="bench-uav"))
        assert [r.id for r in runs] == ids[1:]
        with pytest.raises(RunSelectionError, match="excluded"):
            select_runs(s, CalibrationRequest(gear="bench-uav", runs=ids[:6]))
        row = get_calibration(s, earlier)  # provenance intact: it still names the run
        assert [cr.run_id for cr in row.runs] == ids[:6] and row.status == "succeeded"
        assert s.get(tables.Run, ids[0]) is not None
    include_run(engine, ids[0], by="test")
    with session_scope(engine) as s:
        assert [r.id for r in select_runs(s, CalibrationRequest(gear="bench-uav"))[1]] == ids


def test_cli_runs_exclude_and_include(engine, db_url, records):
    from typer.testing import CliRunner

    from service.cli import app
    from service.ingest import ingest

    run_id = ingest(engine, records.uff58b(), {**META}).run_id

    def cli(*args: str):
        result = CliRunner().invoke(app, [*args, "--url", db_url])
        return result.exit_code, result.stdout

    code, out = cli("runs", "exclude", str(run_id), "--reason", "bad clamp", "--json")
    assert code == 0, out
    assert json.loads(out)["exclusion"] == {**json.loads(out)["exclusion"], "by": "cli", "reason": "bad clamp"}
    code, out = cli("runs")
    assert code == 0 and "EXCLUDED (bad clamp)" in out
    assert cli("runs", "exclude", str(run_id), "--reason", "twice")[0] != 0
    assert cli("runs", "include", str(run_id))[0] == 0
    with session_scope(engine) as s:
        assert s.scalar(select(tables.Run.excluded_at).where(tables.Run.id == run_id)) is None
    assert cli("runs", "include", "999")[0] != 0

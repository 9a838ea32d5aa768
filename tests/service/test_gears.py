"""The gear registry: bad files refused with the key named and nothing stored, versions, delete refused
when used, the REST routes and the CLI -- on SQLite and PostgreSQL."""

from __future__ import annotations

import hashlib
import json
import tomllib
from datetime import UTC, datetime

import pytest
from sqlalchemy import func, select, text
from sqlalchemy.orm import Session

from calibration.gear import GEAR_DIR, envelope, gear_from_dict, load_gear, strut_stiffness
from calibration.model import model_parameters
from calibration.stability import modes
from service import gears, tables
from service.db import session_scope
from service.migrate import upgrade
from tests.service.api_support import META, auth

BENCH = (GEAR_DIR / "bench-uav.toml").read_text()
TOML = {"Content-Type": "application/toml"}


def _gear_rows(engine) -> int:
    with Session(engine) as s:
        return s.scalar(select(func.count()).select_from(tables.Gear)) or 0


def _replace(text_: str, old: str, new: str) -> str:
    assert old in text_
    return text_.replace(old, new, 1)


#: Bad gear files: (case, TOML text, the key the answer names, a fragment of the message).
BAD_FILES = [
    ("not TOML", "[strut\nd1 = ", "", "not valid TOML"),
    ("missing key", _replace(BENCH, "L3 = 0.10 ", "# L3 = 0.10"), "L3", "[strut] L3"),
    ("E = 210", _replace(BENCH, "E = 71.7e9", "E = 210"), "E", "Pa"),
    ("d2 >= d1", _replace(BENCH, "d2 = 0.018", "d2 = 0.030"), "d2", "smaller than"),
    ("delta = 2 rad", _replace(BENCH, "delta = 0.10", "delta = 2.0"), "delta", "rad"),
    ("unknown key", _replace(BENCH, "[tyre]\n", "[tyre]\nstiffness = 3.0\n"), "stiffness", "unknown key"),
    ("10 MB", BENCH + ("# " + "x" * 98 + "\n") * 100_000, "file", "SHIMMYLAB_MAX_GEAR_BYTES"),
    # stored but unusable before: every use of the gear failed (non-finite modes, the tyre law broken)
    ("I_theta = 1e-300", _replace(BENCH, "I_theta = 0.020", "I_theta = 1e-300"), "I_theta", "plausible range"),
    ("I_theta = 5e-324", _replace(BENCH, "I_theta = 0.020", "I_theta = 5e-324"), "I_theta", "plausible range"),
    ("load = 1e300", _replace(BENCH, "load = 70.0", "load = 1e300"), "load", "plausible range"),
    ("load past the tyre law", _replace(BENCH, "load = 70.0", "load = 5000.0"), "load", "tyre relaxation length"),
    # a TOML parser recursing past Python's limit was a 500
    ("arrays 2000 deep", BENCH + "deep = " + "[" * 2000 + "]" * 2000 + "\n", "", "nested too deeply"),
]


# ------------------------------------------------------------------------------------------- library


@pytest.mark.parametrize("case, body, key, fragment", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_register_refuses_bad_files_and_stores_nothing(engine, case, body, key, fragment):
    with pytest.raises(gears.InvalidGearError) as err, session_scope(engine) as s:
        gears.register(s, body, source="test")
    assert err.value.key == key and fragment in str(err.value)
    assert _gear_rows(engine) == 0


def test_versions_same_content_and_changed_value(engine):
    changed = _replace(BENCH, "m_low = 1.3 ", "m_low = 1.6 ")
    with session_scope(engine) as s:
        r1, c1 = gears.register(s, BENCH, source="test")
        again, c_again = gears.register(s, BENCH.encode(), source="test")
        r2, c2 = gears.register(s, changed, source="test")
        assert (r1.version, c1, again.id, c_again, r2.version, c2) == (1, True, r1.id, False, 2, True)
    with session_scope(engine) as s:
        assert gears.find_version(s, "bench-uav").version == 2
        assert gears.find_version(s, "bench-uav", 1).content == BENCH
        assert gears.load(gears.find_version(s, "bench-uav", 2)).params["m_low"] == 1.6
        with pytest.raises(gears.GearNotFoundError, match="stored versions: 1, 2"):
            gears.find_version(s, "bench-uav", 3)
        with pytest.raises(gears.GearNotFoundError, match="registered gears: bench-uav"):
            gears.find_version(s, "no-such-gear")
        (summary,) = gears.list_gears(s)
        assert (summary.name, summary.latest_version, summary.n_versions) == ("bench-uav", 2, 2)


def test_rows_are_immutable(engine):
    with session_scope(engine) as s:
        row, _ = gears.register(s, BENCH, source="test")
    with pytest.raises(ValueError, match="immutable"), session_scope(engine) as s:
        s.get(tables.Gear, row.id).content = "changed"
    with Session(engine) as s:
        assert s.get(tables.Gear, row.id).content == BENCH


def test_name_from_file_or_given(engine):
    nameless = _replace(BENCH, 'name = "bench-uav"', "")
    with session_scope(engine) as s:
        with pytest.raises(gears.InvalidGearError) as err:
            gears.register(s, nameless, source="test")
        assert err.value.key == "name"
        row, _ = gears.register(s, nameless, source="test", default_name="lab-gear")
        assert row.name == "lab-gear"
        with pytest.raises(gears.GearConflictError, match="lab-gear"):
            gears.register(s, nameless, source="test", name="other-gear")
        with pytest.raises(gears.InvalidGearError, match="differs"):
            gears.register(s, BENCH, source="test", name="other-gear")
        with pytest.raises(gears.InvalidGearError) as err:
            gears.register(s, nameless, source="test", name="bad name!")
        assert err.value.key == "name"


def test_the_version_column_numbers_rows_stored_without_one(engine):
    """The ingestion path stores gear rows without a version: the column default numbers them."""
    with session_scope(engine) as s:
        gears.register(s, BENCH, source="test")
        s.add(tables.Gear(name="bench-uav", content="edited", sha256="0" * 64))
    with Session(engine) as s:
        assert [r.version for r in gears.versions(s, "bench-uav")] == [1, 2]


def test_register_bundled_once(engine):
    first = gears.register_bundled(engine)
    assert sorted(n for n, _, created in first if created) == ["bench-uav", "paper-nlg"]
    assert all(not created for _, _, created in gears.register_bundled(engine))
    with Session(engine) as s:
        assert gears.find_version(s, "paper-nlg").sha256 == load_gear("paper-nlg").sha256


def test_the_former_envelope_key_is_refused_and_a_stored_file_with_it_still_read(engine):
    old = _replace(BENCH, "strut_outer_length = [0.11, 0.17]", "strut_length = [0.11, 0.17]")
    with pytest.raises(gears.InvalidGearError) as err, session_scope(engine) as s:
        gears.register(s, old, source="test")
    assert err.value.key == "strut_length" and "rename the key to strut_outer_length" in str(err.value)
    assert _gear_rows(engine) == 0
    sha = hashlib.sha256(old.encode()).hexdigest()
    with session_scope(engine, write=True) as s:  # a row registered before the rename: its text and hash stay
        s.add(tables.Gear(name="bench-uav", version=1, content=old, sha256=sha, source="test"))
    with Session(engine) as s:
        gear = gears.load(gears.find_version(s, "bench-uav"))
        assert gear.declared_envelope["strut_outer_length"] == (0.11, 0.17) and gear.text == old and gear.sha256 == sha
        shown = gears.show(s, "bench-uav")
        assert shown["envelope"]["strut_outer_length"] == {**shown["envelope"]["strut_outer_length"], "lo": 0.11,
                                                           "hi": 0.17, "declared": True}
        assert "strut_length" not in shown["envelope"]


def _calibration(gear_row: tables.Gear) -> tables.Calibration:
    now = datetime.now(UTC)
    return tables.Calibration(gear_id=gear_row.id, gear_name=gear_row.name, gear_sha256=gear_row.sha256,
                              status="failed", variant="paper", varied=[], method="least_squares", posterior=False,
                              seed=0, feature_algorithm="test", options={}, inputs_sha256="0" * 64, parameters={},
                              result={}, warnings=[], error="test", code_version="0", wall_time=0.0, trigger="cli",
                              started_at=now)


def test_delete_refused_while_a_calibration_uses_the_version(engine):
    with session_scope(engine) as s:
        row, _ = gears.register(s, BENCH, source="test")
        s.flush()
        s.add(_calibration(row))
    with pytest.raises(gears.GearInUseError, match=r"1 calibration\(s\) \(1\)"), session_scope(engine) as s:
        gears.delete(s, "bench-uav", 1)
    assert _gear_rows(engine) == 1
    with session_scope(engine) as s:
        gears.register(s, _replace(BENCH, "m_low = 1.3 ", "m_low = 1.6 "), source="test")
    with session_scope(engine) as s:
        gears.delete(s, "bench-uav", 2)
    with Session(engine) as s:
        assert [r.version for r in gears.versions(s, "bench-uav")] == [1]


def test_show_derives_from_the_gear_file(engine):
    gears.register_bundled(engine)
    with Session(engine) as s:
        info = gears.show(s, "paper-nlg")
    gear = load_gear("paper-nlg")
    nominal = [p for p in info["derived"]["strut"] if p["nominal"]]
    assert len(nominal) == 1 and nominal[0]["strut_outer_length"] == gear.params["L1"]
    k_phi, k_theta = strut_stiffness(gear)
    assert nominal[0]["K_phi"] == pytest.approx(float(k_phi)) and nominal[0]["K_theta"] == pytest.approx(
        float(k_theta))
    assert nominal[0]["K_phi"] == pytest.approx(3.1225e6, rel=5e-4)         # the paper's section 2.3
    lengths = [p["strut_outer_length"] for p in info["derived"]["strut"]]
    env = envelope(gear)["strut_outer_length"]
    assert min(lengths) == env.lo and max(lengths) == env.hi
    assert info["derived"]["nominal_modes"] == modes(model_parameters(gear)).point()
    assert info["envelope"]["speed"]["hi"] == 250.0 and info["envelope"]["pressure"]["declared"] is False


def test_template_validates_to_the_same_gear():
    for name in ("bench-uav", "paper-nlg"):
        source = load_gear(name)
        made = gear_from_dict(tomllib.loads(gears.template(source, "my-gear")))
        assert made.name == "my-gear" and made.params == source.params and made.bench == source.bench
        assert made.switch_values() == source.switch_values() and made.declared_envelope == source.declared_envelope


def test_migration_numbers_existing_rows(empty_db_url):
    upgrade(empty_db_url, "0004")
    from service.db import make_engine

    engine = make_engine(empty_db_url)
    try:
        with engine.begin() as conn:
            for i, name in enumerate(["a", "b", "a", "a"]):
                conn.execute(text("INSERT INTO gears (name, content, sha256, created_at) VALUES (:n, 'x', :h, :t)"),
                             {"n": name, "h": f"{i:064d}", "t": datetime.now(UTC)})
        upgrade(engine=engine)
        with engine.connect() as conn:
            rows = conn.execute(text("SELECT name, version FROM gears ORDER BY id")).all()
        assert [tuple(r) for r in rows] == [("a", 1), ("b", 1), ("a", 2), ("a", 3)]
    finally:
        engine.dispose()


# ------------------------------------------------------------------------------------------- REST


@pytest.mark.parametrize("case, body, key, fragment", BAD_FILES, ids=[c[0] for c in BAD_FILES])
def test_api_bad_gear_files_answer_422_naming_the_key(client, keys, engine, case, body, key, fragment):
    r = client.post("/api/v1/gears", content=body.encode(), headers={**TOML, **auth(keys["uploader"])})
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == (key or "file") and fragment in err["message"]
    if key not in ("", "file"):
        assert key in err["message"]
    files = {"file": ("my-gear.toml", body.encode(), "application/toml")}
    r = client.post("/api/v1/gears", files=files, headers=auth(keys["uploader"]))
    assert r.status_code == 422 and r.json()["error"]["field"] == (key or "file"), r.text
    assert _gear_rows(engine) == 0
    assert client.get("/api/v1/gears").json() == {"total": 0, "limit": 100, "offset": 0, "items": []}


def test_api_versions(client, keys):
    up = {**TOML, **auth(keys["uploader"])}
    r = client.post("/api/v1/gears", content=BENCH, headers=up)
    assert r.status_code == 201, r.text
    first = r.json()
    assert (first["name"], first["version"], first["created"]) == ("bench-uav", 1, True)
    assert r.headers["location"].endswith("/api/v1/gears/bench-uav/versions/1")
    assert first["envelope"]["strut_outer_length"]["lo"] == 0.11 and first["derived"]["nominal_modes"]["modes"]
    r = client.post("/api/v1/gears", content=BENCH, headers={**up, "Content-Type": "text/plain; charset=utf-8"})
    assert r.status_code == 200 and r.json()["version"] == 1 and r.json()["created"] is False
    files = {"file": ("whatever.toml", BENCH.encode(), "application/octet-stream")}
    r = client.post("/api/v1/gears", files=files, headers=auth(keys["admin"]))
    assert r.status_code == 200 and r.json()["version"] == 1
    changed = _replace(BENCH, "m_low = 1.3 ", "m_low = 1.5 ")
    r = client.post("/api/v1/gears", content=changed, headers=up)
    assert r.status_code == 201 and r.json()["version"] == 2
    latest = client.get("/api/v1/gears/bench-uav").json()
    assert latest["version"] == latest["latest_version"] == 2 and latest["content"] == changed
    assert [v["version"] for v in latest["versions"]] == [1, 2]
    v1 = client.get("/api/v1/gears/bench-uav/versions/1").json()
    assert v1["content"] == BENCH and v1["sha256"] == load_gear("bench-uav").sha256
    listing = client.get("/api/v1/gears").json()
    assert listing["total"] == 1 and listing["items"][0]["latest_version"] == 2


def test_api_names_and_content_types(client, keys):
    up = auth(keys["uploader"])
    nameless = _replace(BENCH, 'name = "bench-uav"', "")
    r = client.post("/api/v1/gears", content=nameless, headers={**TOML, **up})
    assert r.status_code == 422 and r.json()["error"]["field"] == "name"
    r = client.post("/api/v1/gears", params={"name": "lab-gear"}, content=nameless, headers={**TOML, **up})
    assert r.status_code == 201 and r.json()["name"] == "lab-gear"
    r = client.post("/api/v1/gears", files={"file": ("lab-gear.toml", nameless.encode())}, headers=up)
    assert r.status_code == 200 and r.json()["name"] == "lab-gear"
    r = client.post("/api/v1/gears", files={"file": ("x.toml", nameless.encode())}, headers=up)
    assert r.status_code == 409 and r.json()["error"]["code"] == "gear_conflict"
    r = client.post("/api/v1/gears", content=BENCH, headers={"Content-Type": "application/json", **up})
    assert r.status_code == 415
    assert client.post("/api/v1/gears", content=BENCH, headers={**TOML, **auth(keys["reader"])}).status_code == 403
    assert client.post("/api/v1/gears", content=BENCH, headers=TOML).status_code == 401


@pytest.mark.parametrize("path, status", [
    ("/api/v1/gears/no-such-gear", 404), ("/api/v1/gears/bench-uav/versions/7", 404),
    ("/api/v1/gears/bench-uav/versions/0", 422), ("/api/v1/gears/bench-uav/versions/99999999999", 422),
    ("/api/v1/gears/bench-uav/versions/one", 422), ("/api/v1/gears/bad%20name!", 422),
    ("/api/v1/gears/" + "x" * 201, 422),
])
def test_api_ids_are_validated(client, keys, path, status):
    client.post("/api/v1/gears", content=BENCH, headers={**TOML, **auth(keys["uploader"])})
    r = client.get(path)
    assert r.status_code == status and "error" in r.json(), r.text
    assert client.delete(path if "versions" in path else path + "/versions/1",
                         headers=auth(keys["admin"])).status_code == status


def test_api_delete_refused_while_a_run_uses_the_version(client, keys, records, engine):
    up = {**TOML, **auth(keys["uploader"])}
    assert client.post("/api/v1/gears", content=BENCH, headers=up).status_code == 201
    with open(records.uff58b(), "rb") as fh:   # the bundled bench-uav file: the same content, version 1
        run = client.post("/api/v1/runs", files={"file": ("run.uff", fh)}, data=META, headers=auth(keys["uploader"]))
    assert run.status_code == 201, run.text
    assert client.get("/api/v1/gears/bench-uav").json()["versions"][0]["runs"] == 1
    assert client.delete("/api/v1/gears/bench-uav/versions/1", headers=auth(keys["uploader"])).status_code == 403
    r = client.delete("/api/v1/gears/bench-uav/versions/1", headers=auth(keys["admin"]))
    assert r.status_code == 409 and r.json()["error"]["code"] == "gear_in_use"
    assert f"({run.json()['run_id']})" in r.json()["error"]["message"]
    r = client.post("/api/v1/gears", content=_replace(BENCH, "m_low = 1.3 ", "m_low = 1.5 "), headers=up)
    assert r.json()["version"] == 2
    assert client.delete("/api/v1/gears/bench-uav/versions/2", headers=auth(keys["admin"])).status_code == 204
    assert client.get("/api/v1/gears/bench-uav/versions/2").status_code == 404
    assert _gear_rows(engine) == 1


# ------------------------------------------------------------------------------------------- CLI


def test_cli_round_trip(tmp_path):
    """On a SQLite file (the registry itself is tested on both backends above)."""
    from typer.testing import CliRunner

    from service.cli import app

    url = ["--url", f"sqlite:///{tmp_path / 'cli.db'}"]
    runner = CliRunner()
    path = tmp_path / "my-gear.toml"
    r = runner.invoke(app, ["gears", "new", "--from", "bench-uav", "--name", "my-gear", "-o", str(path)])
    assert r.exit_code == 0, r.output
    path.write_text(_replace(path.read_text(), "m_low = 1.3 ", "m_low = 1.7 "))
    r = runner.invoke(app, ["gears", "add", str(path), "--json", *url])
    assert r.exit_code == 0, r.output
    added = json.loads(r.stdout.strip().splitlines()[-1])
    assert (added["name"], added["version"], added["created"]) == ("my-gear", 1, True)
    r = runner.invoke(app, ["gears", "add", str(path), "--json", *url])
    assert json.loads(r.stdout.strip().splitlines()[-1])["created"] is False
    r = runner.invoke(app, ["gears", "list", "--json", *url])
    assert [g["name"] for g in json.loads(r.stdout)] == ["my-gear"]
    r = runner.invoke(app, ["gears", "show", "my-gear", "--content", *url])
    assert r.stdout == path.read_text()
    r = runner.invoke(app, ["gears", "show", "my-gear", *url])
    assert r.exit_code == 0 and "nominal modes" in r.stdout and "strut_outer_length" in r.stdout
    bad = tmp_path / "bad.toml"
    bad.write_text(_replace(path.read_text(), "E = 71700000000", "E = 210"))
    r = runner.invoke(app, ["gears", "add", str(bad), *url])
    assert r.exit_code != 0 and "E = 210" in str(r.exception)
    r = runner.invoke(app, ["gears", "list", "--json", *url])
    assert len(json.loads(r.stdout)) == 1

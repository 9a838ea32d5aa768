"""The data CLI (``db``, ``ingest``, ``runs``) end to end in a subprocess, on a SQLite file."""

from __future__ import annotations

import hashlib
import json
import os
import subprocess
import sys

import pytest

from tests.service.records import FS, dataset, velocity, write_csv, write_uff


def cli(tmp_path, *args: str):
    """Invoke the CLI in-process on the test's SQLite file; returns (exit code, stdout, exception)."""
    from typer.testing import CliRunner

    from service.cli import app

    result = CliRunner().invoke(app, [*args, "--url", f"sqlite:///{tmp_path / 'cli.db'}"])
    return result.exit_code, result.stdout, result.exception


def run(tmp_path, *args: str) -> subprocess.CompletedProcess:
    """The real console entry point in a subprocess (one-line errors, exit codes)."""
    env = {**os.environ, "SHIMMYLAB_DATABASE_URL": f"sqlite:///{tmp_path / 'cli.db'}"}
    code = "from service.cli import main; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=300, env=env)


@pytest.fixture(scope="module")
def bench_dir(tmp_path_factory):
    """A small manifest directory in the layout of data/bench."""
    root = tmp_path_factory.mktemp("bench")
    runs = []
    for i, (length, speed) in enumerate([(0.17, 5.0), (0.14, 10.0)]):
        name = f"H{i + 1}-V{int(speed):02d}"
        if i == 0:
            path = write_uff(root / f"{name}.uff", [dataset(velocity(seed=20 + i), node=1, direction=2)])
            fmt = "uff58b"
        else:
            path = write_csv(root / f"{name}.csv", velocity(seed=20 + i))
            fmt = "csv"
        runs.append({"id": name, "file": path.name, "format": fmt, "strut_outer_length": length, "speed": speed,
                     "load": 70.0, "p_L": 1.0, "p_R": 1.0, "z_m": 0.08, "fs": FS, "duration": 35.0,
                     "quantity": "velocity", "unit": "m/s", "seed": 20 + i,
                     "sha256": hashlib.sha256(path.read_bytes()).hexdigest(),
                     **({"node": 1, "direction": 2} if fmt == "uff58b" else {})})
    (root / "manifest.json").write_text(json.dumps({"synthetic": True, "gear": "bench-uav", "variant": "paper",
                                                    "runs": runs}))
    return root


def test_db_commands(tmp_path):
    code, out, _ = cli(tmp_path, "db", "current", "--json")
    assert code == 0 and json.loads(out)["current"] is None
    assert cli(tmp_path, "db", "upgrade")[0] == 0
    d = json.loads(cli(tmp_path, "db", "current", "--json")[1])
    assert d["current"] == d["head"] and d["at_head"]
    code, out, _ = cli(tmp_path, "db", "downgrade", "base")
    assert code == 0 and "base" in out


def test_ingest_file_and_runs(tmp_path):
    path = write_uff(tmp_path / "r.uff", [dataset(velocity(seed=5))])
    args = ["ingest", str(path), "--gear", "bench-uav", "--strut-outer-length", "0.17", "--speed", "5"]
    code, out, exc = cli(tmp_path, *args, "--json")
    assert code == 0, exc
    d = json.loads(out)
    assert d["created"] and d["run_id"] == 1 and d["features"]["n_segments"] == 6
    code, out, _ = cli(tmp_path, *args)
    assert code == 0 and out.startswith("existing")
    rows = json.loads(cli(tmp_path, "runs", "--json")[1])
    assert [r["run_id"] for r in rows] == [1] and rows[0]["gear"] == "bench-uav"
    table = cli(tmp_path, "runs")[1]
    assert "f_d ± u" in table and "bench-uav" in table
    code, _, exc = cli(tmp_path, "ingest", str(path), "--gear", "bench-uav")
    assert code != 0 and "--strut-outer-length" in str(exc)


def test_errors_are_one_line_exit_2(tmp_path):
    path = write_uff(tmp_path / "r.uff", [dataset(velocity(seed=5))])
    bad = run(tmp_path, "ingest", str(path), "--gear", "bench-uav", "--strut-outer-length", "0.17", "--speed", "-5")
    assert bad.returncode == 2 and bad.stderr.startswith("error: speed = -5") and bad.stderr.count("\n") == 1
    assert "initialised the empty database" not in bad.stderr  # metadata is checked before the database


def test_ingest_manifest_directory(tmp_path, bench_dir):
    code, out, exc = cli(tmp_path, "ingest", str(bench_dir), "--json", "--no-progress")
    assert code == 0, exc
    d = json.loads(out)
    assert (d["created"], d["existing"], d["refused"]) == (2, 0, 0)
    assert {r["label"] for r in d["runs"]} == {"H1-V05", "H2-V10"}
    again = json.loads(cli(tmp_path, "ingest", str(bench_dir), "--json")[1])
    assert (again["created"], again["existing"]) == (0, 2)
    code, _, exc = cli(tmp_path, "ingest", str(bench_dir), "--gear", "bench-uav")
    assert code != 0 and "manifest" in str(exc)


def test_ingest_scan_with_channel_options(tmp_path):
    from pathlib import Path

    scan = Path(__file__).resolve().parents[3] / "data" / "bench" / "scan" / "H1-V05.uff"
    base = ["ingest", str(scan), "--gear", "bench-uav", "--strut-outer-length", "0.17", "--speed", "5"]
    code, out, exc = cli(tmp_path, *base, "--channel", "1:lateral:0.08", "--channel", "2:torsion:0.05", "--json")
    assert code == 0, (out, exc)
    body = json.loads(out)
    assert body["created"] and [(c["role"], c["position"]) for c in body["channels"]] == [("lateral", 0.08),
                                                                                         ("torsion", 0.05)]
    code, out, exc = cli(tmp_path, *base, "--channel", "1:lateral:0.08", "--channel", "1:torsion:0.05")
    assert code != 0 and "channels[1].record" in str(exc) + out
    code, out, exc = cli(tmp_path, *base, "--channel", "1:lateral")
    assert code != 0 and "channels[0].position" in str(exc) + out

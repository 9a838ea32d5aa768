"""The analysis CLI: ``critical-speeds``, ``hopf`` and ``map`` -- JSON shapes, pictures, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from calibration.hopf import critical_speeds
from service.cli import app
from tests.service.cli.cli_support import assert_one_clear_error


def invoke(*args: str):
    result = CliRunner().invoke(app, list(args))
    assert result.exit_code == 0, (result.output, result.exception)
    return result


def run(*args: str) -> subprocess.CompletedProcess:
    code = "from service.cli import main; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=180)


def test_critical_speeds_json(paper_gear):
    out = invoke("critical-speeds", "--gear", "paper-nlg", "--strut-outer-length", "1.4", "--load", "160000",
                 "--speed-range", "1:250", "--json")
    d = json.loads(out.stdout)
    assert set(d) >= {"crossings"}
    assert d["crossings"]
    for c in d["crossings"]:
        assert set(c) >= {"speed", "label", "frequency_hz", "direction"}
        assert c["label"] in ("torsional", "lateral") and c["direction"] in ("destabilising", "stabilising")
        assert 1.0 <= c["speed"] <= 250.0 and c["frequency_hz"] > 0
    ref = critical_speeds(paper_gear, (1.0, 250.0), load=160e3, strut_outer_length=1.4, lyapunov=False)
    assert [c["speed"] for c in d["crossings"]] == pytest.approx([c.speed for c in ref], abs=1e-8)


def test_critical_speeds_human_and_set_override():
    base = invoke("critical-speeds", "--strut-outer-length", "1.4", "--load", "160000").stdout
    assert "m/s" in base and "torsional" in base and "destabilising" in base
    damped = json.loads(invoke("critical-speeds", "--strut-outer-length", "1.4", "--load", "160000", "--set",
                               "C_sh=3000", "--json").stdout)
    plain = json.loads(invoke("critical-speeds", "--strut-outer-length", "1.4", "--load", "160000", "--json").stdout)
    assert damped["crossings"] != plain["crossings"]


def test_hopf_json_and_pictures(tmp_path):
    png, svg = tmp_path / "h.png", tmp_path / "h.svg"
    out = invoke("hopf", "--gear", "paper-nlg", "--strut-outer-length", "1.688", "--x", "speed:2:200", "--y",
                 "load:10000:600000", "--json", "--png", str(png), "--svg", str(svg))
    d = json.loads(out.stdout)
    assert set(d) >= {"curves", "double_hopf"}
    assert any(c["closed"] for c in d["curves"]) and any(not c["closed"] for c in d["curves"])
    for c in d["curves"]:
        assert set(c) >= {"label", "closed", "points"}
        assert c["label"] in ("torsional", "lateral") and isinstance(c["closed"], bool)
        assert all(len(p) == 2 and 2.0 - 1e-9 <= p[0] <= 200.0 + 1e-9 for p in c["points"])
    assert len(d["double_hopf"]) >= 2 and all(len(p) == 2 for p in d["double_hopf"])
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and png.stat().st_size > 10_000
    assert b"<svg" in svg.read_bytes()[:400]


def test_hopf_other_axes_and_human_output():
    out = invoke("hopf", "--x", "speed:2:250", "--y", "l1:1.2:1.8", "--load", "160000", "--max-step", "0.03")
    assert "curve 0" in out.stdout and "double Hopf" in out.stdout
    d = json.loads(invoke("hopf", "--x", "speed:2:200", "--y", "C_sh:0:2000", "--load", "160000",
                          "--max-step", "0.05", "--json").stdout)
    assert d["y"]["name"] == "C_sh" and d["curves"]


def test_map_json_and_picture(tmp_path):
    png = tmp_path / "m.png"
    d = json.loads(invoke("map", "--x", "speed:2:200", "--y", "load:10000:600000", "--strut-outer-length", "1.688",
                          "--nx", "25", "--ny", "15", "--json", "--png", str(png)).stdout)
    assert len(d["classification"]) == 15 and len(d["classification"][0]) == 25
    assert set(v for row in d["classification"] for v in row) <= {0, 1, 2, 3}
    assert set(d) >= {"curves", "double_hopf", "least_damping_ratio", "classes"}
    assert png.stat().st_size > 10_000
    human = invoke("map", "--nx", "10", "--ny", "10", "--no-curves").stdout
    assert "stable" in human and "% of the box" in human


@pytest.mark.parametrize("args", [
    ("critical-speeds", "--speed-range", "0:100"),
    ("critical-speeds", "--speed-range", "fast"),
    ("hopf", "--x", "nonsense:1:2"),
    ("hopf", "--x", "speed:200:2"),
    ("hopf", "--x", "speed:2:200", "--y", "speed:3:4"),
    ("hopf", "--x", "speed:2:200", "--y", "load:1e4:6e5", "--load", "1e5"),
    ("hopf", "--x", "speed:2:200", "--y", "C_sh:0:10", "--set", "C_sh=5"),
    ("map", "--nx", "1"),
])
def test_bad_input_one_clear_line(args):
    assert_one_clear_error(run(*args))

"""The science-core CLI: JSON shapes, human output and one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys

import pytest

from calibration.gear import load_gear, strut_stiffness
from tests.service.cli.cli_support import assert_one_clear_error


def run(*args: str) -> subprocess.CompletedProcess:
    code = "from service.cli import main; main()"
    return subprocess.run([sys.executable, "-c", code, *args], capture_output=True, text=True, timeout=120)


def test_stiffness_json():
    out = run("stiffness", "--gear", "paper-nlg", "--strut-outer-length", "1.688", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert set(d) == {"strut_outer_length", "k_phi", "k_theta"}
    k_phi, k_theta = strut_stiffness(load_gear("paper-nlg"), 1.688)
    assert d["strut_outer_length"] == 1.688
    assert d["k_phi"] == pytest.approx(float(k_phi)) and d["k_theta"] == pytest.approx(float(k_theta))


@pytest.mark.parametrize("variant", ["paper", "printed", "physical"])
def test_modes_json_all_variants(variant):
    out = run("modes", "--gear", "paper-nlg", "--variant", variant, "--speed", "50", "--load", "50000",
              "--strut-outer-length", "1.688", "--json")
    assert out.returncode == 0, out.stderr
    d = json.loads(out.stdout)
    assert isinstance(d["stable"], bool)
    assert len(d["eigenvalues"]) == 6
    assert d["modes"] and all(m["label"] in ("torsional", "lateral") for m in d["modes"])
    assert d["stable"] is (variant == "paper")  # paper: point A stable; printed is unstable almost everywhere


def test_modes_set_override_changes_answer():
    base = json.loads(run("modes", "--speed", "50", "--load", "50000", "--json").stdout)
    damped = json.loads(run("modes", "--speed", "50", "--load", "50000", "--set", "C_sh=2000",
                            "--set", "k_lambda=0.3", "--json").stdout)
    assert damped["eigenvalues"] != base["eigenvalues"]


def test_modes_gear_by_path(tmp_path):
    from calibration.gear import GEAR_DIR

    path = tmp_path / "copy.toml"
    path.write_text((GEAR_DIR / "paper-nlg.toml").read_text())
    out = run("modes", "--gear", str(path), "--speed", "50", "--load", "50000", "--json")
    assert out.returncode == 0 and json.loads(out.stdout)["stable"] is True


def test_human_readable_default():
    out = run("modes", "--speed", "50", "--load", "50000")
    assert out.returncode == 0
    assert "STABLE" in out.stdout and "torsional" in out.stdout and "Hz" in out.stdout


@pytest.mark.parametrize("args", [
    ("modes", "--gear", "no-such-gear"),
    ("modes", "--speed", "-3"),
    ("modes", "--speed", "fast"),
    ("modes", "--set", "nonsense=1"),
    ("modes", "--set", "C_sh=abc"),
    ("modes", "--set", "E=210"),
    ("modes", "--variant", "other"),
    ("stiffness", "--strut-outer-length", "0"),
])
def test_bad_input_one_clear_line(args):
    assert_one_clear_error(run(*args))


def test_help_keeps_units_in_brackets():
    """Units in brackets survive the help renderer (rich markup would eat ``[m]`` and ``[m/s]``)."""
    from typer.testing import CliRunner

    from service.cli import app

    out = CliRunner().invoke(app, ["predict", "--help"], terminal_width=200)
    assert out.exit_code == 0, out.output
    assert "Strut outer-cylinder length L1 [m]" in out.output
    assert "Speed V [m/s]" in out.output


@pytest.mark.parametrize("args", [("stiffness", "--l1", "1.688"), ("modes", "--l1", "1.688"),
                                  ("ingest", "x.uff", "--fs", "2000")])
def test_the_removed_aliases_are_unknown_options(args):
    out = run(*args)
    removed = next(a for a in args if a.startswith("--"))
    assert out.returncode == 2 and f"No such option: {removed}" in out.stderr, out.stderr


def test_paper_check_prints_the_papers_check_points():
    out = run("paper-check")
    assert out.returncode == 0, out.stderr
    assert "V [m/s]   F_z [kN]   L1 [m]   verdict" in out.stdout
    rows = [ln for ln in out.stdout.splitlines() if "zeta =" in ln]
    assert len(rows) == 8 and rows[0].split()[:3] == ["50.0", "50.0", "1.688"]
    assert run("main").returncode == 2  # the command's former name

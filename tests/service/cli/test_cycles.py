"""``shimmylab limit-cycles``: the branches of the science layer, as text and JSON, and its bad input."""

from __future__ import annotations

import json

import pytest
from typer.testing import CliRunner

from calibration.cycles import limit_cycles
from calibration.gear import load_gear
from service.cli import app
from tests.service.cli.cli_support import run_main


def invoke(*args: str):
    return CliRunner().invoke(app, list(args))


def test_limit_cycles_json_equals_the_science_layer(tmp_path):
    png = tmp_path / "cycles.png"
    out = invoke("limit-cycles", "--gear", "bench-uav", "--load", "150", "--speed-range", "5:20", "--points", "6",
                 "--json", "--png", str(png))
    assert out.exit_code == 0, out.output
    doc = json.loads(out.output)
    direct = limit_cycles(load_gear("bench-uav"), (5.0, 20.0), max_points=6, load=150.0).to_dict()
    assert [b["hopf"]["parameter"] for b in doc["branches"]] == [b["hopf"]["parameter"] for b in direct["branches"]]
    got = [pt["amplitudes"]["velocity"] for b in doc["branches"] for pt in b["points"]]
    want = [pt["amplitudes"]["velocity"] for b in direct["branches"] for pt in b["points"]]
    assert got == pytest.approx(want, rel=1e-12) and len(got) == 6
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_limit_cycles_text_and_errors():
    out = invoke("limit-cycles", "--gear", "bench-uav", "--load", "150", "--speed-range", "5:20", "--points", "4")
    assert out.exit_code == 0, out.output
    assert "torsional Hopf point at 14.5" in out.output and "reached the budget of 4 points" in out.output
    bad = invoke("limit-cycles", "--gear", "bench-uav", "--speed-range", "0:20")
    assert bad.exit_code != 0
    none = CliRunner().invoke(app, ["limit-cycles", "--gear", "paper-nlg", "--speed-range", "30:80"])
    assert none.exit_code != 0 and "no Hopf point" in str(none.exception or none.output)


def test_limit_cycles_bad_spot_and_png_path_are_one_line_errors(tmp_path, capsys):
    """A vibrometer spot that is not a positive distance, and a PNG in a directory that does not exist, are refused
    before any branch is computed, as one-line errors (exit code 2), not tracebacks or NaN amplitudes."""
    for args, text in ((["--z-m", "-1"], "--z-m -1.0"), (["--z-m", "nan", "--json"], "--z-m nan"),
                       (["--png", str(tmp_path / "missing" / "x.png")], "does not exist")):
        code, err = run_main(["limit-cycles", "--gear", "paper-nlg", "--speed-range", "2:10", "--points", "3", *args],
                             capsys)
        assert code == 2 and text in err and "Traceback" not in err, err


def test_limit_cycles_outside_the_envelope_are_refused_unless_extrapolated():
    """As the REST API: a speed range past the bench gear's envelope (5-20 m/s) is refused with the envelope in the
    message, and computed, marked extrapolated, with --extrapolate."""
    from service.conditions import OutsideEnvelopeError

    args = ["limit-cycles", "--gear", "bench-uav", "--load", "150", "--speed-range", "5:30", "--points", "4", "--json"]
    out = CliRunner().invoke(app, args)
    assert isinstance(out.exception, OutsideEnvelopeError), (out.output, out.exception)
    assert "speed = 30 m/s is outside the envelope of gear 'bench-uav'" in str(out.exception)
    assert "pass --extrapolate to compute anyway" in str(out.exception)
    ok = invoke(*args, "--extrapolate")
    assert ok.exit_code == 0, ok.output
    doc = json.loads(ok.output)
    assert doc["extrapolated"] is True and doc["branches"]
    inside = json.loads(invoke("limit-cycles", "--gear", "bench-uav", "--load", "150", "--speed-range", "5:20",
                               "--points", "4", "--json").output)
    assert inside["extrapolated"] is False


def test_limit_cycles_under_a_calibration_print_the_band(calibrated_url):
    """With --calibration the orbits are those of the calibrated coefficients and each carries the standard
    deviations of its amplitudes (as the REST API's), printed beside them, or none with the reason (near the Hopf
    point); without it no band is printed."""
    args = ["limit-cycles", "--gear", "bench-uav", "--load", "150", "--speed-range", "5:20", "--points", "20",
            "--calibration", "latest", "--url", calibrated_url]
    doc = json.loads(invoke(*args, "--json").output)
    (branch,) = doc["branches"]
    assert doc["calibration"] == "latest"
    banded = [pt for pt in branch["points"] if pt["amplitude_std"] is not None]
    assert banded and all(pt["amplitude_std"]["theta"] > 0 and pt["amplitude_note"] is None for pt in banded)
    assert all("Hopf point" in pt["amplitude_note"] for pt in branch["points"][:3])     # the first orbits: no band
    text = invoke(*args, "--every", "1").output
    assert "std theta [mrad]" in text and "(calibration latest)" in text and "(no band)" in text
    last = branch["points"][-1]
    assert f"{1e3 * last['amplitude_std']['theta']:.4f}" in text
    plain = invoke("limit-cycles", "--gear", "bench-uav", "--load", "150", "--speed-range", "5:20", "--points", "5")
    assert plain.exit_code == 0 and "std theta" not in plain.output and "(nominal coefficients)" in plain.output
    bad = invoke(*args[:-4], "--calibration", "999999", "--url", calibrated_url)
    assert bad.exit_code != 0


def test_limit_cycles_calibration_refuses_set_and_another_variant(calibrated_url, capsys):
    """The calibration's stored gear, coefficients and variant are used as they are: --set beside --calibration,
    and a --variant other than the calibration's, are one-line errors, not a band of another model."""
    args = ["limit-cycles", "--gear", "bench-uav", "--load", "150", "--speed-range", "5:20", "--points", "3",
            "--calibration", "latest", "--url", calibrated_url]
    code, err = run_main([*args, "--set", "k_lambda=2.0"], capsys)
    assert code == 2 and "--set cannot be combined with --calibration" in err, err
    mine = _variant(args)
    other = next(v for v in ("paper", "printed", "physical") if v != mine)
    code, err = run_main([*args, "--variant", other], capsys)
    assert code == 2 and f"--variant {other} differs from the variant" in err, err
    same = invoke(*args, "--variant", mine, "--json")
    assert same.exit_code == 0, same.output


def _variant(args: list[str]) -> str:
    """The variant the command reports for ``args`` (its first line names it in brackets)."""
    first = invoke(*args).output.splitlines()[0]
    return first.split("[", 1)[1].split("]", 1)[0]

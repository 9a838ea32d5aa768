"""The bundled synthetic bench dataset (service.bench_data) and the CLI/picture layer of the time histories.

The dataset checks read the committed ``data/bench`` files back with pyuff and compare them bit for bit
with a fresh run of the generator at the seeds the manifest lists.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import pyuff
from typer.testing import CliRunner

from calibration.gear import load_gear
from calibration.synth import nominal_truth, synth_record
from service.bench_data import SETTINGS, SPEEDS, run_table, sha256_file, write_bench_dataset, write_uff58b
from service.cli import app

BENCH_DIR = Path(__file__).resolve().parents[2] / "data" / "bench"


@pytest.fixture(scope="module")
def manifest() -> dict:
    return json.loads((BENCH_DIR / "manifest.json").read_text(encoding="utf-8"))


def test_manifest_lists_12_synthetic_runs_with_the_truth(manifest):
    assert manifest["synthetic"] is True and "synthetic" in manifest["warning"].lower()
    assert "not measured" in manifest["warning"]
    assert manifest["gear"] == "bench-uav" and manifest["variant"] == "paper"
    assert manifest["truth"] == nominal_truth(load_gear("bench-uav")).as_dict()
    assert manifest["truth"] == {"k_lambda": 1.0, "c_theta": 0.3, "C_phi": 3.0, "q": 1e-6}    # BENCH.md 1.1
    gen = manifest["generator"]
    assert gen["module"] == "calibration.synth" and gen["integrator"] == "ETD2, h = 0.2 ms"
    assert gen["fs"] == 2000.0 and gen["duration"] == 60.0 and isinstance(gen["seed"], int)
    runs = manifest["runs"]
    assert len(runs) == 12
    assert [r["id"] for r in runs] == [f"{s}-V{int(v):02d}" for s in ("H1", "H2", "H3") for v in (5, 10, 15, 20)]
    grid = {(r["strut_outer_length"], r["speed"]) for r in runs}
    assert grid == {(length, v) for length in SETTINGS.values() for v in SPEEDS}
    for r in runs:
        assert r["format"] == "uff58b" and r["file"].endswith(".uff")
        assert (r["load"], r["p_L"], r["p_R"], r["z_m"]) == (70.0, 1.0, 1.0, 0.08)
        assert (r["quantity"], r["unit"], r["fs"], r["duration"]) == ("velocity", "m/s", 2000.0, 60.0)
        assert isinstance(r["seed"], int) and len(r["sha256"]) == 64
    assert len({r["seed"] for r in runs}) == 12
    (ex,) = manifest["examples"]
    assert ex["format"] == "csv" and ex["same_samples_as"] == "H1-V05.uff"


#: Where regenerated samples may differ from the bundled ones, as a fraction of the record's RMS: in the
#: first seconds (the stationary start x0 = factor of the Lyapunov covariance) and after them (the factor of
#: the nearly singular process-noise covariance Q_d). Both factors come from LAPACK ``eigh``, whose rounding
#: depends on the CPU (OpenBLAS picks its kernels at run time). Measured between two machines: up to 2.3 % of
#: the RMS in the first 5 s (the 5 m/s runs, least damped), decaying with the modes' damping to 2e-8-1.2e-4
#: after; another seed differs by 5-7 RMS, a 0.1 % change of a truth value by 1.6e-3-4.6e-3 after 5 s. The start
#: tolerance is 4x the one measured pair, the later one what still catches a 0.1 % truth change.
START_SECONDS, START_TOL, LATER_TOL = 5.0, 0.1, 1e-3


def test_bundled_files_read_back_bit_exactly(manifest):
    """Every UFF file: sha256 as listed (the bytes are bit-exact); pyuff reads float64 samples, and they are the
    generator's at the manifest's seed and truth, to the LAPACK rounding of its covariance factors."""
    gear = load_gear(manifest["gear"])
    for r in manifest["runs"]:
        path = BENCH_DIR / r["file"]
        assert sha256_file(path) == r["sha256"], r["id"]
        d = pyuff.UFF(str(path)).read_sets()
        assert d["type"] == 58 and d["binary"] == 1 and d["func_type"] == 1 and d["ord_data_type"] == 4
        assert d["ordinate_spec_data_type"] == 11 and d["ordinate_axis_units_lab"].strip() == "m/s"
        assert (d["rsp_node"], d["rsp_dir"]) == (r["node"], r["direction"])
        assert d["data"].dtype == np.float64 and d["num_pts"] == r["n_samples"] == 120000
        assert 1.0 / d["abscissa_inc"] == pytest.approx(r["fs"], rel=5e-6)     # 6 significant digits
        expected, _ = synth_record(gear, r["strut_outer_length"], r["speed"], load=r["load"], z_m=r["z_m"],
                                   fs=r["fs"], duration=r["duration"], seed=r["seed"], truth=manifest["truth"])
        rms = float(np.sqrt(np.mean(expected**2)))
        start = int(START_SECONDS * r["fs"])
        diff = np.abs(d["data"] - expected)
        assert diff[:start].max() <= START_TOL * rms, (r["id"], diff[:start].max() / rms)
        assert diff[start:].max() <= LATER_TOL * rms, (r["id"], diff[start:].max() / rms)


def test_bundled_csv_example_equals_its_uff(manifest):
    (ex,) = manifest["examples"]
    path = BENCH_DIR / ex["file"]
    assert sha256_file(path) == ex["sha256"]
    assert path.read_text(encoding="utf-8").splitlines()[0] == "time [s],velocity [m/s]"
    table = np.loadtxt(path, delimiter=",", skiprows=1)
    uff = pyuff.UFF(str(BENCH_DIR / ex["same_samples_as"])).read_sets()["data"]
    np.testing.assert_array_equal(table[:, 1], uff)
    np.testing.assert_array_equal(table[:, 0], np.arange(uff.size) / ex["fs"])


def test_readme_says_synthetic():
    text = (BENCH_DIR / "README.md").read_text(encoding="utf-8")
    assert "SYNTHETIC" in text and "shimmylab bench synth" in text


def test_write_dataset_round_trip_and_determinism(tmp_path):
    m1 = write_bench_dataset(tmp_path / "a", seed=7, fs=2000, duration=2.0)
    m2 = write_bench_dataset(tmp_path / "a", seed=7, fs=2000, duration=2.0)      # rewrite in place
    assert [r["sha256"] for r in m1["runs"]] == [r["sha256"] for r in m2["runs"]]
    on_disk = json.loads((tmp_path / "a" / "manifest.json").read_text())
    assert on_disk == m2 and len(on_disk["runs"]) == len(run_table()) == 12
    assert not list((tmp_path / "a").glob(".*partial"))
    for r in on_disk["runs"]:
        d = pyuff.UFF(str(tmp_path / "a" / r["file"])).read_sets()
        y, _ = synth_record("bench-uav", r["strut_outer_length"], r["speed"], fs=2000, duration=2.0, seed=r["seed"])
        np.testing.assert_array_equal(d["data"], y)


def test_uff_sampling_rate_25k_reads_back(tmp_path):
    y = np.random.default_rng(0).standard_normal(5000) * 1e-5
    path = tmp_path / "r.uff"
    write_uff58b(path, y, 25000.0)
    write_uff58b(path, y, 25000.0)                # a second write replaces, never appends
    sets = pyuff.UFF(str(path)).read_sets()
    assert isinstance(sets, dict)                 # one dataset in the file
    np.testing.assert_array_equal(sets["data"], y)
    assert 1.0 / sets["abscissa_inc"] == pytest.approx(25000.0, rel=5e-6)


# --- CLI and picture (service layer of calibration.simulate / calibration.synth) -------------------

runner = CliRunner()


def test_cli_bench_synth(tmp_path):
    out = tmp_path / "bench"
    res = runner.invoke(app, ["bench", "synth", "--out", str(out), "--duration", "1", "--fs", "2000", "--seed", "3",
                              "--no-progress", "--no-csv-example", "--json"])
    assert res.exit_code == 0, res.output
    m = json.loads(res.stdout)
    assert m["generator"]["seed"] == 3 and len(m["runs"]) == 12 and m["examples"] == []
    assert sorted(p.name for p in out.iterdir()) == sorted([r["file"] for r in m["runs"]] + ["manifest.json"])


def test_cli_simulate_json_csv_png(tmp_path):
    csv, png = tmp_path / "th.csv", tmp_path / "th.png"
    res = runner.invoke(app, ["simulate", "--gear", "paper-nlg", "--speed", "50", "--load", "100000",
                              "--strut-outer-length", "1.688", "--duration", "30", "--csv", str(csv), "--png", str(png),
                              "--json"])
    assert res.exit_code == 0, res.output
    d = json.loads(res.stdout)
    assert d["outcome"] == "limit-cycle" and d["linear"]["stable"] is False
    assert set(d["dofs"]) == {"theta", "phi", "Delta_L", "Delta_R"}
    assert all(d["dofs"][k]["amplitude"] > 0 and d["dofs"][k]["frequency_hz"] > 0 for k in d["dofs"])
    assert set(d["spectral_peaks"]) == set(d["dofs"]) and d["spectral_peaks"]["theta"]
    assert "convergence_time" in d["convergence"]
    table = np.loadtxt(csv, delimiter=",", skiprows=1)
    assert table.shape[1] == 7 and table[0, 5] == 0.01 and table[-1, 0] == pytest.approx(30.0)
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_cli_simulate_human_and_x0(tmp_path):
    res = runner.invoke(app, ["simulate", "--speed", "50", "--load", "50000", "--strut-outer-length", "1.388",
                              "--x0", "0,0,0,0,0.005,0.005", "--svg", str(tmp_path / "th.svg")])
    assert res.exit_code == 0, res.output
    assert "CONVERGING" in res.stdout and (tmp_path / "th.svg").read_text().lstrip().startswith("<?xml")


def test_plot_several_histories(tmp_path):
    from calibration.simulate import simulate
    from service.plots.timehistory import plot_time_histories, save_figure

    g = load_gear("paper-nlg")
    hs = [simulate(g, 2.0, speed=50.0, load=50e3, strut_outer_length=L1) for L1 in (1.688, 1.388)]
    fig = plot_time_histories(hs, spectrum=True)
    assert len(fig.axes) == 10
    assert save_figure(fig, tmp_path / "x.png").stat().st_size > 10_000

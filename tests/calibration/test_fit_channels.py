"""Calibration over every feature of multi-channel (scan) runs: recovery, default vary set, report."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.bench import BenchRuns, Channel
from calibration.features import ChannelRecord, measure_channels
from calibration.fit import CalibrationError, MeasuredChannels, calibrate, default_vary, select_features
from calibration.synth import synth_run

#: A truth that is not the gear file's, and seeds not used by the bundled data.
TRUTH = {"k_lambda": 0.85, "c_theta": 0.33, "C_phi": 3.6, "q": 1.3e-6}
#: Fast form of the recovery check of benchmarks/bench_scan_recovery.py: 6 runs (2 strut lengths x 3 speeds) of
#: 60 s instead of 12 of 180 s, so the SEs are about 2.5x those of the benchmark.
GRID = [(L, V) for L in (0.17, 0.11) for V in (5.0, 10.0, 20.0)]


@pytest.fixture(scope="module")
def scan_items(bench_gear):
    """The runs and each channel's role, main and bending features (:class:`calibration.features.Features`)."""
    recs, roles, mains, bends = [], [], [], []
    for i, (L, V) in enumerate(GRID):
        y, meta = synth_run(bench_gear, L, V, channels=[("lateral", 0.08), ("torsion", 0.05)], fs=2000,
                            duration=60.0, seed=31337 + i, truth=TRUTH)
        for cf in measure_channels([ChannelRecord("lateral", 0.08, y[:, 0], 2000.0),
                                    ChannelRecord("torsion", 0.05, y[:, 1], 2000.0)], strut_below_clamp=L + 0.08):
            roles.append(cf.role)
            mains.append(cf.main)
            bends.append(cf.bending)
        recs.append({"strut_outer_length": L, "speed": V, "id": f"{L}-{V}",
                     "channels": [Channel("lateral", 0.08, label=1), Channel("torsion", 0.05, label=2)]})
    return BenchRuns.from_records(bench_gear, recs), roles, mains, bends


@pytest.fixture(scope="module")
def scan(scan_items):
    runs, roles, mains, bends = scan_items
    return runs, MeasuredChannels.from_features(roles, mains, bends)


@pytest.fixture(scope="module")
def full_fit(bench_gear, scan):
    runs, measured = scan
    start = {"k_lambda": 0.6 * 0.85, "c_theta": 1.4 * 0.33, "C_phi": 1.5 * 3.6, "q": 0.65 * 1.3e-6}  # BENCH.md 9
    return calibrate(bench_gear, runs, measured, start=start)


def test_all_four_coefficients_recovered_from_scan_runs(full_fit):
    assert set(full_fit.parameters) == {"k_lambda", "c_theta", "C_phi", "q"}
    assert full_fit.success
    for name, est in full_fit.parameters.items():
        assert est.stderr is not None
        assert abs(est.value - TRUTH[name]) < 2.5 * est.stderr, (name, est.value, est.stderr)
    rel = {n: e.stderr / e.value for n, e in full_fit.parameters.items()}
    # 6 x 60 s: the 12 x 180 s goals (2 / 3 / 3 %) scaled by ~2.5
    assert rel["k_lambda"] < 0.05 and rel["C_phi"] < 0.075 and rel["q"] < 0.075
    # the 12 x 180 s goal "within 1 %" scaled by the same ~2.5 (c_theta also carries the linear prediction's
    # known +0.5..1.4 % model-form bias against nonlinear records, BENCH.md 9.1 / 10.1)
    assert abs(full_fit.parameters["c_theta"].value / TRUTH["c_theta"] - 1) < 0.025


def test_report_says_which_feature_pins_which_coefficient(full_fit):
    d = full_fit.to_dict()
    json.dumps(d)
    pins = d["identifiability"]["pinned_by"]
    assert any(p["feature"].startswith("torsion.") for p in pins["q"])        # k_lambda-free amplitude
    assert any(p["feature"].startswith("bending.") for p in pins["C_phi"])    # the bending peak
    words = " ".join(d["identifiability"]["pinning"])
    assert "C_phi: SE" in words and "pinned by" in words
    row = d["residuals"][0]
    kinds = {k for ch in row["channels"] for k in ch["residuals"]}
    assert {"lateral.amplitude", "bending.zeta", "torsion.amplitude"} <= kinds
    assert row["channels"][1]["channel"] == 2 and row["channels"][0]["predicted"]["bending_frequency_hz"] > 100


def test_main_features_only_keep_todays_vary_set_and_say_what_is_missing(bench_gear, scan):
    runs, measured = scan
    res = calibrate(bench_gear, runs, measured, features="main")
    assert tuple(res.parameters) == ("k_lambda", "c_theta", "q")
    assert res.fixed["C_phi"] == pytest.approx(3.0)       # the gear's value, not identifiable here
    assert set(res.features) == {"lateral.frequency", "lateral.amplitude", "lateral.zeta"}
    assert any("k_lambda and q are strongly correlated" in w for w in res.warnings)


def test_default_vary_rule_and_feature_selection():
    assert default_vary(select_features("main")) == ("k_lambda", "c_theta", "q")
    assert default_vary(select_features("torsion")) == ("k_lambda", "c_theta", "q")
    assert default_vary(select_features("main,bending")) == ("k_lambda", "c_theta", "C_phi", "q")
    assert default_vary(select_features(["main", "bending", "torsion"])) == ("k_lambda", "c_theta", "C_phi", "q")
    assert select_features("bending.zeta,lateral.amplitude") == ("bending.zeta", "lateral.amplitude")
    with pytest.raises(CalibrationError, match="unknown feature 'bend'"):
        select_features("bend")


def test_selecting_a_feature_the_runs_lack_is_refused(bench_gear, scan):
    runs, measured = scan
    lateral_only = MeasuredChannels(*(getattr(measured, f) for f in (
        "role", "frequency_hz", "frequency_std", "amplitude", "amplitude_std", "zeta", "zeta_std", "resolved")),
        *(np.full(measured.size, np.nan) for _ in range(6)), np.zeros(measured.size, dtype=bool))
    with pytest.raises(CalibrationError, match="bending.frequency"):
        calibrate(bench_gear, runs, lateral_only, features="bending")
    wrong = BenchRuns.from_records(bench_gear, [{"strut_outer_length": 0.17, "speed": 5.0}])
    with pytest.raises(CalibrationError, match="do not match"):
        calibrate(bench_gear, wrong, measured)


def test_prediction_block_has_bending_and_torsion_features_with_std(bench_gear, full_fit):
    from calibration.predict import Condition, predict

    p = predict(bench_gear, full_fit, Condition(0.14, 12.0, z_m=0.08), speed_range=(10.0, 14.0))["predicted"]
    b, t = p["bending"], p["torsion"]
    assert b["available"] and 220 < b["frequency_hz"] < 240          # H2 bending mode (BENCH.md 1.3: 229.6 Hz)
    assert 0 < b["zeta_std"] < b["zeta"] and b["amplitude_std"] > 0
    assert t["radius"] == 0.05 and 9.5 < t["frequency_hz"] < 11.0 and 0 < t["amplitude_std"] < t["amplitude"]
    json.dumps(p)


def _edge(features):
    """A main feature set as an ``edge`` record stores it: the coarse f_d, A_d, no uncertainties, no zeta."""
    d = {k: getattr(features, k) for k in ("frequency_hz", "amplitude", "resolved")}
    return {**d, "frequency_std": None, "amplitude_std": None, "zeta": None, "zeta_std": None, "resolved": False,
            "flags": ["edge"]}


def test_an_edge_main_feature_loses_that_feature_only(bench_gear, scan_items, full_fit):
    """Run 0's lateral main peak is at the band edge: its bending features and its torsion channel still count,
    and the report says what was left out and why."""
    runs, roles, mains, bends = scan_items
    mains = [_edge(mains[0]), *mains[1:]]
    measured = MeasuredChannels.from_features(roles, mains, bends)
    assert measured.readable()[0].tolist() == [False, False, False, True, True, True]
    res = calibrate(bench_gear, runs, measured, start=TRUTH)
    assert set(res.parameters) == {"k_lambda", "c_theta", "C_phi", "q"}
    assert res.ndata == full_fit.ndata - 3              # the three lateral main features of run 0, nothing else
    chans = res.residuals[0]["channels"]
    assert set(chans[0]["residuals"]) == {"bending.frequency", "bending.amplitude", "bending.zeta"}
    assert set(chans[1]["residuals"]) == {"torsion.frequency", "torsion.amplitude", "torsion.zeta"}
    assert res.residuals[0]["frequency"] is None and res.residuals[1]["frequency"] is not None
    counted = [k for r in res.residuals for ch in r["channels"] for k in ch["residuals"]]
    assert len(counted) == res.ndata
    assert res.left_out == [{"run": runs.ids[0], "channel": 1, "role": "lateral", "feature": f"lateral.{k}",
                             "reason": "edge: no valid peak"} for k in ("frequency", "amplitude", "zeta")]
    assert res.to_dict()["left_out"] == res.left_out
    words = [w for w in res.warnings if "left out" in w]
    assert len(words) == 1 and "lateral.frequency, lateral.amplitude, lateral.zeta of run 0.17-5.0 channel 1 " \
        "(edge: no valid peak)" in words[0]
    for name, est in res.parameters.items():        # still a calibration
        assert abs(est.value - TRUTH[name]) < 3 * est.stderr, name
    assert full_fit.left_out == [] and not any("left out" in w for w in full_fit.warnings)


def test_a_calibration_needs_one_residual_per_parameter_plus_one(bench_gear, scan_items):
    runs, roles, mains, bends = scan_items
    mains = [_edge(m) if i % 2 == 0 and i < 6 else m for i, m in enumerate(mains)]  # lateral of runs 0, 1, 2
    measured = MeasuredChannels.from_features(roles, mains, bends)
    # lateral f_d of runs 3-5 only: 3 residuals for k_lambda, c_theta, q
    with pytest.raises(CalibrationError, match=r"3 feature residuals cannot determine 3 parameters: .* at least 4"
                                               r".*edge: no valid peak"):
        calibrate(bench_gear, runs, measured, features="lateral.frequency")

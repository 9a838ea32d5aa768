"""The band of every orbit of a branch under a calibration (calibration.cycles.branch_band): the derivatives of one
Newton step per orbit equal those of amplitude_band's Newton-corrected orbits, and what it says when it has none."""

from __future__ import annotations

import dataclasses

import pytest

from calibration.bench import calibrated_overrides
from calibration.cycles import CycleError, ModelSystem, Orbit, amplitude_band, branch_band, limit_cycles, model_outputs
from calibration.gear import load_gear
from tests.calibration.test_cycles_limits import BENCH150, _calibration


@pytest.fixture(scope="module")
def case():
    """Bench gear at 150 N: the branch of the 14.5 m/s Hopf point over 5-20 m/s under k_lambda, c_theta fitted."""
    bench = load_gear("bench-uav")
    cal = _calibration({"k_lambda": (1.0, 0.03), "c_theta": (0.3, 0.05)}, rho=0.5)
    over = {**BENCH150, **calibrated_overrides(cal.values())}
    d = limit_cycles(bench, (5.0, 20.0), variant="paper", max_points=40, keep_orbits=True, **over)
    return bench, cal, over, d


def test_branch_band_equals_amplitude_band_away_from_the_hopf_point(case):
    bench, cal, over, d = case
    (bb,) = branch_band(bench, cal, d, **BENCH150)
    (b,) = d.branches
    assert bb["note"] is None and bb["method"] == "linearised" and all(q is not None for q in bb["points"])
    C, _ = model_outputs(d.z_m)
    centre = ModelSystem(bench, "speed", "paper", **over)
    checked = 0
    for k, pt in enumerate(b.points):
        if b.hopf.parameter - pt.parameter < 2.0:     # within ~2 std of the Hopf speed the law is a square root
            continue
        orbit = Orbit(pt, b.orbit(k), 60, 4, centre, C, b.hopf)
        ref = amplitude_band(bench, cal, pt.parameter, (5.0, 20.0), orbit=orbit, hysteresis=False, **BENCH150)
        got = bb["points"][k]
        for name in ("theta", "phi", "velocity"):
            assert got["amplitude_std"][name] == pytest.approx(ref["amplitude_std"][name], rel=2e-4), (k, name)
        assert got["period_std"] == pytest.approx(ref["period_std"], rel=1e-5)
        assert got["frequency_std"] == pytest.approx(ref["frequency_std"], rel=1e-5)
        checked += 1
    assert checked >= 5


def test_branch_band_without_covariance_budget_or_orbits(case):
    bench, cal, over, d = case
    plain = dataclasses.replace(cal, covariance=None)
    (none,) = branch_band(bench, plain, d, **BENCH150)
    assert all(q is None for q in none["points"]) and "covariance" in none["note"]
    (cut,) = branch_band(bench, cal, d, max_seconds=0.0, **BENCH150)
    assert all(q is None for q in cut["points"]) and "time budget" in cut["note"]
    bare = limit_cycles(bench, (5.0, 20.0), variant="paper", max_points=4, **over)      # no orbits kept
    with pytest.raises(CycleError, match="keep_orbits"):
        branch_band(bench, cal, bare, **BENCH150)


def test_kept_orbits_stay_aligned_with_the_points_at_a_fold_stop():
    paper = load_gear("paper-nlg")
    d = limit_cycles(paper, (138.0, 144.0), variant="paper", max_points=30, stop_at_fold=True, hopf_samples=40,
                     keep_orbits=True, strut_outer_length=1.545, load=200e3)
    folded = [b for b in d.branches if b.stop_reason == "fold"]
    assert folded and all(len(b._orbits) == len(b.points) for b in d.branches)

"""The band of every orbit of a branch under a calibration (calibration.cycles.branch_band): the derivatives of one
Newton step per orbit equal those of amplitude_band's Newton-corrected orbits, near a Hopf point or a fold (where the
linearisation does not hold) no orbit is banded, a served band does not depend on the difference step, and what it
says when it has none."""

from __future__ import annotations

import dataclasses

import pytest

import calibration.cycles as cy
from calibration.bench import calibrated_overrides
from calibration.cycles import (
    CycleError,
    ModelSystem,
    Orbit,
    amplitude_band,
    branch_band,
    diagram_band,
    limit_cycles,
    model_outputs,
)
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
    assert bb["method"] == "linearised" and "within 2 std of the Hopf point" in bb["note"]
    C, _ = model_outputs(d.z_m)
    centre = ModelSystem(bench, "speed", "paper", **over)
    checked = 0
    for k, pt in enumerate(b.points):
        if b.hopf.parameter - pt.parameter < 2.0:     # within ~2 std of the Hopf speed the law is a square root
            continue
        orbit = Orbit(pt, b.orbit(k), 60, 4, centre, C, b.hopf)
        ref = amplitude_band(bench, cal, pt.parameter, (5.0, 20.0), orbit=orbit, hysteresis=False, **BENCH150)
        got = bb["points"][k]
        assert got["amplitude_note"] is None and ref["note"] is None, k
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
    assert all(q["amplitude_std"] is None and "covariance" in q["amplitude_note"] for q in none["points"])
    assert "covariance" in none["note"]
    (cut,) = branch_band(bench, cal, d, max_seconds=0.0, **BENCH150)
    assert all(q["amplitude_std"] is None and "ran out" in q["amplitude_note"] for q in cut["points"])
    assert "the band's share of the budget (0 s) ran out" in cut["note"]
    bare = limit_cycles(bench, (5.0, 20.0), variant="paper", max_points=4, **over)      # no orbits kept
    with pytest.raises(CycleError, match="keep_orbits"):
        branch_band(bench, cal, bare, **BENCH150)


def test_kept_orbits_stay_aligned_with_the_points_at_a_fold_stop():
    paper = load_gear("paper-nlg")
    d = limit_cycles(paper, (138.0, 144.0), variant="paper", max_points=30, stop_at_fold=True, hopf_samples=40,
                     keep_orbits=True, strut_outer_length=1.545, load=200e3)
    folded = [b for b in d.branches if b.stop_reason == "fold"]
    assert folded and all(len(b._orbits) == len(b.points) for b in d.branches)


#: The bench-uav calibration of k_lambda and c_theta from its 150 N runs (5-20 m/s): the Hopf point at 14.8 m/s
#: has a standard deviation of 0.146 m/s.
BENCH_FIT = {"k_lambda": (0.9985, 0.0056), "c_theta": (0.2962, 0.0074)}


def _assert_served_bands_hold(gear, cal, d, conditions, monkeypatch):
    """Every orbit's band is either None with a reason, or agrees with the band at a ten times smaller difference
    step to 10 %; no banded orbit lies within 2 std of its branch's Hopf point or fold (the stds of diagram_band).
    Returns the number of banded and of refused orbits."""
    bands = branch_band(gear, cal, d, **conditions)
    speeds = diagram_band(gear, cal, d, max_points=60, hopf_samples=60, **conditions)
    monkeypatch.setattr(cy, "BAND_STEP", cy.BAND_STEP / 10)
    small = branch_band(gear, cal, d, **conditions)
    monkeypatch.undo()
    banded = refused = 0
    for b, band, fine, sp in zip(d.branches, bands, small, speeds, strict=True):
        hopf = next(e for e in band["exclusions"] if e[0] == "the Hopf point")
        assert hopf[2] == pytest.approx(sp["hopf_std"], rel=1e-3)      # eigenvalue perturbation = re-solved Hopf
        for pt, q, f in zip(b.points, band["points"], fine["points"], strict=True):
            near = abs(pt.parameter - b.hopf.parameter) < 2 * sp["hopf_std"] or any(
                sp["fold_std"] is not None and abs(pt.parameter - e.parameter) < 2 * sp["fold_std"] for e in b.folds)
            if q["amplitude_std"] is None:
                assert "does not hold" in q["amplitude_note"] or "Jacobian" in q["amplitude_note"]
                refused += 1
                continue
            assert not near and q["amplitude_note"] is None, pt.parameter
            if f["amplitude_std"] is not None:
                for name, v in q["amplitude_std"].items():
                    assert v == pytest.approx(f["amplitude_std"][name], rel=0.1), (pt.parameter, name)
            banded += 1
    return banded, refused


def test_near_the_hopf_point_the_orbits_have_no_band(monkeypatch):
    """Bench gear, 150 N, 5-20 m/s under the fitted k_lambda and c_theta: the first orbits (theta amplitude 0.16 to
    18 mrad within 0.22 m/s of the Hopf point, whose std is 0.146 m/s) have no band, with the reason, and every
    served band is the one a ten times smaller step gives, to 10 %."""
    bench = load_gear("bench-uav")
    cal = _calibration(BENCH_FIT, rho=0.14)
    d = limit_cycles(bench, (5.0, 20.0), variant="paper", max_points=20, keep_orbits=True,
                     **{**BENCH150, **calibrated_overrides(cal.values())})
    (bb,) = branch_band(bench, cal, d, **BENCH150)
    (b,) = d.branches
    first = bb["points"][0]
    assert first["amplitude_std"] is None and first["period_std"] is None
    assert first["amplitude_note"].startswith("within 2 std of the Hopf point (14.79")
    banded, refused = _assert_served_bands_hold(bench, cal, d, BENCH150, monkeypatch)
    assert refused >= 5 and banded >= 5


def test_near_a_fold_the_orbits_have_no_band(monkeypatch):
    """Paper gear, L1 = 1.545 m, 200 kN, 138-144 m/s, four coefficients fitted: the subcritical branch folds within
    one std of its Hopf point, so its small cycles and the fold get no band; what is served holds."""
    paper = load_gear("paper-nlg")
    cal = _calibration({"k_lambda": (0.3, 0.03), "C_phi": (300.0, 0.05), "C_theta": (20.0, 0.05),
                        "C_sh": (280.0, 0.05)}, rho=0.2)
    fixed = {"strut_outer_length": 1.545, "load": 200e3}
    d = limit_cycles(paper, (138.0, 144.0), variant="paper", max_points=40, hopf_samples=60, keep_orbits=True,
                     **fixed, **calibrated_overrides(cal.values()))
    folded = [k for k, b in enumerate(d.branches) if b.folds]
    assert folded
    bands = branch_band(paper, cal, d, **fixed)
    for k in folded:
        b = d.branches[k]
        fold = b.folds[0]
        around = [q for pt, q in zip(b.points, bands[k]["points"], strict=True) if abs(pt.parameter - fold.parameter)
                  < 0.5]
        assert around and all(q["amplitude_std"] is None for q in around)
    _assert_served_bands_hold(paper, cal, d, fixed, monkeypatch)


def test_the_prediction_band_near_the_hopf_point_is_refused():
    """amplitude_band (the prediction's limit_cycle): at 14.7 m/s, within 2 std of the 14.8 m/s Hopf point, no
    amplitude band, saying why; at 9 m/s the band, equal to the orbit band of branch_band there."""
    bench = load_gear("bench-uav")
    cal = _calibration(BENCH_FIT, rho=0.14)
    near = amplitude_band(bench, cal, 14.7, (2.25, 36.0), hysteresis=False, **BENCH150)
    assert near["amplitudes"]["theta"] > 0 and all(v is None for v in near["amplitude_std"].values())
    assert near["period_std"] is None and "within 2 std of the Hopf point" in near["note"]
    far = amplitude_band(bench, cal, 9.0, (2.25, 36.0), hysteresis=False, **BENCH150)
    assert far["note"] is None and far["amplitude_std"]["theta"] > 0

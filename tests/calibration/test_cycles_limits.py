"""Limit-cycle branches, continued: how far past each Hopf point of the two gears the first-Lyapunov amplitude law
holds, the hysteresis speed (a fold where a stable cycle turns), a diagram with a degenerate Hopf point, and the
amplitude band under a calibration."""

from __future__ import annotations

import dataclasses
import functools
import json
import math
from typing import NamedTuple

import numpy as np
import pytest
from numpy.polynomial import polynomial as npoly
from scipy.stats import norm, qmc

from calibration.bench import calibrated_overrides
from calibration.cycles import (
    BAUTIN_LIMIT,
    ModelSystem,
    OdeSystem,
    SingularJacobianError,
    amplitude_band,
    continue_cycles,
    hopf_start,
    limit_cycles,
    model_outputs,
    orbit_at,
)
from calibration.fit import CalibrationResult, ParameterEstimate
from calibration.gear import load_gear
from calibration.hopf import critical_speeds

# ---------------------------------------------------------------------------------------------
# The first-Lyapunov law near every Hopf point of the paper gear and the bench gear


class Case(NamedTuple):
    gear: str
    conditions: tuple[tuple[str, float], ...]
    speed_range: tuple[float, float]
    hopf: float                 # V_c [m/s]
    kind: str                   # holds (at 1 %), order (O(eps) term), fold (Bautin), bautin (fold within 1e-4)


#: Every Hopf point of the paper gear at 160 kN (nominal) and 400 kN and at L1 1.545 m, 200 kN (the subcritical
#: case), and of the bench gear at 150 N and 250 N (none at its nominal 70 N).
CASES = {
    "paper-6.59": Case("paper-nlg", (), (1.0, 250.0), 6.58572, "order"),
    "paper-24.4": Case("paper-nlg", (), (1.0, 250.0), 24.39123, "holds"),
    "paper-91.3": Case("paper-nlg", (), (1.0, 250.0), 91.31735, "order"),
    "paper400-0.585": Case("paper-nlg", (("load", 400e3),), (0.5, 250.0), 0.585249, "order"),
    "paper400-5.27": Case("paper-nlg", (("load", 400e3),), (0.5, 250.0), 5.265214, "bautin"),
    "paper400-43.5": Case("paper-nlg", (("load", 400e3),), (0.5, 250.0), 43.52570, "fold"),
    "paper200-142.19": Case("paper-nlg", (("load", 200e3), ("strut_outer_length", 1.545)), (140.0, 145.0),
                            142.18981, "order"),
    "paper200-142.65": Case("paper-nlg", (("load", 200e3), ("strut_outer_length", 1.545)), (140.0, 145.0),
                            142.64916, "order"),
    "bench150-1.33": Case("bench-uav", (("load", 150.0),), (0.5, 60.0), 1.32749, "holds"),
    "bench150-14.5": Case("bench-uav", (("load", 150.0),), (0.5, 60.0), 14.54554, "holds"),
    "bench250-0.898": Case("bench-uav", (("load", 250.0),), (0.5, 60.0), 0.897510, "holds"),
    "bench250-27.5": Case("bench-uav", (("load", 250.0),), (0.5, 60.0), 27.52209, "holds"),
}
_OUT, _NAMES = model_outputs(None)


@functools.cache
def _starts(gear: str, conditions: tuple, speed_range: tuple) -> tuple:
    g = load_gear(gear)
    system = ModelSystem(g, "speed", **dict(conditions))
    out = []
    for c in critical_speeds(g, speed_range, **dict(conditions)):
        out.append((c, hopf_start(system, c.value, l1=c.first_lyapunov, slope=c.slope,
                                  omega=2 * math.pi * c.frequency_hz, A=system.linear(c.value), label=c.label)))
    return system, tuple(out)


def _start(case: Case):
    system, starts = _starts(case.gear, case.conditions, case.speed_range)
    c, hs = min(starts, key=lambda s: abs(s[1].parameter - case.hopf))
    assert hs.parameter == pytest.approx(case.hopf, rel=1e-5)
    return system, c, hs


def _orbit(system, hs, eps: float, intervals: int = 60):
    """The branch's orbit at V = V_c (1 + eps) on the side of the small cycle, or None."""
    V = hs.parameter * (1 + eps * hs.side)
    rng = (hs.parameter, V) if hs.side > 0 else (V, hs.parameter)
    b = continue_cycles(system, hs, rng, outputs=_OUT, output_names=_NAMES, max_points=400, step=0.02,
                        max_step=0.2, intervals=intervals)
    end = b.points[-1]
    return end if b.stop_reason == "range_end" and end.parameter == V else None


def _error(system, hs, eps: float) -> np.ndarray:
    """Relative error of the first-Lyapunov amplitude 2 |q_j| sqrt(-Re lambda' (V - V_c)/(omega l1)) of theta and
    phi at V = V_c (1 + eps)."""
    pt = _orbit(system, hs, eps)
    assert pt is not None, f"no orbit at {eps:g} past V_c = {hs.parameter:g}"
    w = math.sqrt(hs.amplitude_squared(pt.parameter))
    return np.array([pt.amplitudes[n] / (2 * abs(hs.q[j]) * w) - 1 for j, n in ((0, "theta"), (2, "phi"))])


@pytest.mark.parametrize("name", [pytest.param(n, marks=pytest.mark.slow) if c.kind in ("fold", "bautin") else n
                                  for n, c in CASES.items()])
def test_first_lyapunov_law_holds_to_its_order_near_each_hopf_point(name):
    """At each Hopf point the amplitude error of the first-Lyapunov law is O(eps), eps = |V - V_c|/V_c: halving eps
    halves it, and extrapolated to eps = 0 it vanishes (l1 and Re lambda' are right). It stays within 2 % at
    1 % past V_c where its O(eps) coefficient c1 is below ~2. Elsewhere 2 % is reached at the largest eps the
    normal form permits: eps* = 0.02/|c1| from that coefficient, or, where a fold of cycles at eps_f dominates
    (the Bautin normal form, c1 = 1/(8 eps_f)), eps* = BAUTIN_LIMIT eps_f; the error at 0.9 eps* lies between
    1.2 % and 2 %, so that eps* is the limit and not a loose bound."""
    case = CASES[name]
    system, _, hs = _start(case)
    eps1 = 5e-7 if case.kind == "bautin" else 1e-5
    e1, e2 = _error(system, hs, eps1), _error(system, hs, 2 * eps1)
    assert np.all(np.abs(e2 / e1 - 2) < 0.05), (e1, e2)                  # error / eps bounded as eps -> 0
    assert np.all(np.abs(2 * e1 - e2) < 0.05 * np.abs(e1) + 1e-6)        # no error left at eps = 0
    c1 = float(np.max(np.abs((4 * e1 - e2) / (2 * eps1))))
    if case.kind == "holds":
        assert c1 < 2.0
        assert np.max(np.abs(_error(system, hs, 1e-2))) < 0.02
        return
    if case.kind in ("fold", "bautin"):
        lo, hi = sorted((hs.parameter, hs.parameter * (1 + 0.01 * hs.side)))
        b = continue_cycles(system, hs, (lo, hi), outputs=_OUT, output_names=_NAMES, max_points=300,
                            stop_at_fold=True)
        eps_f = abs(b.folds[0].parameter / hs.parameter - 1)
        assert 8 * c1 * eps_f == pytest.approx(1.0, abs=0.2)             # the fold sets the O(eps) term
        eps_star = BAUTIN_LIMIT * eps_f
    else:
        eps_star = 0.02 / c1
    assert eps_star < 1e-2
    e = float(np.max(np.abs(_error(system, hs, 0.9 * eps_star))))
    assert 0.012 < e < 0.02, (eps_star, e)


def test_bautin_limit_is_where_the_bautin_amplitude_is_two_percent_off():
    x = BAUTIN_LIMIT
    assert math.sqrt(2 * (1 - math.sqrt(1 - x)) / x) == pytest.approx(1.02, rel=1e-12)


@pytest.mark.slow
@pytest.mark.parametrize("name", ["paper-6.59", "paper-91.3"])
def test_collocation_mesh_resolves_the_orbits_where_the_law_fails(name):
    """The large orbits at 1 % past V_c (0.10 and 0.08 rad): 60 and 120 intervals give the same amplitudes."""
    system, _, hs = _start(CASES[name])
    a, b = _orbit(system, hs, 1e-2), _orbit(system, hs, 1e-2, intervals=120)
    for n in _NAMES:
        assert a.amplitudes[n] == pytest.approx(b.amplitudes[n], rel=1e-8)
    assert a.period == pytest.approx(b.period, rel=1e-10)


@pytest.mark.parametrize("name", list(CASES))
def test_slope_of_the_critical_pair_is_its_finite_difference(name):
    system, c, hs = _start(CASES[name])

    def re(V: float) -> float:
        lam = np.linalg.eigvals(system.linear(V))
        return float(lam[np.argmin(np.abs(lam - 1j * hs.omega))].real)

    h = 1e-5 * hs.parameter
    assert hs.slope == pytest.approx((re(hs.parameter + h) - re(hs.parameter - h)) / (2 * h), rel=1e-6)


def test_bautin_point_amplitude_follows_the_fifth_order_normal_form():
    """The torsional Hopf point at 400 kN (l1 = 5.7e-7, fold 2.3e-5 past V_c): the branch follows the Bautin
    normal form rho' = rho (beta + l1 rho^2 + l2 rho^4) with l2 = l1^2/(4 beta_f) from the fold, rho^2 =
    2 rho_1^2 / (1 + sqrt(1 - beta/beta_f)) (rho_1 the first-Lyapunov amplitude), to 0.1 % at every orbit of the
    branch up to 0.9 of the fold, where the first-Lyapunov law is off by more than 10 %."""
    system, _, hs = _start(CASES["paper400-5.27"])
    lo, hi = sorted((hs.parameter, hs.parameter * (1 + 1e-3 * hs.side)))
    b = continue_cycles(system, hs, (lo, hi), outputs=_OUT, output_names=_NAMES, max_points=300, stop_at_fold=True)
    fold = b.folds[0]
    eps_f = abs(fold.parameter / hs.parameter - 1)
    assert 2e-5 < eps_f < 3e-5
    worst = 0.0
    for pt in b.points[:fold.index + 1]:
        x = (pt.parameter - hs.parameter) / (fold.parameter - hs.parameter)
        if x > 0.9:
            continue
        cubic = 2 * abs(hs.q[0]) * math.sqrt(hs.amplitude_squared(pt.parameter))
        assert pt.amplitudes["theta"] == pytest.approx(cubic * math.sqrt(2 / (1 + math.sqrt(1 - x))), rel=1e-3)
        worst = max(worst, pt.amplitudes["theta"] / cubic - 1)
    assert worst > 0.1


# ---------------------------------------------------------------------------------------------
# The hysteresis speed: a fold where a stable cycle turns


def _radial_system(G: np.ndarray, transverse=None, omega: float = 2.0, b: float = 0.3) -> OdeSystem:
    """r' = r (mu + G(r^2)), theta' = omega + b r^2 (G a polynomial in r^2 without constant term) and, with
    ``transverse`` k(r^2), a third state z' = k(r^2) z: its multiplier exp(T k) on every cycle (z = 0)."""
    n = 2 if transverse is None else 3

    def f(X: np.ndarray, mu: float) -> np.ndarray:
        x, y = X[:, 0], X[:, 1]
        s = x * x + y * y
        g = mu + npoly.polyval(s, G)
        h = omega + b * s
        cols = [g * x - h * y, h * x + g * y]
        if transverse is not None:
            cols.append(transverse(s) * X[:, 2])
        return np.stack(cols, axis=1)

    return OdeSystem(f, n, dfdp=lambda X, mu: np.concatenate([X[:, :2], np.zeros((X.shape[0], n - 2))], axis=1))


def _radial_branch(system: OdeSystem, value_range=(-1.0, 0.5), **kw):
    hopf = hopf_start(system, 0.0, l1=1.0, slope=1.0, omega=2.0)
    return continue_cycles(system, hopf, value_range, max_points=300, step=0.05, **kw)


#: mu + G(s) = 0 with G'(s) = (1 - s)(1 - s/2)(1 - s/4): folds at s = 1, 2, 4 (mu = -0.3854, -0.3333, -0.6667),
#: radially stable for 1 < s < 2 and s > 4.
_THREE_FOLDS = npoly.polyint(npoly.polymul(npoly.polymul([1, -1.0], [1, -0.5]), [1, -0.25]))


def test_hysteresis_speed_of_the_bautin_normal_form_is_its_fold():
    br = _radial_branch(_radial_system(np.array([0.0, 1.0, -1.0])))
    assert br.hysteresis_speed == pytest.approx(-0.25, rel=1e-9) and br.hysteresis_reason is None
    assert br.hysteresis_fold is br.folds[0] and br.hysteresis == pytest.approx((-0.25, 0.0), abs=1e-9)


def test_no_hysteresis_speed_when_the_cycle_past_the_fold_is_unstable():
    """The Bautin normal form with an unstable third mode (z' = 0.2 z): the same fold, but no stable cycle
    anywhere, so no hysteresis speed, and the reason says so; the interval to the fold is still given."""
    br = _radial_branch(_radial_system(np.array([0.0, 1.0, -1.0]), transverse=lambda s: 0.2 + 0 * s))
    assert len(br.folds) == 1 and br.folds[0].parameter == pytest.approx(-0.25, rel=1e-9)
    assert not br.stable.any()
    assert br.hysteresis_speed is None and "unstable" in br.hysteresis_reason
    assert br.hysteresis == pytest.approx((-0.25, 0.0), abs=1e-9)


def test_hysteresis_speed_is_the_fold_of_the_stable_part():
    """Three folds (mu = -0.385, -0.333, -0.667) and a third mode unstable below s = r^2 = 3: the part between the
    first two folds is unstable, the large cycles past the third fold are stable; the hysteresis speed is the third
    fold, the lowest speed with a stable cycle. Without the third mode it is the same fold (the lowest of the two
    that bound a stable part from below), and never the second, an upper end of stable cycles."""
    for transverse in (lambda s: 0.5 * (3.0 - s), None):
        br = _radial_branch(_radial_system(_THREE_FOLDS, transverse=transverse))
        assert [f.parameter for f in br.folds] == pytest.approx([-0.385417, -1 / 3, -2 / 3], abs=1e-6)
        assert br.hysteresis_speed == pytest.approx(-2 / 3, rel=1e-8)
        assert br.hysteresis == pytest.approx((-2 / 3, 0.0), abs=1e-8)
        between = br.stable[br.folds[0].index + 1:br.folds[1].index + 1]
        assert between.all() == (transverse is None)
    # stopped at the first fold: the stability past it is known from the one point after it
    br = _radial_branch(_radial_system(_THREE_FOLDS, transverse=lambda s: 0.5 * (3.0 - s)), stop_at_fold=True)
    assert br.hysteresis_speed is None and "unstable" in br.hysteresis_reason


def test_a_fold_at_the_upper_end_of_the_stable_cycles_is_no_hysteresis_speed():
    """The three-fold branch up to mu = -0.5 (before its third fold), the third mode stable only above s = 1.5: the
    stable cycles (1.5 < s < 2) start at the third mode's threshold, not at a fold, and end at the second fold,
    above which they do not exist. Ramping the speed down, the shimmy does not stop at a fold: no hysteresis
    speed."""
    br = _radial_branch(_radial_system(_THREE_FOLDS, transverse=lambda s: 0.5 * (1.5 - s)), value_range=(-0.5, 0.5))
    assert [f.parameter for f in br.folds] == pytest.approx([-0.385417, -1 / 3], abs=1e-6)
    assert br.stable.any() and br.stop_reason == "range_end"
    assert br.hysteresis_speed is None and "turns back at a fold" in br.hysteresis_reason


def test_model_hysteresis_speed_needs_a_stable_cycle_past_the_fold():
    """Paper gear at 400 kN: the subcritical torsional cycle folds 1.2e-4 m/s below V_c, and past the fold it is
    unstable (the lateral pair of straight rolling is unstable there): no hysteresis speed. At L1 1.545 m, 200 kN
    the lateral cycle past its fold is stable: the hysteresis speed is that fold."""
    paper = load_gear("paper-nlg")
    d = limit_cycles(paper, (4.0, 6.0), load=400e3, max_points=60, stop_at_fold=True)
    (b,) = d.branches
    assert b.folds and b.hysteresis_speed is None and d.hysteresis_speed is None
    assert "unstable" in b.hysteresis_reason and "unstable" in d.hysteresis_reason
    doc = d.to_dict()
    assert doc["hysteresis_speed"] is None and doc["branches"][0]["hysteresis_reason"] == b.hysteresis_reason
    sub = limit_cycles(paper, (138.0, 144.0), max_points=30, stop_at_fold=True, strut_outer_length=1.545, load=200e3)
    first = sub.branches[0]
    assert first.hysteresis_speed == pytest.approx(142.667, abs=1e-3) == sub.hysteresis_speed
    assert sub.hysteresis_reason is None and sub.to_dict()["branches"][0]["hysteresis_speed"] == first.hysteresis_speed
    assert sub.branches[1].hysteresis_speed is None and "supercritical" in sub.branches[1].hysteresis_reason


# ---------------------------------------------------------------------------------------------
# A degenerate Hopf point does not sink the diagram


def test_a_degenerate_hopf_point_leaves_the_other_branches(monkeypatch):
    """Paper gear, 2-120 m/s: the middle of its three Hopf points made degenerate (l1 = 0): that branch has no
    points and says why, the other two are computed as without it."""
    import calibration.hopf as hopf

    paper = load_gear("paper-nlg")
    ref = limit_cycles(paper, (2.0, 120.0), max_points=6)
    real = hopf.critical_values

    def degenerate(*args, **kwargs):
        found = real(*args, **kwargs)
        return [dataclasses.replace(c, first_lyapunov=0.0) if k == 1 else c for k, c in enumerate(found)]

    monkeypatch.setattr(hopf, "critical_values", degenerate)
    d = limit_cycles(paper, (2.0, 120.0), max_points=6)
    assert len(d.branches) == 3
    bad = d.branches[1]
    assert bad.points == [] and bad.stop_reason == "singular_jacobian" and "degenerate" in bad.stop_message
    assert bad.hopf.criticality == "degenerate" and bad.hopf.parameter == pytest.approx(24.39123, abs=1e-5)
    assert bad.hysteresis is None and bad.hysteresis_speed is None and bad.hysteresis_reason
    for k in (0, 2):
        assert [pt.amplitudes["theta"] for pt in d.branches[k].points] == pytest.approx(
            [pt.amplitudes["theta"] for pt in ref.branches[k].points], rel=1e-12)
    doc = json.loads(json.dumps(d.to_dict()))
    assert doc["branches"][1]["points"] == [] and doc["branches"][1]["stop_reason"] == "singular_jacobian"
    assert doc["branches"][1]["hopf"]["criticality"] == "degenerate"

    def all_degenerate(*args, **kwargs):
        return [dataclasses.replace(c, first_lyapunov=math.nan) for c in real(*args, **kwargs)]

    monkeypatch.setattr(hopf, "critical_values", all_degenerate)
    with pytest.raises(SingularJacobianError, match="no limit-cycle branch could start"):
        limit_cycles(paper, (2.0, 120.0), max_points=6)


# ---------------------------------------------------------------------------------------------
# Amplitude band under a calibration


def _calibration(estimates: dict[str, tuple[float, float]], rho: float = 0.0) -> CalibrationResult:
    """A calibration of log-fitted coefficients {name: (value, sigma of ln value)} with correlation ``rho``."""
    est = {n: ParameterEstimate(v, v * s, v, v / 10, v * 10, True) for n, (v, s) in estimates.items()}
    sig = np.array([s for _, s in estimates.values()])
    corr = np.full((len(sig), len(sig)), rho)
    np.fill_diagonal(corr, 1.0)
    return CalibrationResult(parameters=est, correlation={}, chisqr=0.0, redchi=1.0, aic=0.0, bic=0.0, ndata=10,
                             nvarys=len(est), nfev=0, success=True, message="", residuals=[], warnings=[],
                             identifiability={}, method="least_squares", variant="paper", fixed={}, wall_time=0.0,
                             covariance=(corr * np.outer(sig, sig)).tolist())


BENCH150 = {"load": 150.0, "strut_outer_length": 0.17}


def test_amplitude_band_matches_sampling():
    """Bench gear at 150 N, 9 m/s (the stable cycle of the 14.5 m/s Hopf point), k_lambda and c_theta fitted
    (3 % and 5 % in ln, correlation 0.5): the linearised standard deviations of the amplitudes of theta, phi and the
    vibrometer velocity and of the period against those of 32 coefficient sets drawn from the covariance
    (scrambled Sobol points through the normal quantile and the covariance's Cholesky factor), each orbit corrected
    by Newton's method, on a 20-interval mesh."""
    bench = load_gear("bench-uav")
    cal = _calibration({"k_lambda": (1.0, 0.03), "c_theta": (0.3, 0.05)}, rho=0.5)
    band = amplitude_band(bench, cal, 9.0, (2.25, 36.0), hysteresis=False, **BENCH150)
    assert band["stable"] and band["speed"] == 9.0 and band["method"] == "linearised" and band["note"] is None
    assert set(band["amplitude_std"]) == {"theta", "phi", "velocity"}
    over = {**BENCH150, **calibrated_overrides(cal.values())}
    orbit = orbit_at(bench, 9.0, (2.25, 36.0), variant="paper", fast=True, **over).refined(20)
    assert orbit.point.amplitudes["theta"] == pytest.approx(band["amplitudes"]["theta"], rel=1e-6)
    cov = np.asarray(cal.covariance)
    centre = np.log([1.0, 0.3])
    X = centre + norm.ppf(qmc.Sobol(2, scramble=True, seed=3).random(32)) @ np.linalg.cholesky(cov).T
    vals = []
    for k_lambda, c_theta in np.exp(X):
        system = ModelSystem(bench, "speed", "paper", **BENCH150,
                             **calibrated_overrides({"k_lambda": k_lambda, "c_theta": c_theta}))
        o = orbit.corrected(system, multipliers=False)
        vals.append([o.point.amplitudes[n] for n in ("theta", "phi", "velocity")] + [o.point.period])
    sd = np.std(vals, axis=0, ddof=1)
    lin = [band["amplitude_std"][n] for n in ("theta", "phi", "velocity")] + [band["period_std"]]
    assert lin == pytest.approx(sd, rel=0.2)
    assert band["frequency_std"] == pytest.approx(band["period_std"] / band["period"] ** 2, rel=1e-12)


def test_amplitude_band_without_covariance_or_orbit():
    bench = load_gear("bench-uav")
    cal = dataclasses.replace(_calibration({"k_lambda": (1.0, 0.03)}), covariance=None)
    band = amplitude_band(bench, cal, 9.0, (2.25, 36.0), hysteresis=False, **BENCH150)
    assert band["amplitudes"]["theta"] > 0 and band["amplitude_std"]["theta"] is None and "covariance" in band["note"]
    stable = {**BENCH150, "load": 50.0}                    # straight rolling stable at 9 m/s: no orbit
    assert amplitude_band(bench, cal, 9.0, (2.25, 36.0), hysteresis=False, **stable) is None


def test_fold_shift_of_the_bautin_normal_form_is_analytic():
    """mu + a r^2 + c r^4 = 0 folds at mu_f = a^2/(4 c): d mu_f/da = a/(2 c), d mu_f/dc = -a^2/(4 c^2), from one
    adjoint solve at the fold (a = 1, c = -1)."""
    fold = _radial_branch(_radial_system(np.array([0.0, 1.0, -1.0])), stop_at_fold=True).folds[0]
    d = 1e-4
    shifts = fold.orbit.fold_shifts([_radial_system(np.array(g)) for g in
                                     ([0, 1 + d, -1], [0, 1 - d, -1], [0, 1, -1 + d], [0, 1, -1 - d])])
    assert (shifts[0] - shifts[1]) / (2 * d) == pytest.approx(-0.5, rel=1e-8)
    assert (shifts[2] - shifts[3]) / (2 * d) == pytest.approx(-0.25, rel=1e-8)


PAPER200 = {"strut_outer_length": 1.545, "load": 200e3}


def _hysteresis_speed(paper, k_lambda: float, speed_range: tuple[float, float] = (138.0, 144.0)) -> float:
    d = limit_cycles(paper, speed_range, variant="paper", max_points=30, stop_at_fold=True, hopf_samples=40,
                     k_lambda=k_lambda, **PAPER200)
    return d.hysteresis_speed


@pytest.mark.slow
def test_band_of_the_hysteresis_speed_is_its_derivative():
    """Paper gear at L1 1.545 m, 200 kN, k_lambda = 0.3 fitted with sigma 5 % in ln: the hysteresis speed's
    standard deviation (fold sensitivity by the adjoint) against the hysteresis speeds of k_lambda e^(+-0.01), and
    the amplitude band at 141 m/s (the large stable cycle) against orbits corrected at k_lambda e^(+-0.01)."""
    paper = load_gear("paper-nlg")
    sigma = 0.05
    cal = _calibration({"k_lambda": (0.3, sigma)})
    d = limit_cycles(paper, (138.0, 144.0), variant="paper", max_points=30, stop_at_fold=True, hopf_samples=40,
                     k_lambda=0.3, **PAPER200)
    band = amplitude_band(paper, cal, 141.0, (138.0, 144.0), diagram=d, **PAPER200)
    assert band["hysteresis_speed"] == pytest.approx(142.667, abs=1e-3) and band["hysteresis_reason"] is None
    vp, vm = _hysteresis_speed(paper, 0.3 * math.exp(0.01)), _hysteresis_speed(paper, 0.3 * math.exp(-0.01))
    assert band["hysteresis_speed_std"] == pytest.approx(abs(vp - vm) / 0.02 * sigma, rel=0.01)
    orbit = orbit_at(paper, 141.0, (138.0, 144.0), variant="paper", fast=True, k_lambda=0.3, **PAPER200)
    amp = [orbit.corrected(ModelSystem(paper, "speed", "paper", k_lambda=0.3 * math.exp(s), **PAPER200),
                           multipliers=False).point.amplitudes["theta"] for s in (0.01, -0.01)]
    assert band["amplitude_std"]["theta"] == pytest.approx(abs(amp[0] - amp[1]) / 0.02 * sigma, rel=0.01)


@pytest.mark.study
def test_band_of_the_hysteresis_speed_matches_sampling():
    """32 values of k_lambda drawn from N(ln 0.3, 0.05^2) (scrambled Sobol points through the normal quantile): the
    standard deviation of their hysteresis speeds (each from its own diagram over 136-148 m/s, wide enough for the
    fold at every draw) against the linearised one, to 20 %. Across the draws the two lateral Hopf points near
    142 m/s exchange their criticality (a double Hopf point nearby), yet the fold moves smoothly."""
    paper = load_gear("paper-nlg")
    cal = _calibration({"k_lambda": (0.3, 0.05)})
    d = limit_cycles(paper, (138.0, 144.0), variant="paper", max_points=30, stop_at_fold=True, hopf_samples=40,
                     k_lambda=0.3, **PAPER200)
    band = amplitude_band(paper, cal, 141.0, (138.0, 144.0), diagram=d, **PAPER200)
    ks = 0.3 * np.exp(0.05 * norm.ppf(qmc.Sobol(1, scramble=True, seed=5).random(32)[:, 0]))
    speeds = [_hysteresis_speed(paper, float(k), (136.0, 148.0)) for k in ks]
    assert band["hysteresis_speed_std"] == pytest.approx(np.std(speeds, ddof=1), rel=0.2)

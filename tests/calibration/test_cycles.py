"""Limit-cycle branches by collocation: a normal form with a known answer, the normal-form law near the model's
Hopf points, long time simulations, the subcritical hysteresis, and bad input."""

from __future__ import annotations

import math

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from calibration.cycles import (
    CycleError,
    ModelSystem,
    NoHopfPointError,
    OdeSystem,
    SingularJacobianError,
    continue_cycles,
    hopf_start,
    limit_cycle_at,
    limit_cycles,
    solve_cycle,
)
from calibration.errors import ShimmyError
from calibration.hopf import critical_speeds
from calibration.simulate import simulate

# Hopf oscillator with a quintic term (Bautin normal form in polar form):
#   r' = mu r + a r^3 + c r^5,   theta' = omega + b r^2
# cycles: mu + a r^2 + c r^4 = 0; period 2 pi/(omega + b r^2); nontrivial multiplier exp(T (mu + 3 a r^2 + 5 c r^4));
# with a > 0 > c the Hopf point mu = 0 is subcritical (l1 = 2 a / omega) and the branch folds at
# mu_f = a^2/(4 c), r_f^2 = -a/(2 c).
OMEGA, A3, B2, C5 = 2.0, 1.0, 0.3, -1.0


def _bautin(X: np.ndarray, mu: float) -> np.ndarray:
    x, y = X[:, 0], X[:, 1]
    r2 = x * x + y * y
    g = mu + A3 * r2 + C5 * r2 * r2
    h = OMEGA + B2 * r2
    return np.stack([g * x - h * y, h * x + g * y], axis=1)


def _bautin_jac(X: np.ndarray, mu: float) -> np.ndarray:
    x, y = X[:, 0], X[:, 1]
    r2 = x * x + y * y
    g = mu + A3 * r2 + C5 * r2 * r2
    h = OMEGA + B2 * r2
    gr = A3 + 2 * C5 * r2                  # dg/d(r^2)
    J = np.empty((X.shape[0], 2, 2))
    J[:, 0, 0] = g + 2 * x * x * gr - 2 * x * y * B2
    J[:, 0, 1] = -h + 2 * x * y * gr - 2 * y * y * B2
    J[:, 1, 0] = h + 2 * x * x * B2 + 2 * x * y * gr
    J[:, 1, 1] = g + 2 * x * y * B2 + 2 * y * y * gr
    return J


def _bautin_system(analytic: bool = True) -> OdeSystem:
    return OdeSystem(_bautin, 2, jac=_bautin_jac if analytic else None,
                     dfdp=lambda X, mu: X.copy(), names=("x", "y"))


def _analytic_r(mu: float, r_near: float) -> float:
    disc = math.sqrt(A3 * A3 - 4 * C5 * mu)
    roots = [(-A3 + s * disc) / (2 * C5) for s in (1.0, -1.0)]
    roots = [math.sqrt(r2) for r2 in roots if r2 > 0]
    return min(roots, key=lambda r: abs(r - r_near))


@pytest.fixture(scope="module")
def bautin_branch():
    system = _bautin_system()
    hopf = hopf_start(system, 0.0, l1=2 * A3 / OMEGA, slope=1.0)
    return continue_cycles(system, hopf, (-1.0, 1.0), max_points=80, step=0.05)


def test_normal_form_branch_matches_the_analytic_cycles(bautin_branch):
    br = bautin_branch
    assert br.hopf.criticality == "subcritical" and br.hopf.side == -1.0
    assert br.stop_reason == "range_end" and br.points[-1].parameter == pytest.approx(1.0, abs=1e-12)
    for pt in br.points:
        r = _analytic_r(pt.parameter, pt.amplitudes["x"])
        assert pt.amplitudes["x"] == pytest.approx(r, rel=1e-6)
        assert pt.amplitudes["y"] == pytest.approx(r, rel=1e-6)
        T = 2 * math.pi / (OMEGA + B2 * r * r)
        assert pt.period == pytest.approx(T, rel=1e-6)
        mu_exact = math.exp(T * (pt.parameter + 3 * A3 * r * r + 5 * C5 * r ** 4))
        if abs(r * r + A3 / (2 * C5)) > 0.05:             # away from the fold's double multiplier 1
            assert abs(pt.multipliers[0]) == pytest.approx(mu_exact, rel=1e-6)
            assert pt.stable == (mu_exact < 1)


def test_normal_form_fold_is_located(bautin_branch):
    folds = bautin_branch.folds
    assert len(folds) == 1
    fold = folds[0]
    assert fold.parameter == pytest.approx(A3 * A3 / (4 * C5), rel=1e-6)
    assert fold.point.amplitudes["x"] == pytest.approx(math.sqrt(-A3 / (2 * C5)), rel=1e-6)
    # at the fold the nontrivial multiplier joins the trivial one at +1 (a Jordan block: error ~ sqrt(eps))
    assert abs(fold.point.multipliers[0] - 1.0) < 1e-4
    assert bautin_branch.hysteresis == pytest.approx((A3 * A3 / (4 * C5), 0.0), abs=1e-9)
    # unstable before the fold, stable after it
    stable = bautin_branch.stable
    k = fold.index
    assert not stable[:k].any() and stable[k + 2:].all()


def test_a_branch_without_multipliers_follows_the_same_orbits(bautin_branch):
    # orbit_at's coarse continuation skips the multipliers: the same orbits, amplitudes and folds, no stability
    system = _bautin_system()
    hopf = hopf_start(system, 0.0, l1=2 * A3 / OMEGA, slope=1.0)
    br = continue_cycles(system, hopf, (-1.0, 1.0), max_points=80, step=0.05, multipliers=False)
    assert [pt.parameter for pt in br.points] == [pt.parameter for pt in bautin_branch.points]
    assert [pt.amplitudes for pt in br.points] == [pt.amplitudes for pt in bautin_branch.points]
    assert [f.parameter for f in br.folds] == [f.parameter for f in bautin_branch.folds]
    assert all(pt.multipliers.size == 0 and not pt.stable for pt in br.points)
    assert [e.kind for e in br.events] == ["fold"]


def test_finite_difference_jacobian_gives_the_same_branch(bautin_branch):
    system = _bautin_system(analytic=False)
    hopf = hopf_start(system, 0.0, l1=2 * A3 / OMEGA, slope=1.0)
    br = continue_cycles(system, hopf, (-1.0, 1.0), max_points=80, step=0.05, stop_at_fold=True)
    assert br.stop_reason == "fold"
    assert br.folds[0].parameter == pytest.approx(-0.25, rel=1e-6)


def test_normal_form_decay_inside_growth_beyond_and_ramp_down_hysteresis():
    """Time simulations of the subcritical normal form: inside the unstable cycle the motion decays, beyond it
    it grows to the stable one; a slow speed ramp down keeps the large cycle below mu = 0 down to the fold."""
    system = _bautin_system()
    hopf = hopf_start(system, 0.0, l1=2 * A3 / OMEGA, slope=1.0)
    mu = -0.15
    pt, _ = solve_cycle(system, hopf, mu, substeps=6)
    r_u = pt.amplitudes["x"]
    assert r_u == pytest.approx(_analytic_r(mu, 0.4), rel=1e-6) and not pt.stable

    def rhs(t, x):                              # both starts at once: 0.9 and 1.1 times the orbit
        return _bautin(x.reshape(2, 2), mu).ravel()

    sol = solve_ivp(rhs, (0, 80), [0.9 * r_u, 0.0, 1.1 * r_u, 0.0], rtol=1e-8, atol=1e-12)
    r_in, r_out = np.hypot(*sol.y[:, -1].reshape(2, 2).T)
    assert r_in < 1e-3                          # decays to straight running
    assert r_out == pytest.approx(_analytic_r(mu, 1.0), rel=1e-4)   # grows to the large stable cycle
    # ramp mu from 0.1 down at 2e-4 per unit time, starting on the large stable cycle (the radial equation of the
    # normal form: the phase decouples)
    rate = 2e-4

    def radial(t, r):
        m = 0.1 - rate * t
        return m * r + A3 * r ** 3 + C5 * r ** 5

    sol = solve_ivp(radial, (0, 2250), [_analytic_r(0.1, 1.0)], rtol=1e-10, atol=1e-12, max_step=2.0)
    mus = 0.1 - rate * sol.t
    r = sol.y[0]
    dies = mus[np.argmax(r < 0.3)]             # where the shimmy collapses
    assert -0.27 < dies < -0.25                # just past the fold mu_f = -0.25 (the ramp's lag)
    assert np.all(r[mus > -0.25] > 0.69)       # persists through the Hopf point mu = 0 down to the fold


# ---------------------------------------------------------------------------------------------
# The shimmy model


@pytest.fixture(scope="module")
def paper(paper_gear):
    """The session's paper gear (``tests/conftest.py``) under this module's short name."""
    return paper_gear


@pytest.fixture(scope="module")
def bench(bench_gear):
    """The session's bench gear (``tests/conftest.py``) under this module's short name."""
    return bench_gear


def _hopfs(gear, **cond):
    system = ModelSystem(gear, "speed", **cond)
    out = []
    for c in critical_speeds(gear, (1.0, 250.0), **cond):
        out.append((system, hopf_start(system, c.value, l1=c.first_lyapunov, slope=c.slope,
                                       omega=2 * math.pi * c.frequency_hz, A=system.linear(c.value))))
    return out


def _normal_form_error(system, hopf, rel):
    V = hopf.parameter * (1 + rel * hopf.side)
    pt, _ = solve_cycle(system, hopf, V, intervals=40)
    w = math.sqrt(hopf.amplitude_squared(V))
    return max(abs(2 * abs(hopf.q[j]) * w / pt.amplitudes[name] - 1) for j, name in ((0, "theta"), (2, "phi")))


@pytest.fixture(scope="module")
def model_hopfs(paper, bench):
    return _hopfs(paper) + _hopfs(bench, load=150.0)


#: (case, whether the orbit at 1 % past V_c is small enough for the third-order law to hold to 2 %):
#: paper gear 6.59, 24.4, 91.3 m/s; bench gear at 150 N 1.33, 14.5 m/s.
_HOPF_CASES = [(0, False), (1, True), (2, False), (3, True), (4, True)]


@pytest.mark.parametrize("case,at_one_percent", _HOPF_CASES)
def test_model_amplitude_follows_the_first_lyapunov_law(model_hopfs, case, at_one_percent):
    """sqrt(-Re lambda' (V - V_c)/(omega l1)) (l1 of calibration.lyapunov): within 2 % at 1 % past V_c where
    the orbit there is small, and with an error that vanishes linearly in V - V_c at every Hopf point."""
    assert len(model_hopfs) == 5
    system, hopf = model_hopfs[case]
    e4, e3 = _normal_form_error(system, hopf, 1e-4), _normal_form_error(system, hopf, 1e-3)
    assert e4 < 3e-3
    assert 7 < e3 / e4 < 13                     # O(V - V_c): the next order of the normal form
    if at_one_percent:
        assert _normal_form_error(system, hopf, 1e-2) < 0.02


def _measured(history, dof: int, last: float = 3.0) -> tuple[float, float]:
    t, s = history.t, history.x[:, dof]
    keep = t >= t[-1] - last
    t, s = t[keep], s[keep]
    s0 = s - 0.5 * (s.max() + s.min())
    i = np.flatnonzero((s0[:-1] < 0) & (s0[1:] >= 0))
    tc = t[i] - s0[i] * (t[i + 1] - t[i]) / (s0[i + 1] - s0[i])
    return 0.5 * (s.max() - s.min()), float(np.mean(np.diff(tc)))


def _compare(gear, speed, speed_range, **cond):
    d = limit_cycles(gear, speed_range, max_points=120, max_step=1.0, intervals=40, **cond)
    ends = [b for b in d.branches if b.stop_reason == "range_end"
            and b.points[-1].parameter == pytest.approx(speed, abs=1e-9)]
    assert ends, [b.stop_message for b in d.branches]
    pt = ends[0].points[-1]
    assert pt.stable
    h = simulate(gear, 60.0, speed=speed, step=2.5e-4, **cond)
    for dof, name in ((0, "theta"), (2, "phi")):
        amp, period = _measured(h, dof)
        assert pt.amplitudes[name] == pytest.approx(amp, rel=5e-3)
        assert pt.period == pytest.approx(period, rel=5e-3)


@pytest.mark.parametrize("speed", [8.0, 10.0, 15.0])
def test_paper_gear_orbits_match_long_simulations(paper, speed):
    _compare(paper, speed, (1.0, speed))


@pytest.mark.parametrize("speed", [6.0, 9.0, 12.0])
def test_bench_gear_orbits_match_long_simulations(bench, speed):
    _compare(bench, speed, (speed, 20.0), load=150.0)


def test_model_subcritical_hopf_folds(paper):
    """The paper gear at 400 kN: a subcritical torsional Hopf point whose unstable cycle folds just below it
    (here the lateral pair is unstable on both sides: the cycle past the fold is unstable too, so the fold is no
    hysteresis speed)."""
    d = limit_cycles(paper, (4.0, 6.0), load=400e3, max_points=60, stop_at_fold=True)
    (branch,) = d.branches
    assert branch.hopf.criticality == "subcritical" and branch.hopf.label == "torsional"
    assert branch.stop_reason == "fold"
    lo, hi = branch.hysteresis
    assert hi == pytest.approx(branch.hopf.parameter) and 5.2 < lo < hi
    assert d.hysteresis_speed is None and "unstable" in d.hysteresis_reason
    assert d.to_dict()["hysteresis_intervals"] == [[lo, hi]]


#: A subcritical Hopf point of the paper gear with straight rolling stable on its other side: L1 = 1.545 m,
#: F_z = 200 kN (within the envelope). The lateral pair restabilises at 142.19 m/s with l1 > 0; straight rolling
#: is stable up to 142.649 m/s, where another lateral pair goes unstable (supercritical, slow growth).
SUBCRITICAL = {"strut_outer_length": 1.545, "load": 200e3}


@pytest.fixture(scope="module")
def subcritical(paper):
    d = limit_cycles(paper, (138.0, 144.0), max_points=60, keep_orbits=True, **SUBCRITICAL)
    assert [b.hopf.criticality for b in d.branches] == ["subcritical", "supercritical"]
    return d, d.branches[0]


def test_model_hysteresis_interval_on_the_stable_side(subcritical):
    d, b = subcritical
    assert b.hopf.criticality == "subcritical" and b.hopf.label == "lateral"
    assert b.hopf.parameter == pytest.approx(142.19, abs=0.01) and b.hopf.slope < 0   # stable above V_H
    (fold,) = b.folds
    assert b.hysteresis == (b.hopf.parameter, fold.parameter)
    assert fold.parameter == pytest.approx(142.67, abs=0.01) and d.hysteresis_speed == fold.parameter
    k = fold.index
    assert not b.stable[:k].any() and b.stable[k + 2:].all()       # unstable small cycle, stable large one
    assert b.stop_reason == "range_end" and b.points[-1].parameter == 138.0


def _amplitude(history, t0: float, t1: float) -> float:
    th = history.x[(history.t >= t0) & (history.t < t1), 0]
    return 0.5 * float(th.max() - th.min())


def test_model_simulations_decay_inside_the_unstable_cycle_and_grow_beyond(paper, subcritical):
    _, b = subcritical
    V = b.parameter
    k = int(np.argmin(np.where(~b.stable, np.abs(V - 142.45), np.inf)))     # inside the hysteresis interval
    pt, x_orbit = b.points[k], b.orbit(k)[0]
    for factor, grows in ((0.9, False), (1.1, True)):
        h = simulate(paper, 250.0, x0=factor * x_orbit, speed=pt.parameter, step=5e-4, decimate=4, **SUBCRITICAL)
        start, end = _amplitude(h, 0.0, 2.0), _amplitude(h, 248.0, 250.0)
        if grows:       # onto the large stable cycle of the same speed
            big = b.amplitude("theta")[b.stable]
            assert end > 1.5 * pt.amplitudes["theta"] and end == pytest.approx(
                np.interp(pt.parameter, V[b.stable][::-1], big[::-1]), rel=0.02)
        else:
            assert end < 0.3 * start


def test_model_speed_ramp_keeps_the_shimmy_up_to_the_fold(paper, subcritical):
    """Speed ramped up at 0.05 m/s per s from the large cycle at 140.5 m/s: the shimmy survives past the Hopf
    point, where straight rolling is already stable, up to the fold, and leaves the large cycle beyond it."""
    _, b = subcritical
    system = ModelSystem(paper, "speed", **SUBCRITICAL)
    V = b.parameter
    k = int(np.argmin(np.where(b.stable, np.abs(V - 140.5), np.inf)))
    x, speed = b.orbit(k)[0].copy(), b.points[k].parameter
    from calibration.simulate import ETD2Integrator

    track = []
    while speed < 146.0:
        integ = ETD2Integrator(system.row(speed), x, 5e-4)
        obs = integ.advance(2000, np.eye(6)[:1])
        x = integ.x.copy()
        track.append((speed, 0.5 * float(obs.max() - obs.min())))
        speed += 0.05
    track = np.array(track)
    fold = b.folds[0].parameter
    assert np.all(track[track[:, 0] < fold - 0.05, 1] > 0.04)        # alive through V_H = 142.19 m/s
    dead = track[np.argmax(track[:, 1] < 0.01), 0]
    assert fold < dead < fold + 3.0                                    # collapses past the fold (with the lag)


def test_model_branch_reports_outputs_and_budget(paper):
    d = limit_cycles(paper, (20.0, 120.0), max_points=6, z_m=0.5)
    b = d.branches[0]
    assert b.stop_reason == "max_points" and len(b.points) == 6
    pt = b.points[-1]
    assert set(pt.amplitudes) == {"theta", "phi", "velocity"}
    # the vibrometer velocity z_m phi' of a near-harmonic orbit is ~ z_m omega phi
    assert pt.amplitudes["velocity"] == pytest.approx(0.5 * 2 * math.pi / pt.period * pt.amplitudes["phi"], rel=0.02)
    d = limit_cycles(paper, (20.0, 120.0), max_points=50, max_seconds=0.0)
    assert {b.stop_reason for b in d.branches} == {"time_budget"}
    assert "time budget" in d.branches[0].stop_message


def test_time_budget_is_shared_by_the_branches(paper):
    """Three Hopf points in 2..120 m/s and a budget far below what their 400-point branches need: each branch gets
    its share and is continued beyond its first orbit, instead of the first one taking it all. The budget is three
    times what 3 orbits of every branch take on this machine (so each branch's share covers its 3 orbits about
    three times over, loaded machine or not), far below what 400 need."""
    import time

    limit_cycles(paper, (2.0, 120.0), max_points=2)      # the kernels compiled, if not yet
    t0 = time.perf_counter()
    limit_cycles(paper, (2.0, 120.0), max_points=3)
    budget = 3 * (time.perf_counter() - t0)
    d = limit_cycles(paper, (2.0, 120.0), max_points=400, max_seconds=budget)
    assert len(d.branches) == 3
    assert {b.stop_reason for b in d.branches} == {"time_budget"}
    assert all(len(b.points) >= 3 for b in d.branches), [len(b.points) for b in d.branches]


# ---------------------------------------------------------------------------------------------
# Bad input


def test_no_hopf_point_in_the_range(paper):
    with pytest.raises(NoHopfPointError, match="no Hopf point"):
        limit_cycles(paper, (30.0, 80.0))
    assert issubclass(NoHopfPointError, ShimmyError)


def test_bad_settings(paper):
    with pytest.raises(ShimmyError, match="lo < hi"):
        limit_cycles(paper, (50.0, 10.0))
    with pytest.raises(CycleError, match="parameter"):
        ModelSystem(paper, "pressure")
    with pytest.raises(CycleError, match="continuation parameter"):
        ModelSystem(paper, "speed", speed=10.0)
    system = _bautin_system()
    hopf = hopf_start(system, 0.0, l1=1.0, slope=1.0)
    with pytest.raises(NoHopfPointError, match="outside the range"):
        continue_cycles(system, hopf, (0.5, 1.0))
    with pytest.raises(CycleError, match="max_points"):
        continue_cycles(system, hopf, (-1.0, 1.0), max_points=1)


def test_singular_jacobian_is_a_clear_error():
    system = _bautin_system()
    with pytest.raises(SingularJacobianError, match="degenerate"):
        hopf_start(system, 0.0, l1=0.0, slope=1.0)
    with pytest.raises(SingularJacobianError, match="transversally"):
        hopf_start(system, 0.0, l1=1.0, slope=0.0)
    broken = OdeSystem(lambda X, mu: np.full_like(X, np.nan), 2, jac=_bautin_jac, dfdp=lambda X, mu: X.copy())
    hopf = hopf_start(system, 0.0, l1=1.0, slope=1.0)
    with pytest.raises(SingularJacobianError, match="not finite"):
        continue_cycles(broken, hopf, (-1.0, 1.0))


def test_limit_cycle_at_a_condition_is_the_branch_landing_there(bench):
    out = limit_cycle_at(bench, 9.0, (2.25, 36.0), load=150.0)
    assert out["stable"] and out["speed"] == 9.0 and out["hopf"]["parameter"] == pytest.approx(14.5455, abs=1e-3)
    d = limit_cycles(bench, (9.0, 20.0), max_points=200, load=150.0)
    end = d.branches[0].points[-1]
    assert end.parameter == 9.0
    assert out["amplitudes"]["theta"] == pytest.approx(end.amplitudes["theta"], rel=1e-6)
    assert out["amplitudes"]["velocity"] == pytest.approx(end.amplitudes["velocity"], rel=1e-6)
    assert limit_cycle_at(bench, 9.0, (2.25, 36.0), load=50.0) is None    # stable there: no branch
    with pytest.raises(ShimmyError, match="outside the range"):
        limit_cycle_at(bench, 40.0, (2.25, 36.0), load=150.0)


def _k_lambda_calibration():
    """A calibration of k_lambda alone: 1.0 with a variance 0.01 of its logarithm."""
    from calibration.fit import CalibrationResult, ParameterEstimate

    est = {"k_lambda": ParameterEstimate(1.0, 0.1, 1.0, 0.1, 10.0, True)}
    return CalibrationResult(parameters=est, correlation={}, chisqr=0.0, redchi=1.0, aic=0.0, bic=0.0, ndata=10,
                             nvarys=1, nfev=0, success=True, message="", residuals=[], warnings=[],
                             identifiability={}, method="least_squares", variant="paper", fixed={}, wall_time=0.0,
                             covariance=[[0.01]])


def test_prediction_at_an_unstable_condition_reports_the_limit_cycle(bench):
    from calibration.predict import Condition, predict

    cal = _k_lambda_calibration()
    out = predict(bench, cal, Condition(strut_outer_length=0.17, speed=9.0, load=150.0), features=False,
                  n_samples=20, limit_cycle=True)
    assert out["stable"] is False
    lc = out["limit_cycle"]
    direct = limit_cycle_at(bench, 9.0, (2.25, 36.0), variant="paper", z_m=0.08, strut_outer_length=0.17,
                            load=150.0, p_L=bench.params["p_L"], p_R=bench.params["p_R"], k_lambda=1.0)
    # the prediction reaches the orbit on a coarse mesh and corrects it on the default one: the same orbit, shifted
    # in time, whose sampled half peak-to-peak (parabolic refinement of the extremes) agrees to ~1e-9
    assert lc["amplitudes"] == pytest.approx(direct["amplitudes"], rel=1e-8) and lc["stable"]
    assert lc["period"] == pytest.approx(direct["period"], rel=1e-10)
    stable = predict(bench, cal, Condition(strut_outer_length=0.17, speed=9.0, load=50.0), features=False,
                     n_samples=20, limit_cycle=True)
    assert stable["stable"] is True and "limit_cycle" not in stable
    quick = predict(bench, cal, Condition(strut_outer_length=0.17, speed=9.0, load=150.0), features=False,
                    n_samples=20)
    assert "limit_cycle" not in quick            # with the features only (the dashboard's quick verdict)


def test_limit_cycle_at_below_a_subcritical_hopf_point_is_the_large_stable_cycle(paper, subcritical):
    """141 m/s, where straight rolling shimmies: the only Hopf points of 138..144 m/s are subcritical with the small
    cycle above them (142.19) or supercritical above (142.65); the orbit there is the large stable cycle past the
    fold of the 142.19 m/s branch."""
    _, b = subcritical
    out = limit_cycle_at(paper, 141.0, (138.0, 144.0), **SUBCRITICAL)
    assert out is not None and out["stable"] and out["speed"] == 141.0
    assert out["hopf"]["criticality"] == "subcritical" and out["hopf"]["parameter"] == pytest.approx(142.19, abs=0.01)
    V, amp = b.parameter[b.stable], b.amplitude("theta")[b.stable]
    near = np.argsort(np.abs(V - 141.0))[:3]
    want = np.polyval(np.polyfit(V[near], amp[near], 2), 141.0)
    assert out["amplitudes"]["theta"] == pytest.approx(want, rel=2e-3)


def test_prediction_finds_the_branch_of_a_hopf_point_below_its_speed_range(bench):
    """Bench gear at L1 0.15 m, 200 N, 5 m/s: the torsional pair goes unstable at 1.06 m/s, below the critical
    speeds' range (1.25, 20) m/s; the prediction's limit cycle is that branch's orbit at 5 m/s: theta 0.177840 rad
    and period 0.107722 s in a 60 s noise-free simulation (ETD2 at 0.25 and 0.125 ms, Richardson-extrapolated)."""
    from calibration.predict import Condition, predict

    cal = _k_lambda_calibration()
    out = predict(bench, cal, Condition(strut_outer_length=0.15, speed=5.0, load=200.0), features=False,
                  n_samples=20, limit_cycle=True)
    assert out["stable"] is False and out["critical_speeds"] == []
    lc = out["limit_cycle"]
    assert lc is not None and lc["stable"] and lc["hopf"]["parameter"] == pytest.approx(1.0617, abs=1e-3)
    assert lc["speed"] == 5.0 and lc["amplitudes"]["theta"] == pytest.approx(0.177840, rel=1e-3)
    assert lc["period"] == pytest.approx(0.107722, rel=1e-4)


def test_hysteresis_interval_says_whether_straight_rolling_is_stable_there(subcritical, paper):
    d, b = subcritical
    assert b.straight_rolling_stable is True
    assert d.to_dict()["branches"][0]["straight_rolling_stable_in_interval"] is True
    d400 = limit_cycles(paper, (4.0, 6.0), load=400e3, max_points=60, stop_at_fold=True)
    assert d400.branches[0].straight_rolling_stable is False      # the lateral pair is unstable there


def test_band_of_the_fold_speed_is_the_linearised_spread(paper):
    """One fitted coefficient (k_lambda = 0.3, the paper's, sigma 5 % in ln): the band's fold std against folds
    re-solved at k_lambda e^(+-0.01)."""
    from calibration.cycles import diagram_band
    from calibration.fit import CalibrationResult, ParameterEstimate

    sigma = 0.05
    est = {"k_lambda": ParameterEstimate(0.3, 0.3 * sigma, 0.3, 0.03, 3.0, True)}
    cal = CalibrationResult(parameters=est, correlation={}, chisqr=0.0, redchi=1.0, aic=0.0, bic=0.0, ndata=10,
                            nvarys=1, nfev=0, success=True, message="", residuals=[], warnings=[],
                            identifiability={}, method="least_squares", variant="paper", fixed={}, wall_time=0.0,
                            covariance=[[sigma ** 2]])
    kw = {"load": 400e3}
    d = limit_cycles(paper, (4.0, 6.0), variant="paper", max_points=60, stop_at_fold=True, k_lambda=0.3,
                     hopf_samples=40, **kw)
    (band,) = diagram_band(paper, cal, d, max_points=60, hopf_samples=40, **kw)

    def fold(k):
        b = limit_cycles(paper, (4.0, 6.0), variant="paper", max_points=60, stop_at_fold=True, k_lambda=k,
                          hopf_samples=40, **kw)
        return b.branches[0].folds[0].parameter, b.branches[0].hopf.parameter

    (fp, hp), (fm, hm) = fold(0.3 * math.exp(0.01)), fold(0.3 * math.exp(-0.01))
    assert band["fold_std"] == pytest.approx(abs(fp - fm) / 0.02 * sigma, rel=0.02)
    assert band["hopf_std"] == pytest.approx(abs(hp - hm) / 0.02 * sigma, rel=0.02)
    assert band["fold_std"] > 0 and band["method"] == "linearised"

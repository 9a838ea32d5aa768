"""Statistical linearisation (calibration.linearise): analytic limits, known results, Lyapunov convention."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.linalg
import scipy.optimize

from calibration import bench
from calibration import linearise as lz
from calibration.gear import load_gear
from calibration.model import DISTURBANCE_INPUT, ModelParameters
from calibration.simulate import process_noise_covariance, psd_factor


@pytest.fixture(scope="module")
def gear():
    return load_gear("bench-uav")


def _params(gear, L1, V, **theta):
    runs = bench.BenchRuns.from_records(gear, [{"strut_outer_length": L1, "speed": V}])
    th = bench.nominal_coefficients(gear, "paper")
    th.update(theta)
    one = bench.bench_parameters(gear, runs, th)
    return runs, th, ModelParameters(one.values, (), one.variant, one.gear)


def test_vanishing_intensity_gives_the_jacobian(gear):
    _, th, params = _params(gear, 0.17, 5.0)
    lin = lz.statistical_linearisation(params, 1e-9 * th["q"])
    assert lin.converged.all() and lin.linear_stable.all()
    J = lin.jacobian
    np.testing.assert_allclose(lin.matrix, J, rtol=1e-9, atol=1e-9 * np.abs(J).max())


def test_nominal_correction_is_softening_and_proportional_to_q(gear):
    """At the bench disturbance the tyre terms soften (Eqs. 5, 7), by an amount ~ q (first order in the variance)."""
    _, th, params = _params(gear, 0.14, 5.0)
    q = th["q"]
    one = lz.statistical_linearisation(params, q)
    two = lz.statistical_linearisation(params, 2.0 * q)
    assert one.converged.all() and two.converged.all()
    J = one.jacobian
    d1, d2 = one.matrix - J, two.matrix - J
    # aligning-moment and side-force gains of the tyre deflections (rows theta'', phi'') lose stiffness
    for i in (1, 3):
        assert abs(one.matrix[i, 4]) < abs(J[i, 4])
        assert abs(d1[i, 4] / J[i, 4]) > 1e-4
        assert d2[i, 4] / d1[i, 4] == pytest.approx(2.0, rel=0.05)
    # the response covariance is that of A_eq
    P = one.covariance
    resid = one.matrix @ P + P @ one.matrix.T + float(lz.disturbance_intensity(params, q)[0]) * np.outer(
        DISTURBANCE_INPUT, DISTURBANCE_INPUT)
    assert np.abs(resid).max() <= 1e-9 * np.abs(one.matrix @ P).max()


def test_vectorised_over_conditions_matches_one_by_one(gear):
    runs = bench.BenchRuns.from_records(gear, [{"strut_outer_length": 0.17, "speed": 5.0},
                                               {"strut_outer_length": 0.11, "speed": 20.0}])
    th = bench.nominal_coefficients(gear, "paper")
    both = lz.statistical_linearisation(bench.bench_parameters(gear, runs, th), th["q"])
    for k, (L1, V) in enumerate(((0.17, 5.0), (0.11, 20.0))):
        _, _, p = _params(gear, L1, V)
        one = lz.statistical_linearisation(p, th["q"])
        assert one.matrix.shape == (6, 6) and one.iterations.shape == ()
        np.testing.assert_allclose(both.matrix[k], one.matrix, rtol=1e-12, atol=1e-12 * np.abs(one.matrix).max())
        assert both.iterations[k] == one.iterations


def test_unstable_condition_is_not_linearised(gear):
    _, th, params = _params(gear, 0.17, 5.0, c_theta=0.20)
    lin = lz.statistical_linearisation(params, th["q"])
    assert not lin.linear_stable and not lin.converged
    np.testing.assert_array_equal(lin.matrix, lin.jacobian)
    assert np.isnan(lin.covariance).all()


def _oscillator(c, stiffness_gain):
    """x'' + c x' + g(x) = w as a 2-state system; ``stiffness_gain(x)`` = g'(x)."""
    J0 = np.array([[[0.0, 1.0], [-stiffness_gain(np.zeros(1))[0], -c]]])

    def jacobian_at(X, owner):
        out = np.zeros((X.shape[0], 2, 2))
        out[:, 0, 1] = 1.0
        out[:, 1, 0] = -stiffness_gain(X[:, 0])
        out[:, 1, 1] = -c
        return out

    return J0, jacobian_at


def test_duffing_oscillator_equivalent_stiffness():
    """Roberts & Spanos: for x'' + c x' + k (x + eps x^3) = w, k_eq = k (1 + 3 eps s^2), s^2 = W / (2 c k_eq)."""
    k, c, eps, W = 40.0, 0.8, 2.0, 30.0
    J0, jac = _oscillator(c, lambda x: k * (1.0 + 3.0 * eps * x * x))
    lin = lz.equivalent_linear_iteration(J0, jac, W, np.array([0.0, 1.0]), tol=1e-13)
    k_eq = 0.5 * (k + math.sqrt(k * k + 6.0 * k * eps * W / c))
    assert 3.0 * eps * W / (2 * c * k_eq) > 0.5          # a strong nonlinearity, not a perturbation
    assert lin.converged[0]
    assert -lin.matrix[0, 1, 0] == pytest.approx(k_eq, rel=1e-10)
    np.testing.assert_allclose(np.diag(lin.covariance[0]), [W / (2 * c * k_eq), W / (2 * c)], rtol=1e-10)


def test_sine_law_oscillator_equivalent_stiffness():
    """Saturating restoring force k a sin(x/a) (the form of Eq. 5): k_eq = k exp(-s^2 / (2 a^2)) exactly."""
    k, c, a, W = 40.0, 0.8, 0.5, 4.0

    def gap(kq):
        return kq - k * math.exp(-W / (2 * c * kq) / (2 * a * a))

    k_eq = scipy.optimize.brentq(gap, 0.5 * k, k, xtol=1e-14)
    assert k_eq < 0.9 * k
    J0, jac = _oscillator(c, lambda x: k * np.cos(x / a))
    lin = lz.equivalent_linear_iteration(J0, jac, W, np.array([0.0, 1.0]), nodes=15, tol=1e-13)
    assert lin.converged[0]
    assert -lin.matrix[0, 1, 0] == pytest.approx(k_eq, rel=1e-8)


def test_gauss_hermite_rule_reproduces_a_rank_deficient_covariance():
    rng = np.random.default_rng(3)
    G = rng.standard_normal((6, 4)) * np.array([1e-3, 1.0, 1e-5, 1e-2])
    P = G @ G.T
    X, w = lz.gauss_hermite_nodes(P, 3)
    assert X.shape == (3 ** 4, 6)
    assert w.sum() == pytest.approx(1.0, rel=1e-13)
    np.testing.assert_allclose((X * w[:, None]).T @ X, P, rtol=1e-9, atol=1e-12 * np.abs(P).max())


def test_lyapunov_covariance_matches_a_long_linear_simulation(gear):
    """Intensity convention W = q V / 2 (BENCH.md section 2): 4000 exactly discretised linear paths from rest."""
    _, th, params = _params(gear, 0.17, 20.0)
    A = lz.jacobian(params).reshape(6, 6)
    W = float(lz.disturbance_intensity(params, th["q"])[0])
    P = lz.lyapunov_covariance(A, W)
    h, n_steps, n_paths = 0.01, 1000, 4000                     # 10 s >> 1/(zeta omega) = 0.2 s
    F = scipy.linalg.expm(A * h)
    Lq = psd_factor(process_noise_covariance(A, DISTURBANCE_INPUT, W, h))
    rng = np.random.default_rng(11)
    x = np.zeros((n_paths, 6))
    for _ in range(n_steps):
        x = x @ F.T + rng.standard_normal((n_paths, 6)) @ Lq.T
    S = x.T @ x / n_paths
    sd = np.sqrt(np.diag(P))
    # variances within ~4 standard errors (sqrt(2/4000) = 2.2 %), correlations within 0.07
    np.testing.assert_allclose(np.diag(S), np.diag(P), rtol=0.09)
    np.testing.assert_allclose(S / np.outer(sd, sd), P / np.outer(sd, sd), atol=0.07)


def test_statistical_forward_model_reproduces_the_jacobian_one_at_small_amplitude(gear):
    """With A_eq -> J (q -> 0) the expected-Welch features of linearisation="statistical" are the Jacobian's."""
    runs = bench.BenchRuns.from_records(gear, [{"strut_outer_length": 0.14, "speed": 10.0, "noise_psd": 0.0}])
    th = bench.nominal_coefficients(gear, "paper")
    th["q"] = 1e-13
    ref = bench.predict_channels(gear, runs, th, bending=False)
    got = bench.predict_channels(gear, runs, th, bending=False, linearisation="statistical")
    lin = lz.statistical_linearisation(bench.bench_parameters(gear, runs, th), th["q"])
    assert lin.converged.all() and got.stable.all()
    assert got.frequency_hz[0] == pytest.approx(ref.frequency_hz[0], abs=1e-7)
    assert got.amplitude[0] == pytest.approx(ref.amplitude[0], rel=1e-6)
    assert got.zeta[0] == pytest.approx(ref.zeta[0], abs=1e-7)

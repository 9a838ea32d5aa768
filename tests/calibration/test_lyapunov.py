"""First Lyapunov coefficient: normal forms with known coefficients and the shimmy model.

Normalisation of calibration.lyapunov: <q, q> = 1, <p, q> = 1 (MatCont's), so that for the real normal form
x' = mu x - w y + (x^2 + y^2)(a x - b y), y' = w x + mu y + (x^2 + y^2)(b x + a y) the coefficient is
l1 = 2 a / w (c1 = 2 (a + i b) in the normalised coordinate <p, x> = (x + i y)/sqrt(2)).
"""

from __future__ import annotations

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from calibration.hopf import critical_speeds
from calibration.lyapunov import first_lyapunov_coefficient, model_first_lyapunov
from calibration.model import jacobian, model_parameters, rhs_point


def _normal_form(a: float, b: float, w: float):
    def f(x):
        X, Y = x[0], x[1]
        r2 = X * X + Y * Y
        return np.array([-w * Y + r2 * (a * X - b * Y), w * X + r2 * (b * X + a * Y)])
    return f, np.array([[0.0, -w], [w, 0.0]])


@pytest.mark.parametrize("a,b,w", [(-0.7, 0.4, 3.0), (0.25, -1.0, 0.5), (-2.0, 0.0, 40.0), (1e-3, 5.0, 70.0)])
def test_real_normal_form(a, b, w):
    f, A = _normal_form(a, b, w)
    res = first_lyapunov_coefficient(f, A)
    assert res.l1 == pytest.approx(2 * a / w, rel=1e-8, abs=1e-12)
    assert res.omega == pytest.approx(w)
    assert res.criticality == ("supercritical" if a < 0 else "subcritical")
    assert abs(np.vdot(res.q, res.q) - 1) < 1e-12 and abs(np.vdot(res.p, res.q) - 1) < 1e-12


def _embedded(a, b, w, alpha, beta, lam1, kappa, gamma, lam2, seed=1):
    """The normal form coupled to stable modes u1, u2 (centre-manifold corrections through both the
    A^{-1} B(q, qbar) and the (2 i w - A)^{-1} B(q, q) terms) and two decoupled ones, rotated by a random
    orthogonal matrix into 6 coordinates.

    u1' = -lam1 u1 + beta r^2 gives u1 = beta r^2/lam1 on the centre manifold and, through x' += alpha x u1,
    y' += alpha y u1, the radial cubic coefficient alpha beta / lam1; u2' = -lam2 u2 + gamma (x^2 - y^2) with
    x' += kappa x u2 averages to kappa gamma lam2 / (4 (lam2^2 + 4 w^2)). Hence
    a_eff = a + alpha beta/lam1 + kappa gamma lam2/(4 (lam2^2 + 4 w^2)) and l1 = 2 a_eff / w.
    """
    def g(xi):
        X, Y, u1, u2, u3, u4 = xi
        r2 = X * X + Y * Y
        return np.array([-w * Y + r2 * (a * X - b * Y) + alpha * X * u1 + kappa * X * u2,
                         w * X + r2 * (b * X + a * Y) + alpha * Y * u1,
                         -lam1 * u1 + beta * r2,
                         -lam2 * u2 + gamma * (X * X - Y * Y),
                         -3.0 * u3 + X * Y,
                         -4.0 * u4 + u1 * u2])
    J = np.zeros((6, 6))
    J[0, 1], J[1, 0] = -w, w
    J[2, 2], J[3, 3], J[4, 4], J[5, 5] = -lam1, -lam2, -3.0, -4.0
    Q, _ = np.linalg.qr(np.random.default_rng(seed).normal(size=(6, 6)))
    a_eff = a + alpha * beta / lam1 + kappa * gamma * lam2 / (4 * (lam2 ** 2 + 4 * w ** 2))
    return (lambda X: Q @ g(Q.T @ X)), Q @ J @ Q.T, 2 * a_eff / w


@pytest.mark.parametrize("params", [(-0.7, 0.4, 3.0, 1.0, 2.0, 1.5, 1.5, 1.0, 2.0),
                                    (-0.1, 0.2, 1.0, -0.5, 1.0, 0.7, 2.0, -1.5, 0.5),
                                    (0.3, 0.0, 10.0, 2.0, -1.0, 4.0, 3.0, 2.0, 1.0)])
def test_normal_form_embedded_in_six_dimensions(params):
    F, A, truth = _embedded(*params)
    res = first_lyapunov_coefficient(F, A)
    assert res.l1 == pytest.approx(truth, rel=1e-7)
    assert res.error < 1e-6 * abs(truth)


def test_nonzero_equilibrium_and_scaled_coordinates():
    """The normal form shifted to x0 = (2, -1) with y measured in thousandths (X = S x, S = diag(1, 1000)).

    The unit eigenvector in X is q_X = (1, -1000 i)/sqrt(1 + 10^6), i.e. k = sqrt(2/(1 + 10^6)) times the unit
    eigenvector of the original coordinates; l1 scales as k^2: l1 = (2 a / w) 2 / (1 + 10^6)."""
    a, b, w = -0.5, 0.3, 2.0
    f, A = _normal_form(a, b, w)
    x0 = np.array([2.0, -1.0])
    S = np.diag([1.0, 1000.0])
    Si = np.linalg.inv(S)
    res = first_lyapunov_coefficient(lambda x: S @ f(Si @ (x - x0)), S @ A @ Si, x0=x0, scales=[1.0, 1000.0])
    assert res.l1 == pytest.approx((2 * a / w) * 2 / (1 + 1e6), rel=1e-7)


# ---------------------------------------------------------------------------------------------
# the shimmy model


def test_model_l1_is_step_independent(paper_gear):
    c = critical_speeds(paper_gear, (1.0, 250.0), load=160e3, strut_outer_length=1.4, lyapunov=False)[1]
    row = model_parameters(paper_gear, speed=c.speed, load=160e3, strut_outer_length=1.4).values[0]
    values = [model_first_lyapunov(row, step=h).l1 for h in (3e-3, 1e-2, 3e-2)]
    assert np.ptp(values) < 1e-6 * abs(values[1])
    assert model_first_lyapunov(row).error < 1e-6 * abs(values[1])


@pytest.mark.parametrize("index", [0, 1])
def test_model_l1_predicts_the_simulated_amplitude_decay(paper_gear, index):
    """At a Hopf point with every other eigenvalue stable, trajectories on the centre manifold obey
    d|w|^2/dt = 2 omega l1 |w|^4 (w = <p, x>), so 1/|w|^2 grows at the rate -2 omega l1. A simulation of the
    nonlinear model (DOP853, rtol 1e-10) from w0 = 0.3 must reproduce the coefficient (L1 = 1.4 m, 160 kN:
    the torsional onset at 5.4 m/s and its restabilisation at 158.8 m/s)."""
    c = critical_speeds(paper_gear, (1.0, 250.0), load=160e3, strut_outer_length=1.4, lyapunov=False)[index]
    params = model_parameters(paper_gear, speed=c.speed, load=160e3, strut_outer_length=1.4)
    lam = np.linalg.eigvals(jacobian(params).reshape(6, 6))
    others = lam[np.abs(lam - 2j * np.pi * c.frequency_hz) > 1e-6]
    others = others[np.abs(others + 2j * np.pi * c.frequency_hz) > 1e-6]
    assert np.all(others.real < 0)
    row = params.values[0]
    res = model_first_lyapunov(row, omega=2 * np.pi * c.frequency_hz)
    out = np.empty(6)

    def f(t, x):
        rhs_point(x, row, out)
        return out.copy()

    T = 20.0
    sol = solve_ivp(f, (0.0, T), 2 * np.real(0.3 * res.q), method="DOP853", rtol=1e-10, atol=1e-12,
                    dense_output=True)
    period = 2 * np.pi / res.omega
    t = np.linspace(0.0, T, 16001)
    inv = 1.0 / np.abs(np.conj(res.p) @ sol.sol(t)) ** 2

    def mean_near(tc):
        m = np.abs(t - tc) < 2 * period
        return inv[m].mean()

    slope = (mean_near(T - 2 * period) - mean_near(2 * period)) / (T - 4 * period)
    assert -slope / (2 * res.omega) == pytest.approx(res.l1, rel=0.01)
    assert res.l1 < 0                      # supercritical onset at these points

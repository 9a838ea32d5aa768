"""Tyre relations (paper Eqs. (5), (7), (8), (11)-(18)) against their analytic limits."""

from __future__ import annotations

import math

import pytest
from scipy.optimize import brentq

from calibration import tyre

R, W, K_V = 0.2, 0.06, 2.0e5   # wheel radius [m], tyre width [m], nominal vertical stiffness [N/m]


def test_contact_half_length_limits():
    """No load: no patch; deflection R: the patch spans the diameter; small deflection: h ~ sqrt(2 delta R)."""
    assert tyre.contact_half_length(0.0, K_V, R) == 0.0
    assert tyre.contact_half_length(K_V * R, K_V, R) == pytest.approx(R)
    delta = 1e-5                                    # deflection [m]
    h = tyre.contact_half_length(K_V * delta, K_V, R)
    assert h == pytest.approx(math.sqrt(2 * delta * R), rel=1e-4)
    assert tyre.contact_half_length(3 * K_V * R, K_V, R) == 0.0   # beyond the root's domain: clipped, not NaN


@pytest.mark.parametrize("p", [0.6, 1.0, 1.3])
def test_relaxation_length_limits(p):
    """sigma = (2.8 - 0.8 p) w unloaded, and 0 at F_z = k_v R / 2.25 (the envelope's load limit)."""
    k_vi = tyre.vertical_stiffness(p, K_V)
    assert tyre.relaxation_length(p, 0.0, k_vi, R, W, 0.0) == pytest.approx((2.8 - 0.8 * p) * W)
    assert tyre.relaxation_length(p, k_vi * R / 2.25, k_vi, R, W, 0.0) == pytest.approx(0.0, abs=1e-15)
    # the square-root reading vanishes at the square of that ratio
    assert tyre.relaxation_length(p, k_vi * R / 2.25**2, k_vi, R, W, 1.0) == pytest.approx(0.0, abs=1e-15)


def test_vertical_stiffness_is_linear_in_pressure():
    k1, k2 = tyre.vertical_stiffness(1.0, K_V), tyre.vertical_stiffness(1.5, K_V)
    assert (k2 - k1) / 0.5 == pytest.approx(0.813 * K_V)
    assert k1 == pytest.approx(0.789 * K_V)


def test_aligning_moment_shape():
    """Odd in eta, zero beyond eta_m, slope C F_z at zero slip and maximum C F_z eta_m / pi at eta_m / 2."""
    C, F, eta_m = 1.2, 3000.0, 0.12
    assert tyre.aligning_moment(C, F, 0.05, eta_m) == pytest.approx(-tyre.aligning_moment(C, F, -0.05, eta_m))
    assert tyre.aligning_moment(C, F, 1.01 * eta_m, eta_m) == 0.0
    e = 1e-7
    assert tyre.aligning_moment(C, F, e, eta_m) / e == pytest.approx(C * F, rel=1e-9)
    assert tyre.aligning_moment(C, F, eta_m / 2, eta_m) == pytest.approx(C * F * eta_m / math.pi)


def test_lateral_force_shape():
    """Odd in the deformation; cornering stiffness 7 k_lambda F_z / sigma at zero slip; the peak where
    u cos(0.95 u) is largest, i.e. 0.95 u tan(0.95 u) = 1."""
    k_l, sigma, F = 0.85, 0.1, 3000.0
    assert tyre.lateral_force(k_l, 0.01, sigma, F) == pytest.approx(-tyre.lateral_force(k_l, -0.01, sigma, F))
    d = 1e-9
    assert tyre.lateral_force(k_l, d, sigma, F) / d == pytest.approx(7 * k_l * F / sigma, rel=1e-9)
    u_peak = brentq(lambda u: 0.95 * u * math.tan(0.95 * u) - 1.0, 0.1, 1.5)
    delta_peak = sigma * math.tan(u_peak) / 7.0
    f_peak = tyre.lateral_force(k_l, delta_peak, sigma, F)
    assert f_peak == pytest.approx(k_l * u_peak * math.cos(0.95 * u_peak) * F)
    for factor in (0.9, 1.1):
        assert tyre.lateral_force(k_l, factor * delta_peak, sigma, F) < f_peak

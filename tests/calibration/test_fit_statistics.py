"""The calibration report's chi-square statistics: p-values and 95 % ranges, independent and correlated."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from calibration.fit import chi_square_statistics


def _linear_toy(n: int = 60, p: int = 3, seed: int = 1) -> np.ndarray:
    return np.random.default_rng(seed).normal(size=(n, p))


def test_independent_features_follow_chi2_with_the_fits_dof():
    J = _linear_toy()
    dof = 60 - 3
    for chisqr, verdict in ((dof * 1.0, None), (dof * 1.6, "high"), (dof * 0.5, "low")):
        s = chi_square_statistics(chisqr, J)
        assert s["dof"] == dof and s["redchi"] == pytest.approx(chisqr / dof)
        assert s["p_value"] == pytest.approx(stats.chi2.sf(chisqr, dof))
        assert s["redchi_range"] == pytest.approx([stats.chi2.ppf(0.025, dof) / dof, stats.chi2.ppf(0.975, dof) / dof])
        assert s["effective_dof"] == pytest.approx(dof) and s["scale"] == pytest.approx(1.0)
        assert s["p_value_correlated"] == pytest.approx(s["p_value"])
        assert s["improbable"] == verdict
        assert f"{dof} dof" in s["statement"] and "independent" in s["statement"]


def test_correlated_features_widen_the_range_as_a_monte_carlo_says():
    """Pairs of features with correlation 0.95 (two spots on one oscillation): the chi^2 of a linear fit that
    weighs each by 1/u scatters far more than chi^2_dof; the correlated range holds 95 % of it."""
    rng = np.random.default_rng(7)
    n, p = 80, 3
    J = rng.normal(size=(n, p))
    R = np.eye(n)
    for i in range(0, n, 2):
        R[i, i + 1] = R[i + 1, i] = 0.95
    L = np.linalg.cholesky(R)
    Q, _ = np.linalg.qr(J)
    e = L @ rng.normal(size=(n, 20000))            # residuals at the truth, correlated
    r = e - Q @ (Q.T @ e)                          # after the least-squares fit
    chi = np.sum(r**2, axis=0)
    s = chi_square_statistics(float(np.median(chi)), J, R)
    lo, hi = s["redchi_range_correlated"]
    red = chi / s["dof"]
    inside = np.mean((red >= lo) & (red <= hi))
    assert 0.94 < inside < 0.96
    assert s["effective_dof"] == pytest.approx(n / 2, rel=0.1)          # about one piece per pair
    ilo, ihi = s["redchi_range"]
    assert np.mean((red >= ilo) & (red <= ihi)) < 0.9                 # chi^2_dof would reject about 3x too many
    assert s["p_value_correlated"] == pytest.approx(0.5, abs=0.03)
    assert "effective dof" in s["statement"] and s["correlated"]


def test_no_dof_left():
    s = chi_square_statistics(0.0, _linear_toy(3, 3))
    assert s["dof"] == 0 and s["p_value"] is None and s["improbable"] is None

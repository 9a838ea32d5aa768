"""Correlated features in the calibration: standard errors that carry each run's feature
correlation (sandwich estimator), against the analytic limit of a duplicated measurement.

Two identical lateral channels on every run carry the information of one if their errors are fully
correlated, and of two if independent. With the correlation rho between the duplicates (after the
shrinkage s: rho' = (1 - s) rho), the linearised standard error of every coefficient is the single channel's
times sqrt((1 + rho') / 2) -- exactly, since the duplicates have the same Jacobian and weight.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest

from calibration.bench import BenchRuns, Channel, predict_channels
from calibration.fit import CORRELATION_SHRINKAGE, MeasuredChannels, calibrate

TRUTH = {"k_lambda": 0.9, "c_theta": 0.31, "q": 1.1e-6}
GRID = [(0.17, 6.0), (0.14, 11.0), (0.11, 17.0), (0.155, 14.0)]


def _perfect(gear, n_channels: int, rho: float | None, features: tuple[int, ...] = (0, 1, 2)
             ) -> tuple[BenchRuns, MeasuredChannels]:
    """Runs whose measured main features equal the prediction at TRUTH, u = (0.02 Hz, 2 %, 0.003), with
    ``n_channels`` identical lateral channels; correlation rho between the duplicates' same features (those of
    ``features``: 0 f_d, 1 A_d, 2 zeta_d; the others independent)."""
    recs = [{"strut_outer_length": L, "speed": V, "load": 70.0, "id": f"{L}-{V}",
             "channels": [Channel("lateral", 0.08)] * n_channels} for L, V in GRID]
    runs = BenchRuns.from_records(gear, recs)
    pred = predict_channels(gear, runs, TRUTH, bending=False)
    n = pred.frequency_hz.size
    nan = np.full(n, np.nan)
    corr = None
    if rho is not None:
        block = np.eye(6 * n_channels)
        for a in range(n_channels):
            for b in range(n_channels):
                if a != b:
                    block[6 * a:6 * a + 3, 6 * b:6 * b + 3] = rho * np.diag([float(j in features) for j in range(3)])
        corr = np.full((6 * n, 6 * n), np.nan)
        for k in range(len(GRID)):
            at = 6 * n_channels * k
            corr[at:at + 6 * n_channels, at:at + 6 * n_channels] = block
    m = MeasuredChannels(("lateral",) * n, pred.frequency_hz, np.full(n, 0.02), pred.amplitude,
                         0.02 * pred.amplitude, pred.zeta, np.full(n, 0.003), pred.resolved, nan, nan, nan, nan,
                         nan, nan, np.zeros(n, dtype=bool), corr)
    return runs, m


def _stderrs(gear, runs, measured) -> dict[str, float]:
    res = calibrate(gear, runs, measured, vary=tuple(TRUTH), start=dict(TRUTH), features="main")
    for name, e in res.parameters.items():
        assert e.value == pytest.approx(TRUTH[name], rel=1e-6)          # perfect data: the fit stays put
    return {n: e.stderr / e.value for n, e in res.parameters.items()}


def test_duplicated_channels_count_once_when_fully_correlated(bench_gear):
    single = _stderrs(bench_gear, *_perfect(bench_gear, 1, None))
    independent = _stderrs(bench_gear, *_perfect(bench_gear, 2, None))
    correlated = _stderrs(bench_gear, *_perfect(bench_gear, 2, 1.0))
    rho = (1.0 - CORRELATION_SHRINKAGE) * 1.0
    for name in TRUTH:
        assert independent[name] == pytest.approx(single[name] / math.sqrt(2.0), rel=1e-3), name
        assert correlated[name] == pytest.approx(single[name] * math.sqrt((1.0 + rho) / 2.0), rel=1e-3), name


def test_partial_correlation_follows_the_same_law(bench_gear):
    single = _stderrs(bench_gear, *_perfect(bench_gear, 1, None))
    half = _stderrs(bench_gear, *_perfect(bench_gear, 2, 0.5))
    rho = (1.0 - CORRELATION_SHRINKAGE) * 0.5
    for name in TRUTH:
        assert half[name] == pytest.approx(single[name] * math.sqrt((1.0 + rho) / 2.0), rel=1e-3), name



def test_posterior_adjustment_gives_the_sandwich_on_a_linear_problem(monkeypatch):
    """For linear residuals the curvature-adjusted posterior is exactly the Gaussian with the sandwich covariance
    (Chandler & Bate 2007): a correlation that is no multiple of the identity, three parameters of very
    different scales, the surrogate path of the calibration's posterior."""
    import lmfit

    from calibration import fit

    rng = np.random.default_rng(0)
    n, x0 = 24, np.array([0.0, 0.5, -0.2])
    # eight residuals inform each parameter (scales 1, 3, 0.3, slightly mixed); the first eight are correlated
    # (rho 0.9): parameter 0's SE grows by sqrt(1 + 7 rho) = 2.7, the others' hardly
    J = np.kron(np.eye(3), np.ones((8, 1))) * [1.0, 3.0, 0.3] + 0.05 * rng.normal(size=(n, 3))
    R = np.eye(n)
    R[:8, :8] = 0.9 + 0.1 * np.eye(8)
    independent = np.linalg.inv(J.T @ J)
    sandwich = independent @ (J.T @ R @ J) @ independent

    class Linear:
        def residual(self, x):
            return J @ (np.asarray(x) - x0)

        def mask(self):
            return np.ones(n, dtype=bool)

    params = lmfit.Parameters()
    for i, v in enumerate(x0):
        params.add(f"a{i}", value=v, min=-50, max=50)
    monkeypatch.setattr(fit, "_pname", lambda name: name)
    monkeypatch.setattr(fit, "_is_positive", lambda name: False)
    names = ["a0", "a1", "a2"]
    out = fit._posterior(Linear(), params, names, sandwich, 500, 32, 3, covar_independent=independent)
    X = np.array([out["samples"][k] for k in names]).T
    ratio = np.std(X, axis=0) / np.sqrt(np.diag(sandwich))
    assert np.all(np.abs(ratio - 1.0) < 0.15), ratio                          # emcee's sampling error: ~5-8 %
    assert "curvature-adjusted" in out["likelihood"]
    scale = np.sqrt(np.diag(sandwich) / np.diag(independent))
    assert scale.max() / scale.min() > 2.0                                   # no common rescale matches both


def test_calibrate_hands_the_posterior_both_covariances(bench_gear, monkeypatch):
    """With correlated features the posterior gets the sandwich and the independent covariance (so that it can
    adjust); without correlation the two are the same."""
    from calibration import fit

    seen = []
    monkeypatch.setattr(fit, "_posterior", lambda *a, covar_independent=None, **k: seen.append(
        (np.asarray(a[3]), covar_independent)) or {"fraction_near_box_edge": 0.0})
    for rho in (1.0, None):
        runs, m = _perfect(bench_gear, 2, rho, features=(0,))
        calibrate(bench_gear, runs, m, vary=tuple(TRUTH), start=dict(TRUTH), features="main", posterior=True)
    (sw, ind), (same, ind2) = seen
    assert not np.allclose(sw, ind) and np.allclose(same, ind2)


@pytest.mark.study   # 40-60 s: the surrogate's 144 forward evaluations; python3 tasks.py test -m study
def test_posterior_carries_the_correlation(bench_gear):
    """The posterior's likelihood is curvature-adjusted to the sandwich (Chandler & Bate 2007). Three duplicated
    channels whose f_d are fully correlated (their A_d and zeta_d independent) make a sandwich that is not a
    multiple of the independent covariance (SE ratios 1.52 / 1.11 / 1.48 for k_lambda / c_theta / q): the
    posterior widths follow the sandwich SE of each coefficient, which no common rescaling of the
    independent likelihood does."""
    runs, m = _perfect(bench_gear, 3, 1.0, features=(0,))
    res = calibrate(bench_gear, runs, m, vary=tuple(TRUTH), start=dict(TRUTH), features="main", posterior=True,
                    posterior_steps=300, seed=5)
    post = res.posterior
    # the cubic surrogate of 54 residuals is good to a fraction of one u (calibrate warns above 0.1)
    assert "curvature-adjusted" in post["likelihood"] and post["surrogate_max_error"] < 0.25
    independent = _stderrs(bench_gear, runs, dataclasses.replace(m, correlation=None))
    ratios = {}
    for name, est in res.parameters.items():
        samples = np.log(np.asarray(post["samples"][name]))
        half = (np.percentile(samples, 84) - np.percentile(samples, 16)) / 2     # in ln theta
        sandwich = est.stderr / est.value
        assert half == pytest.approx(sandwich, rel=0.1), name
        ratios[name] = sandwich / independent[name]
    assert max(ratios.values()) / min(ratios.values()) > 1.3     # no common scale: 0.1 either side cannot span it


def test_direction_standard_errors_carry_the_correlation(bench_gear):
    """The identifiability report's per-direction SEs follow the same law as the coefficients' SEs."""
    def directions(n_channels, rho):
        runs, m = _perfect(bench_gear, n_channels, rho)
        res = calibrate(bench_gear, runs, m, vary=tuple(TRUTH), start=dict(TRUTH), features="main")
        return np.asarray(res.identifiability["direction_stderr"])

    single, correlated = directions(1, None), directions(2, 1.0)
    rho = (1.0 - CORRELATION_SHRINKAGE) * 1.0
    assert correlated == pytest.approx(single * math.sqrt((1.0 + rho) / 2.0), rel=1e-3)

"""Tests of calibration.features.peak (BENCH.md section 5.2 step 2): the compiled peak model is the
BENCH.md formula, its Jacobian and the cost's Hessian are exact, and every fit ends at its cost's minimum
whatever its start."""

from __future__ import annotations

import math

import numpy as np

from calibration.features import expected_welch, features_from_psd, hann_kernel, welch_psd, welch_segments
from calibration.features import peak as pk
from tests.calibration.features.sdof import sdof_psd_continuous

# --------------------------------------------------------------------- the peak model (5.2 step 2)


def numpy_peak_model(x, f, fc, df=0.1):
    """BENCH.md 5.2 model written directly: per bin, 64-point Gauss-Legendre in phi over the kernel support."""
    lna, fn, lnz, b0, b1 = x
    a, zeta = math.exp(lna), math.exp(lnz)
    E = zeta * fn
    gx, gw = np.polynomial.legendre.leggauss(64)
    lo = np.arctan((f - fn - 8 * df) / E)
    hi = np.arctan((f - fn + 8 * df) / E)
    phi = 0.5 * (hi + lo)[:, None] + 0.5 * (hi - lo)[:, None] * gx[None, :]
    fp = fn + E * np.tan(phi)
    u = fp / fn
    S1 = a * u * u / ((1 - u * u) ** 2 + (2 * zeta * u) ** 2)
    integrand = hann_kernel(f[:, None] - fp, df) * S1 * E / np.cos(phi) ** 2
    return 0.5 * (hi - lo) * (integrand @ gw) + np.exp(b0 + b1 * (f - fc) / fc)


def test_compiled_peak_model_is_the_bench_md_formula():
    f = np.arange(50, 151) * 0.1
    for zeta in (0.003, 0.02, 0.3):
        x = np.array([math.log(2e-3), 10.02, math.log(zeta), math.log(3e-6), 0.4])
        M, _ = pk._model(x, f, 10.0, 0.1, False)
        np.testing.assert_allclose(M, numpy_peak_model(x, f, 10.0), rtol=1e-9)


def test_peak_model_jacobian_is_exact():
    f = np.arange(60, 141) * 0.1
    for zeta in (1e-3, 0.02, 0.3):
        x = np.array([math.log(2e-3), 10.02, math.log(zeta), math.log(3e-6), 0.4])
        M, J = pk._model(x, f, 10.0, 0.1, True)
        for j in range(5):
            h = 1e-6 * max(1.0, abs(x[j]))
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            fd = (pk._model(xp, f, 10.0, 0.1, False)[0] - pk._model(xm, f, 10.0, 0.1, False)[0]) / (2 * h)
            np.testing.assert_allclose(J[:, j], fd, rtol=2e-4, atol=1e-15 * M.max() / h)  # FD round-off


def test_peak_model_convolution_is_accurate_from_tone_to_broad_peak():
    """The quadrature in phi equals a brute-force kernel convolution; for a tone, at its main lobe."""
    f = np.arange(90, 111) * 0.1
    nu = np.linspace(-0.8, 0.8, 640001)
    w = hann_kernel(nu) * (nu[1] - nu[0])
    fn, a = 10.03, 1e-3
    for zeta, rtol in ((1e-4, 5e-3), (0.01, 3e-3), (0.05, 1e-6), (0.4, 1e-6)):
        x = np.array([math.log(a), fn, math.log(zeta), -80.0, 0.0])
        M, _ = pk._model(x, f, 10.0, 0.1, False)
        S1 = lambda g, z=zeta: a * (g / fn) ** 2 / ((1 - (g / fn) ** 2) ** 2 + (2 * z * g / fn) ** 2)  # noqa: E731
        brute = np.array([np.sum(w * S1(fk - nu)) for fk in f])
        # a tone: only the main lobe is accurate (the Lorentzian tails under the kernel's sidelobes are not)
        use = np.abs(f - fn) <= 0.15 if zeta < 1e-3 else slice(None)
        np.testing.assert_allclose(M[use], brute[use], rtol=rtol)


# ---------------------------------------------------------------------- the fit: polish and starts


def _stationarity(f, P, state):
    """The Newton step -H^-1 grad from the final pass's parameters to the minimum of its cost, in x_scale units
    (0 at a minimum)."""
    lo, hi, _ = pk._window_bins(f, state.centre, state.df)
    x = np.array(state.params)
    M, J = pk._model(x, f[lo:hi], state.centre, state.df, True)
    r = np.log(P[lo:hi]) - np.log(M)
    H = pk._cost_hessian(x, f[lo:hi], state.centre, state.df, r, M, J, central=True)
    return float(np.max(np.abs(np.linalg.solve(H, (-J / M[:, None]).T @ r)) / np.array(pk.X_SCALE)))


def test_cost_hessian_is_the_difference_of_the_analytic_gradient():
    f = np.arange(60, 141) * 0.1
    x = np.array([math.log(2e-3), 10.02, math.log(0.03), math.log(3e-6), 0.4])
    lnP = np.log(pk._model(x, f, 10.0, 0.1, False)[0]) + 0.05 * np.sin(7.0 * f)    # a residual that does not vanish
    y = x + np.array([0.05, 0.01, -0.03, 0.1, -0.2])

    def grad(z):
        M, J = pk._model(z, f, 10.0, 0.1, True)
        return (-J / M[:, None]).T @ (lnP - np.log(M))

    M, J = pk._model(y, f, 10.0, 0.1, True)
    H = pk._cost_hessian(y, f, 10.0, 0.1, lnP - np.log(M), M, J, central=True)
    ref = np.empty((5, 5))
    for j in range(5):
        h = 1e-6 * pk.X_SCALE[j]
        e = np.zeros(5)
        e[j] = h
        ref[:, j] = (grad(y + e) - grad(y - e)) / (2 * h)
    np.testing.assert_allclose(H, ref, rtol=1e-5, atol=1e-7 * np.abs(ref).max())


def test_polished_fit_is_the_minimum_whatever_its_start(sdof_record):
    """Every pass ends at its cost's stationary point: a fit started from a similar spectrum's fit (a sibling
    channel: another level, another noise floor) or from another peak's gives the cold start's features to
    round-off (scipy's fit alone stopped up to a few 1e-7 relative short of it, depending on its start)."""
    f = np.arange(1, 601) * 0.1
    S0 = sdof_psd_continuous(10.0, 10.0, 0.03)

    def spectrum(fn, zeta, level, floor):
        return expected_welch(f, lambda g: level * sdof_psd_continuous(g, fn, zeta) + floor * S0)

    P = spectrum(10.0, 0.03, 1.0, 2e-3)
    cold = features_from_psd(f, P)
    assert _stationarity(f, P, cold[5]) < 1e-9
    for other in (spectrum(10.0, 0.03, 9.0, 2e-3), spectrum(10.05, 0.035, 0.2, 1e-2), spectrum(14.0, 0.08, 1.0, 2e-3)):
        guess = features_from_psd(f, other)[5]
        warm = features_from_psd(f, P, guess=guess)
        np.testing.assert_allclose(warm[:3], cold[:3], rtol=1e-11)
        assert warm[3:5] == cold[3:5] and warm[5].n_passes == cold[5].n_passes
    # a record's noisy spectrum (the ingestion path) is polished too
    fr, Pr = welch_psd(sdof_record["y"], sdof_record["fs"])
    rec = features_from_psd(fr, Pr)
    assert rec[3] and _stationarity(fr, Pr, rec[5]) < 1e-9


def test_warm_start_gives_the_cold_start_result(sdof_record):
    f, segs = welch_segments(sdof_record["y"], sdof_record["fs"])
    total = segs.sum(axis=0)
    *_, state = features_from_psd(f, total / segs.shape[0])
    for i in (0, 17):
        P = (total - segs[i]) / (segs.shape[0] - 1)
        cold = features_from_psd(f, P)
        warm = features_from_psd(f, P, start=state)
        assert warm[3] and cold[3]
        assert abs(warm[0] - cold[0]) < 1e-6 and abs(warm[1] / cold[1] - 1) < 1e-9
        assert abs(warm[2] / cold[2] - 1) < 1e-5

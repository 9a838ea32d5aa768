"""Tests of calibration.spectrum (BENCH.md sections 4-6) against analytic truth.

Synthetic records come from processes whose PSD is known exactly:

- a sinusoid in white noise;
- a linear SDOF oscillator driven by white noise, simulated by its exact discrete-time equivalent
  (zero-order-hold state transition and Van Loan noise covariance, run through ``scipy.signal.lfilter``),
  whose sampled-process PSD is known in closed form;
- Gaussian records synthesised in the frequency domain, whose displacement, velocity and acceleration are
  exact derivatives of one another.
"""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import scipy.signal
from scipy.linalg import cholesky, expm

from calibration import spectrum as sp
from calibration.errors import ShimmyError
from calibration.spectrum import (
    ANALYSIS_PARAMS,
    RHO,
    Features,
    SpectrumError,
    expected_welch,
    expected_welch_grid,
    features_from_psd,
    hann_kernel,
    hann_kernel_weights,
    measure_features,
    welch_segments,
)

# ------------------------------------------------------------------------------------------- helpers


def sdof_discrete(fn, zeta, fs, qc=1.0):
    """Exact discretisation of y'' + 2 zeta w y' + w^2 y = n(t), E[n(t) n(s)] = qc delta(t - s).

    Returns lfilter coefficients (b_j, a) such that the sampled velocity is sum_j lfilter(b_j, a, z_j) for
    independent unit normal sequences z_0, z_1 (state noise L z with L L^T = Q_d).
    """
    w = 2.0 * np.pi * fn
    A = np.array([[0.0, 1.0], [-w * w, -2.0 * zeta * w]])
    h = 1.0 / fs
    F = np.zeros((4, 4))
    F[:2, :2] = -A
    F[:2, 2:] = np.array([[0.0, 0.0], [0.0, qc]])
    F[2:, 2:] = A.T
    E = expm(F * h)
    Phi = E[2:, 2:].T
    Qd = Phi @ E[:2, 2:]
    L = cholesky(0.5 * (Qd + Qd.T), lower=True)
    a = np.array([1.0, -np.trace(Phi), np.linalg.det(Phi)])
    # velocity = [0, 1] (zI - Phi)^-1 L z  ->  (L1j z + Phi10 L0j - Phi00 L1j) / (z^2 - tr z + det)
    bs = [np.array([0.0, L[1, j], Phi[1, 0] * L[0, j] - Phi[0, 0] * L[1, j]]) for j in range(2)]
    return bs, a


def simulate_sdof(fn, zeta, fs, duration, rng, qc=1.0, noise_sd=0.0):
    """Stationary sampled velocity of the SDOF oscillator [m/s], plus white measurement noise."""
    bs, a = sdof_discrete(fn, zeta, fs, qc)
    n_burn = int(30.0 / (zeta * 2.0 * np.pi * fn) * fs)  # transient decays by e^-30
    n = int(round(duration * fs))
    z = rng.standard_normal((2, n_burn + n))
    y = scipy.signal.lfilter(bs[0], a, z[0]) + scipy.signal.lfilter(bs[1], a, z[1])
    y = y[n_burn:]
    if noise_sd:
        y = y + noise_sd * rng.standard_normal(n)
    return y


def sdof_psd(f, fn, zeta, fs, qc=1.0, noise_sd=0.0):
    """Exact one-sided PSD of the sampled SDOF velocity (aliasing included) plus the noise [(m/s)^2/Hz]."""
    bs, a = sdof_discrete(fn, zeta, fs, qc)
    zi = np.exp(-2j * np.pi * np.asarray(f, dtype=float) / fs)
    den = a[0] + a[1] * zi + a[2] * zi * zi
    S = sum(np.abs((b[0] + b[1] * zi + b[2] * zi * zi) / den) ** 2 for b in bs)
    return 2.0 / fs * S + 2.0 * noise_sd ** 2 / fs


def sdof_psd_continuous(f, fn, zeta, qc=1.0):
    """One-sided velocity PSD of the continuous SDOF oscillator [(m/s)^2/Hz]."""
    w = 2.0 * np.pi * np.asarray(f, dtype=float)
    wn = 2.0 * np.pi * fn
    return 2.0 * qc * w * w / ((wn * wn - w * w) ** 2 + (2.0 * zeta * wn * w) ** 2)


def synthesise(velocity_psd, duration, fs, rng):
    """Periodic Gaussian record with the given velocity PSD: (displacement, velocity, acceleration)."""
    n = int(round(duration * fs))
    fk = np.arange(n // 2 + 1) * fs / n
    X = np.sqrt(velocity_psd(fk) * n * fs / 4.0) * (rng.standard_normal(fk.size) + 1j * rng.standard_normal(fk.size))
    X[0] = 0.0
    X[-1] = X[-1].real
    jw = 2j * np.pi * fk
    Xd = np.zeros_like(X)
    Xd[1:] = X[1:] / jw[1:]
    return np.fft.irfft(Xd, n), np.fft.irfft(X, n), np.fft.irfft(X * jw, n)


def band_integral(S, lo, hi, n=20001):
    x = np.linspace(lo, hi, n)
    return float(np.trapezoid(S(x), x))


@pytest.fixture(scope="module")
def sdof_record():
    """180 s of a 10 Hz, zeta = 0.02 oscillator at 250 Hz, with 5 % measurement noise (rms)."""
    fn, zeta, fs = 10.0, 0.02, 250.0
    rng = np.random.default_rng(20240601)
    y = simulate_sdof(fn, zeta, fs, 180.0, rng)
    noise_sd = 0.05 * float(np.std(y))
    y = y + noise_sd * rng.standard_normal(y.size)
    return {"y": y, "fn": fn, "zeta": zeta, "fs": fs, "noise_sd": noise_sd,
            "features": measure_features(y, fs)}


# ------------------------------------------------------------------------------------- Welch (5.1)


@pytest.mark.parametrize("fs", [2000.0, 1234.0])
def test_welch_segments_are_scipy_spectrogram_and_welch(fs):
    rng = np.random.default_rng(1)
    x = rng.standard_normal(int(37.3 * fs)) + 0.7  # DC offset: removed by the constant detrend
    f, segs = welch_segments(x, fs)
    nperseg = int(round(10 * fs))
    kw = dict(fs=fs, window="hann", nperseg=nperseg, noverlap=nperseg // 2, detrend="constant", scaling="density")
    fw, Pw = scipy.signal.welch(x, average="mean", **kw)
    fsg, _, Psg = scipy.signal.spectrogram(x, mode="psd", **kw)
    assert f.shape == (600,) and f[0] == pytest.approx(0.1) and f[-1] == pytest.approx(60.0)
    np.testing.assert_allclose(f, fw[1:601], rtol=1e-13)
    assert segs.shape == (Psg.shape[1], 600) == (6, 600)
    np.testing.assert_allclose(segs, Psg[1:601].T, rtol=1e-10)
    np.testing.assert_allclose(segs.mean(axis=0), Pw[1:601], rtol=1e-10)


def test_quantity_conversion_of_periodograms():
    rng = np.random.default_rng(2)
    x = rng.standard_normal(40 * 500)
    f, v = welch_segments(x, 500.0, "velocity")
    _, d = welch_segments(x, 500.0, "displacement")
    _, a = welch_segments(x, 500.0, " Acceleration ")
    w2 = (2 * np.pi * f) ** 2
    np.testing.assert_allclose(d, v * w2, rtol=1e-14)
    np.testing.assert_allclose(a, v / w2, rtol=1e-14)


def test_displacement_velocity_acceleration_records_give_the_same_features():
    """The same motion recorded as displacement, velocity and acceleration (exact derivatives)."""
    rng = np.random.default_rng(3)
    d, v, a = synthesise(lambda f: sdof_psd_continuous(f, 12.0, 0.03) + 1e-4 * np.exp(-f / 40.0), 60.0, 500.0, rng)
    fv, fd, fa = (measure_features(x, 500.0, q) for x, q in ((v, "velocity"), (d, "displacement"),
                                                              (a, "acceleration")))
    assert fv.resolved and fv.flags == ()
    for other in (fd, fa):
        assert other.resolved == fv.resolved and other.flags == fv.flags
        # the spectral-domain conversion is exact up to the window's smoothing of the (2 pi f)^2 tilt
        assert abs(other.frequency_hz - fv.frequency_hz) < 0.05 * fv.frequency_std
        assert abs(other.amplitude - fv.amplitude) < 0.05 * fv.amplitude_std
        assert abs(other.zeta - fv.zeta) < 0.05 * fv.zeta_std
        np.testing.assert_allclose(other.frequency_std, fv.frequency_std, rtol=0.05)
        np.testing.assert_allclose(other.psd[20:], fv.psd[20:], rtol=0.03)  # >= 2 Hz


# --------------------------------------------------------------------------- kernel and expectation (4)


def test_kernel_weights_sum_to_one_and_match_the_continuous_kernel():
    nu, w = hann_kernel_weights()
    assert nu.shape == w.shape == (257,)
    assert nu[0] == pytest.approx(-0.8) and nu[-1] == pytest.approx(0.8)
    assert math.isclose(w.sum(), 1.0, rel_tol=1e-14)
    np.testing.assert_allclose(w, w[::-1], rtol=1e-13)
    assert np.all(w >= 0) and w.argmax() == 128
    # the Hann transform vanishes at whole-bin offsets other than 0 and +-1
    assert np.all(np.abs(w[::16][[0, 1, 2, 3, 4, 5, 6, 10, 11, 12, 13, 14, 15, 16]]) < 1e-20)
    x = np.linspace(-0.8, 0.8, 400001)
    assert math.isclose(np.trapezoid(hann_kernel(x), x), 1.0, rel_tol=1e-9)
    assert np.all(hann_kernel([-0.81, 0.81, 5.0]) == 0.0)
    # K(0) of a 10 s Hann window: T * (1/2)^2 / (3/8) = (8/3) s (its ENBW is 1.5 bins)
    assert math.isclose(float(hann_kernel(0.0)), 10.0 / 1.5, rel_tol=1e-4)


def test_expected_welch_of_smooth_spectra_and_shapes():
    f = np.arange(1, 601) * 0.1
    np.testing.assert_allclose(expected_welch(f, lambda g: np.full_like(g, 3.0)), 3.0, rtol=1e-13)
    lin = expected_welch(f, lambda g: 1.0 + 0.5 * g)  # a symmetric kernel keeps a line (no folding above 0.8 Hz)
    np.testing.assert_allclose(lin[8:], 1.0 + 0.5 * f[8:], rtol=1e-13)
    grid = expected_welch_grid(f)
    assert grid.ndim == 1 and grid[0] == 0.0 and grid[-1] == pytest.approx(60.8)
    batch = np.stack([np.full(grid.size, 1.0), 1.0 + 0.5 * grid])
    np.testing.assert_allclose(expected_welch(f, batch), np.stack([np.ones(600), lin]), rtol=1e-13)
    # bins off the k * df lattice take the general path; it agrees with the lattice path
    S = lambda g: sdof_psd_continuous(g, 10.0, 0.05)  # noqa: E731
    off = expected_welch(f + 1e-6, S)
    np.testing.assert_allclose(off, expected_welch(f, S), rtol=2e-5)
    with pytest.raises(SpectrumError):
        expected_welch(f, np.ones(grid.size + 1))


def test_expected_welch_reproduces_the_mean_of_many_periodograms():
    """A narrow resonance (half-power width 0.1 Hz = 1 bin): the raw PSD misses, the expectation does not."""
    fn, zeta, fs = 10.0, 0.005, 200.0
    rng = np.random.default_rng(4)
    y = simulate_sdof(fn, zeta, fs, 1500.0, rng, noise_sd=0.002)
    f, segs = welch_segments(y, fs)
    M = segs.shape[0]
    mean = segs.mean(axis=0)
    S = lambda g: sdof_psd(g, fn, zeta, fs, noise_sd=0.002)  # noqa: E731
    expected = expected_welch(f, S)
    use = f >= 0.5  # the constant detrend removes power from the first bins
    sd = np.sqrt((1.0 + 2.0 * RHO) / M)  # relative standard deviation of a Welch mean
    z = (mean / expected - 1.0)[use] / sd
    assert 0.75 < np.mean(z * z) < 1.3
    assert np.max(np.abs(z)) < 5.0
    z_raw = (mean / S(f) - 1.0)[use] / sd
    assert np.max(np.abs(z_raw)) > 10.0  # without the kernel the peak is badly wrong


# ------------------------------------------------------------------------------------ features (5.2)


@pytest.mark.parametrize("f0", [10.0, 10.037, 10.05, 23.41, 47.3])
def test_sinusoid_in_white_noise(f0):
    fs, duration, a, noise_sd = 1000.0, 60.0, 1e-3, 2e-4
    rng = np.random.default_rng(int(f0 * 1000))
    t = np.arange(int(duration * fs)) / fs
    x = a * np.sin(2 * np.pi * f0 * t + 0.4) + noise_sd * rng.standard_normal(t.size)
    F = measure_features(x, fs)
    assert abs(F.frequency_hz - f0) < 0.01
    B = max(0.5, 0.1 * f0)
    truth = math.sqrt(a * a / 2.0 + 2.0 * B * 2.0 * noise_sd ** 2 / fs)  # band-RMS: tone + noise in f0 +- B
    assert abs(F.amplitude / truth - 1.0) < 0.01
    assert not F.resolved and math.isnan(F.zeta) and math.isnan(F.zeta_std)
    assert F.flags == ("unresolved",)
    # a limit-cycle record's segments are nearly identical: the floors apply
    assert F.frequency_std == pytest.approx(0.01) and F.amplitude_std == pytest.approx(0.01 * F.amplitude)


def test_sdof_features_recover_the_oscillator(sdof_record):
    F, fn, zeta = sdof_record["features"], sdof_record["fn"], sdof_record["zeta"]
    assert F.resolved and F.flags == () and F.n_segments == 35
    assert abs(F.frequency_hz - fn) < 3.0 * F.frequency_std
    assert abs(F.zeta - zeta) < 3.0 * F.zeta_std
    assert F.zeta_std < 0.3 * zeta and F.frequency_std < 0.1
    # amplitude: band-RMS of the true PSD over f_n +- B
    S = lambda g: sdof_psd(g, fn, zeta, sdof_record["fs"], noise_sd=sdof_record["noise_sd"])  # noqa: E731
    B = max(0.5, 0.1 * fn)
    A_true = math.sqrt(band_integral(S, fn - B, fn + B))
    assert abs(F.amplitude - A_true) < 3.0 * F.amplitude_std


def test_mean_welch_psd_matches_the_analytic_psd(sdof_record):
    F, fs = sdof_record["features"], sdof_record["fs"]
    expected = expected_welch(F.psd_freq, lambda g: sdof_psd(g, sdof_record["fn"], sdof_record["zeta"], fs,
                                                             noise_sd=sdof_record["noise_sd"]))
    use = F.psd_freq >= 0.5
    z = (F.psd / expected - 1.0)[use] / math.sqrt((1.0 + 2.0 * RHO) / F.n_segments)
    assert 0.7 < np.mean(z * z) < 1.4
    assert np.max(np.abs(z)) < 5.0


def test_expected_spectrum_features_are_the_oscillator_parameters():
    """Noise-free: the features of the expected Welch PSD of an SDOF are its f_n and zeta."""
    f = np.arange(1, 601) * 0.1
    for fn, zeta in ((10.0, 0.02), (23.7, 0.08), (6.3, 0.2)):
        floor = 1e-3 * sdof_psd_continuous(fn, fn, zeta)
        P = expected_welch(f, lambda g, fn=fn, zeta=zeta, floor=floor: sdof_psd_continuous(g, fn, zeta) + floor)
        fd, A, zd, resolved, flags, state = features_from_psd(f, P)
        assert resolved and flags == () and state.converged and 2 <= state.n_passes <= 5
        assert abs(fd - fn) < 1e-6 and abs(zd / zeta - 1) < 1e-5
        B = max(0.5, 0.1 * fd)
        assert A == pytest.approx(math.sqrt(sp._band_integral(f, P, fd - B, fd + B)), rel=1e-12)


def test_bench_predictions_reproduce_bench_md_table(bench_gear):
    """BENCH.md 1.3: predicted f_d, A_d, zeta_d of the 12 nominal conditions (independent implementation)."""
    from calibration.model import jacobian, model_parameters

    table = [  # L1, V, f_d [Hz], A_d [m/s], zeta_d
        (0.17, 5, 9.783, 2.889e-05, 0.0134), (0.17, 10, 10.384, 1.532e-05, 0.0356),
        (0.17, 15, 10.616, 1.085e-05, 0.0518), (0.17, 20, 10.730, 8.708e-06, 0.0629),
        (0.14, 5, 9.786, 1.946e-05, 0.0146), (0.14, 10, 10.379, 1.040e-05, 0.0390),
        (0.14, 15, 10.606, 7.405e-06, 0.0575), (0.14, 20, 10.708, 5.981e-06, 0.0703),
        (0.11, 5, 9.784, 1.362e-05, 0.0160), (0.11, 10, 10.366, 7.336e-06, 0.0428),
        (0.11, 15, 10.583, 5.275e-06, 0.0617), (0.11, 20, 10.680, 4.308e-06, 0.0729),
    ]
    L1 = np.array([r[0] for r in table])
    V = np.array([r[1] for r in table], dtype=float)
    A = jacobian(model_parameters(bench_gear, speed=V, strut_outer_length=L1, C_theta=0.30, C_sh=0.0))
    B = np.array([0, 0, 0, 0, 1.0, 1.0])
    C = np.array([0, 0, 0, 0.08, 0, 0])
    f = np.arange(1, 601) * 0.1
    for i, (_, v, f_ref, a_ref, z_ref) in enumerate(table):
        lam, vec = np.linalg.eig(A[i])
        residue = (C @ vec) * np.linalg.solve(vec, B)

        def S_v(g, lam=lam, residue=residue, v=v):  # BENCH.md 4 step 1, q = 1e-6 m, N0 = 1e-12
            H = (residue[None, :] / (2j * np.pi * g[:, None] - lam[None, :])).sum(axis=1)
            return np.abs(H) ** 2 * 1e-6 * v + 1e-12

        fd, ad, zd, resolved, flags, _ = features_from_psd(f, expected_welch(f, S_v))
        assert resolved and flags == ()
        assert abs(fd - f_ref) <= 0.0005 + 1e-9
        assert abs(ad - a_ref) <= 0.0005 * 10 ** math.floor(math.log10(a_ref)) + 1e-15
        assert abs(zd - z_ref) <= 0.00005 + 1e-9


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
        M, _ = sp._model(x, f, 10.0, 0.1, False)
        np.testing.assert_allclose(M, numpy_peak_model(x, f, 10.0), rtol=1e-9)


def test_peak_model_jacobian_is_exact():
    f = np.arange(60, 141) * 0.1
    for zeta in (1e-3, 0.02, 0.3):
        x = np.array([math.log(2e-3), 10.02, math.log(zeta), math.log(3e-6), 0.4])
        M, J = sp._model(x, f, 10.0, 0.1, True)
        for j in range(5):
            h = 1e-6 * max(1.0, abs(x[j]))
            xp, xm = x.copy(), x.copy()
            xp[j] += h
            xm[j] -= h
            fd = (sp._model(xp, f, 10.0, 0.1, False)[0] - sp._model(xm, f, 10.0, 0.1, False)[0]) / (2 * h)
            np.testing.assert_allclose(J[:, j], fd, rtol=2e-4, atol=1e-15 * M.max() / h)  # FD round-off


def test_peak_model_convolution_is_accurate_from_tone_to_broad_peak():
    """The quadrature in phi equals a brute-force kernel convolution; for a tone, at its main lobe."""
    f = np.arange(90, 111) * 0.1
    nu = np.linspace(-0.8, 0.8, 640001)
    w = hann_kernel(nu) * (nu[1] - nu[0])
    fn, a = 10.03, 1e-3
    for zeta, rtol in ((1e-4, 5e-3), (0.01, 3e-3), (0.05, 1e-6), (0.4, 1e-6)):
        x = np.array([math.log(a), fn, math.log(zeta), -80.0, 0.0])
        M, _ = sp._model(x, f, 10.0, 0.1, False)
        S1 = lambda g, z=zeta: a * (g / fn) ** 2 / ((1 - (g / fn) ** 2) ** 2 + (2 * z * g / fn) ** 2)  # noqa: E731
        brute = np.array([np.sum(w * S1(fk - nu)) for fk in f])
        # a tone: only the main lobe is accurate (the Lorentzian tails under the kernel's sidelobes are not)
        use = np.abs(f - fn) <= 0.15 if zeta < 1e-3 else slice(None)
        np.testing.assert_allclose(M[use], brute[use], rtol=rtol)


def _stationarity(f, P, state):
    """The Newton step -H^-1 grad from the final pass's parameters to the minimum of its cost, in x_scale units
    (0 at a minimum)."""
    lo, hi, _ = sp._window_bins(f, state.centre, state.df)
    x = np.array(state.params)
    M, J = sp._model(x, f[lo:hi], state.centre, state.df, True)
    r = np.log(P[lo:hi]) - np.log(M)
    H = sp._cost_hessian(x, f[lo:hi], state.centre, state.df, r, M, J, central=True)
    return float(np.max(np.abs(np.linalg.solve(H, (-J / M[:, None]).T @ r)) / np.array(sp.X_SCALE)))


def test_cost_hessian_is_the_difference_of_the_analytic_gradient():
    f = np.arange(60, 141) * 0.1
    x = np.array([math.log(2e-3), 10.02, math.log(0.03), math.log(3e-6), 0.4])
    lnP = np.log(sp._model(x, f, 10.0, 0.1, False)[0]) + 0.05 * np.sin(7.0 * f)    # a residual that does not vanish
    y = x + np.array([0.05, 0.01, -0.03, 0.1, -0.2])

    def grad(z):
        M, J = sp._model(z, f, 10.0, 0.1, True)
        return (-J / M[:, None]).T @ (lnP - np.log(M))

    M, J = sp._model(y, f, 10.0, 0.1, True)
    H = sp._cost_hessian(y, f, 10.0, 0.1, lnP - np.log(M), M, J, central=True)
    ref = np.empty((5, 5))
    for j in range(5):
        h = 1e-6 * sp.X_SCALE[j]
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
    fr, Pr = sp.welch_psd(sdof_record["y"], sdof_record["fs"])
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


# ---------------------------------------------------------------------------------- uncertainty (5.3)


def test_jackknife_u_matches_record_to_record_scatter():
    """20 independent 60 s records: the scatter of each feature is comparable to its mean u (factor 2)."""
    fn, zeta, fs = 10.0, 0.02, 250.0
    rng = np.random.default_rng(5)
    rows = []
    for _ in range(20):
        y = simulate_sdof(fn, zeta, fs, 60.0, rng)
        F = measure_features(y + 0.05 * np.std(y) * rng.standard_normal(y.size), fs)
        assert F.resolved and F.n_segments == 11
        rows.append((F.frequency_hz, F.frequency_std, math.log(F.amplitude), F.amplitude_std / F.amplitude,
                     F.zeta, F.zeta_std))
    r = np.array(rows)
    for k in (0, 2, 4):
        scatter = np.std(r[:, k], ddof=1)
        u = math.sqrt(np.mean(r[:, k + 1] ** 2))
        assert 0.5 < scatter / u < 2.0, (k, scatter, u)
    # and the features are unbiased within the Monte Carlo error of the mean
    assert abs(r[:, 0].mean() - fn) < 3 * np.std(r[:, 0], ddof=1) / math.sqrt(20)
    assert abs(r[:, 4].mean() - zeta) < 3 * np.std(r[:, 4], ddof=1) / math.sqrt(20) + 0.05 * zeta


def test_without_uncertainty_stds_are_nan(sdof_record):
    F = measure_features(sdof_record["y"][: 60 * 250], sdof_record["fs"], uncertainty=False)
    assert math.isnan(F.frequency_std) and math.isnan(F.amplitude_std) and math.isnan(F.zeta_std)
    assert F.resolved and math.isfinite(F.zeta)


# ---------------------------------------------------------------------------------------- flags


def test_clipping_flag(sdof_record):
    y, fs = sdof_record["y"][: 60 * 250], sdof_record["fs"]
    lsb = np.std(y) / 20.0
    assert "clipping" not in measure_features(np.round(y / lsb) * lsb, fs, uncertainty=False).flags
    level = 0.7 * np.max(np.abs(y))
    assert "clipping" in measure_features(np.clip(y, -level, level), fs, uncertainty=False).flags


def test_non_stationary_flag():
    fs = 250.0
    rng = np.random.default_rng(6)
    steady = simulate_sdof(10.0, 0.02, fs, 180.0, rng)
    assert "non_stationary" not in measure_features(steady, fs).flags
    drift = np.concatenate([simulate_sdof(10.0, 0.02, fs, 120.0, rng), simulate_sdof(10.5, 0.02, fs, 60.0, rng)])
    assert "non_stationary" in measure_features(drift, fs).flags


def test_low_peak_to_floor_flag(sdof_record):
    rng = np.random.default_rng(7)
    assert "low_peak_to_floor" in measure_features(rng.standard_normal(60 * 500), 500.0).flags
    assert "low_peak_to_floor" not in sdof_record["features"].flags


def test_edge_flag():
    """The 2-50 Hz maximum at the band's first bin: the run has no valid peak."""
    fs = 250.0
    t = np.arange(int(60 * fs)) / fs
    rng = np.random.default_rng(8)
    # a 1.75 Hz tone: its Hann leakage falls monotonically through the band
    F = measure_features(np.sin(2 * np.pi * 1.75 * t) + 1e-3 * rng.standard_normal(t.size), fs)
    assert "edge" in F.flags and not F.resolved
    assert F.frequency_hz == pytest.approx(2.0, abs=0.1)
    assert math.isnan(F.zeta) and math.isnan(F.frequency_std) and math.isnan(F.amplitude_std)
    # the expected spectrum of a 1 Hz resonance
    f = np.arange(1, 601) * 0.1
    fd, A, zd, resolved, flags, state = features_from_psd(f, expected_welch(f, lambda g: sdof_psd_continuous(
        g, 1.0, 0.05) + 1e-9))
    assert flags[0] == "edge" and state is None and not resolved and math.isnan(zd)
    assert fd == pytest.approx(2.0, abs=0.05)


# ------------------------------------------------------------------------------------ validation


@pytest.mark.parametrize(
    ("samples", "fs", "quantity", "code", "words"),
    [
        (np.array([]), 2000.0, "velocity", "empty", ["empty", "30 s"]),
        (np.r_[np.zeros(70000), np.nan, np.ones(10)], 2000.0, "velocity", "non_finite", ["1 non-finite", "70000"]),
        (np.r_[np.ones(70000), np.inf], 2000.0, "velocity", "non_finite", ["non-finite", "NaN or inf"]),
        (np.ones(59999) + np.arange(59999) % 3, 2000.0, "velocity", "too_short",
         ["29.9995 s", "4 Welch segment", "at least 30 s", "5 segments"]),
        (np.random.default_rng(0).standard_normal(50 * 100), 100.0, "velocity", "sampling_rate",
         ["100 Hz", "> 120 Hz", "60 Hz"]),
        (np.random.default_rng(0).standard_normal(40 * 500), 500.0, "pressure", "quantity",
         ["'pressure'", "velocity", "displacement", "acceleration"]),
        (np.full(40 * 500, 0.25), 500.0, "velocity", "constant", ["constant"]),
        (np.ones((40 * 500, 2)), 500.0, "velocity", "shape", ["1-D", "(20000, 2)"]),
    ],
)
def test_validation_errors(samples, fs, quantity, code, words):
    with pytest.raises(SpectrumError) as info:
        measure_features(samples, fs, quantity)
    assert isinstance(info.value, ShimmyError) and isinstance(info.value, ValueError)
    assert info.value.code == code
    for word in words:
        assert word in str(info.value), (word, str(info.value))
    with pytest.raises(SpectrumError):
        welch_segments(samples, fs, quantity)


def test_features_from_psd_validation():
    f = np.arange(1, 601) * 0.1
    with pytest.raises(SpectrumError, match="> 0"):
        features_from_psd(f, np.zeros(600))
    with pytest.raises(SpectrumError, match="non-finite"):
        features_from_psd(f, np.r_[np.nan, np.ones(599)])
    with pytest.raises(SpectrumError, match="peak band"):
        features_from_psd(f[:300], np.ones(300))
    with pytest.raises(SpectrumError, match="uniformly"):
        features_from_psd(f ** 1.01, np.ones(600))


# ---------------------------------------------------------------------------- determinism, serialisation


def test_features_are_deterministic(sdof_record):
    y = sdof_record["y"].copy()
    again = measure_features(y, sdof_record["fs"])
    assert np.array_equal(y, sdof_record["y"])  # the input is not modified
    assert again == sdof_record["features"]
    assert again.to_dict() == sdof_record["features"].to_dict()


def test_to_dict_round_trip_is_strict_json(sdof_record):
    t = np.arange(60 * 500) / 500
    tone = measure_features(np.sin(2 * np.pi * 12.34 * t) + 0.01 * np.cos(2 * np.pi * 77 * t), 500.0)
    for F in (sdof_record["features"], tone):
        text = json.dumps(F.to_dict(), allow_nan=False)
        back = Features.from_dict(json.loads(text))
        assert back == F
        assert back.psd.dtype == np.float64 and not back.psd.flags.writeable
    assert tone.to_dict()["zeta"] is None and tone.to_dict()["zeta_std"] is None
    with pytest.raises(AttributeError):
        tone.frequency_hz = 1.0  # frozen


def test_analysis_params_are_json_and_versioned():
    text = json.dumps(ANALYSIS_PARAMS, allow_nan=False, sort_keys=True)
    assert json.loads(text) == ANALYSIS_PARAMS
    assert ANALYSIS_PARAMS["algorithm_version"] == sp.ALGORITHM_VERSION
    assert ANALYSIS_PARAMS["uncertainty"]["rho"] == RHO

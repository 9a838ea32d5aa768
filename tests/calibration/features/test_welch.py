"""Tests of calibration.features.welch (BENCH.md sections 4, 5.1 and 6) against analytic truth: the Welch
periodograms are scipy's, the quantity conversion is exact, the expected Welch PSD is the mean of many
periodograms, and a record that cannot be analysed is refused with its reason."""

from __future__ import annotations

import math

import numpy as np
import pytest
import scipy.signal

from calibration.errors import ShimmyError
from calibration.features import (
    SpectrumError,
    expected_welch,
    expected_welch_grid,
    hann_kernel,
    hann_kernel_weights,
    measure_features,
    welch_segments,
)
from calibration.features.main_peak import RHO
from tests.calibration.features.sdof import sdof_psd, sdof_psd_continuous, simulate_sdof, synthesise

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


# ---------------------------------------------------------------------- kernel and expectation (4)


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


def test_mean_welch_psd_matches_the_analytic_psd(sdof_record):
    F, fs = sdof_record["features"], sdof_record["fs"]
    expected = expected_welch(F.psd_freq, lambda g: sdof_psd(g, sdof_record["fn"], sdof_record["zeta"], fs,
                                                             noise_sd=sdof_record["noise_sd"]))
    use = F.psd_freq >= 0.5
    z = (F.psd / expected - 1.0)[use] / math.sqrt((1.0 + 2.0 * RHO) / F.n_segments)
    assert 0.7 < np.mean(z * z) < 1.4
    assert np.max(np.abs(z)) < 5.0


# -------------------------------------------------------------------------------------- validation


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

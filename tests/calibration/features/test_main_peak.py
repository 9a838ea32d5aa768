"""Tests of calibration.features.main_peak (BENCH.md sections 5.2 and 5.3) against analytic truth: the
features of a sinusoid, of a simulated oscillator and of expected spectra, their jackknife uncertainties,
the quality flags, and the features' serialisation."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest

from calibration.features import (
    ANALYSIS_PARAMS,
    Features,
    SpectrumError,
    expected_welch,
    features_from_psd,
    measure_features,
)
from calibration.features import main_peak as mp
from calibration.features.main_peak import RHO
from tests.calibration.features.sdof import band_integral, sdof_psd, sdof_psd_continuous, simulate_sdof

# ---------------------------------------------------------------------------------- features (5.2)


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
        assert A == pytest.approx(math.sqrt(mp._band_integral(f, P, fd - B, fd + B)), rel=1e-12)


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


# ------------------------------------------------------------------------------- uncertainty (5.3)


@pytest.mark.parametrize("n", [8, pytest.param(20, marks=pytest.mark.study)])
def test_jackknife_u_matches_record_to_record_scatter(n):
    """n independent 60 s records: the scatter of each feature is comparable to its mean u (factor 2; with 8
    records the scatter's own relative error is about 27 %, with 20 (``-m study``) about 16 %)."""
    fn, zeta, fs = 10.0, 0.02, 250.0
    rng = np.random.default_rng(5)
    rows = []
    for _ in range(n):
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
    assert abs(r[:, 0].mean() - fn) < 3 * np.std(r[:, 0], ddof=1) / math.sqrt(n)
    assert abs(r[:, 4].mean() - zeta) < 3 * np.std(r[:, 4], ddof=1) / math.sqrt(n) + 0.05 * zeta


def test_without_uncertainty_stds_are_nan(sdof_record):
    F = measure_features(sdof_record["y"][: 60 * 250], sdof_record["fs"], uncertainty=False)
    assert math.isnan(F.frequency_std) and math.isnan(F.amplitude_std) and math.isnan(F.zeta_std)
    assert F.resolved and math.isfinite(F.zeta)


# ------------------------------------------------------------------------------------------- flags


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


# -------------------------------------------------------------------------------------- validation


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


# ---------------------------------------------------------------------- determinism, serialisation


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
    assert ANALYSIS_PARAMS["algorithm_version"] == mp.ALGORITHM_VERSION
    assert ANALYSIS_PARAMS["uncertainty"]["rho"] == RHO

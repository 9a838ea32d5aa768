"""The synthetic bench-record generator (calibration.synth, BENCH.md section 7).

Checks against analytic truths: the stationary Lyapunov variance of z_m phi' (BENCH.md sections 2-3, 7)
with its sampling error from the autocovariance, the discrete-time Lyapunov identity of the exact
discretisation, the measurement-noise level sigma_n = noise_asd sqrt(fs/2), the spec's limit-cycle check
frequency (BENCH.md section 8.4) and the gear file's calibrated values (BENCH.md section 1.1).
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from calibration.errors import ConditionError
from calibration.linearise import lyapunov_covariance
from calibration.model import DISTURBANCE_INPUT, jacobian
from calibration.simulate import dominant_frequency, etd2_coefficients, process_noise_covariance
from calibration.synth import (
    GENERATOR_STEP,
    Truth,
    condition_parameters,
    nominal_truth,
    synth_record,
)


def test_nominal_truth_is_the_spec_values(bench_gear):
    """BENCH.md section 1.1: k_lambda 1.0, c_theta 0.30, C_phi 3.0, q 1e-6."""
    t = nominal_truth(bench_gear)
    assert t == Truth(k_lambda=1.0, c_theta=pytest.approx(0.30), C_phi=3.0, q=1e-6)


def test_condition_mapping_c_theta_enters_as_C_theta(bench_gear):
    p = condition_parameters(bench_gear, 0.14, 10.0, truth={"c_theta": 0.25, "k_lambda": 0.8})
    assert p["C_theta"] == pytest.approx(0.25) and p["C_sh"] == 0.0
    assert p["k_lambda"] == pytest.approx(0.8) and p["C_phi"] == pytest.approx(3.0)
    assert p.variant == "paper"


def test_exact_discretisation_keeps_the_stationary_covariance(bench_gear):
    """Sigma_inf = e^{Ah} Sigma_inf e^{A^T h} + Q_d: the linear part of the generator is stationary from the start."""
    A = jacobian(condition_parameters(bench_gear, 0.17, 20.0))
    W = 0.5 * 1e-6 * 20.0
    S = lyapunov_covariance(A, W)
    np.testing.assert_allclose(A @ S + S @ A.T + W * np.outer(DISTURBANCE_INPUT, DISTURBANCE_INPUT), 0.0,
                               atol=1e-9 * np.abs(A @ S).max())
    E = etd2_coefficients(A, GENERATOR_STEP).expA
    Q = process_noise_covariance(A, DISTURBANCE_INPUT, W, GENERATOR_STEP)
    np.testing.assert_allclose(E @ S @ E.T + Q, S, rtol=1e-6, atol=1e-9 * np.abs(S).max())


def _predicted_variance(A: np.ndarray, q: float, V: float, z_m: float, noise_rms: float, T: float, n: int):
    """Stationary variance of v = z_m phi' + n and the standard error of a sample variance over T.

    Var(s^2) ~ (2/T) int R(tau)^2 dtau (Gaussian process); int_0^inf R^2 = c X c^T with
    A X + X A^T + (Sigma c^T)(c Sigma) = 0. White measurement noise adds sigma_n^2 and 2 sigma_n^4 / n.
    """
    S = lyapunov_covariance(A, 0.5 * q * V)
    c = np.zeros(6)
    c[3] = z_m
    var = float(c @ S @ c)
    X = scipy.linalg.solve_continuous_lyapunov(A, -np.outer(S @ c, c @ S))
    sd = np.sqrt(4.0 * float(c @ X @ c) / T + 2.0 * noise_rms**4 / n)
    return var + noise_rms**2, sd


@pytest.mark.parametrize("L1, V", [(0.17, 20.0), (0.11, 10.0)])
def test_stable_record_variance_matches_lyapunov(bench_gear, L1, V):
    y, meta = synth_record(bench_gear, L1, V, duration=60.0, seed=11)
    assert meta["linearly_stable"] and meta["start"] == "stationary" and meta["pre_roll"] == 2.0
    A = jacobian(condition_parameters(bench_gear, L1, V))
    var, sd = _predicted_variance(A, 1e-6, V, 0.08, meta["noise_rms"], 60.0, y.size)
    z = (y.var() - var) / sd
    assert abs(z) < 3.5, (y.var(), var, sd)


def test_measurement_noise_level(bench_gear):
    """With q -> 0 the record is the vibrometer noise alone: sigma_n = noise_asd sqrt(fs/2) (BENCH.md section 3)."""
    y, meta = synth_record(bench_gear, 0.17, 10.0, duration=30.0, seed=5, truth={"q": 1e-20})
    sigma = 1e-6 * np.sqrt(2000.0 / 2.0)
    assert meta["noise_rms"] == pytest.approx(sigma)
    assert y.std() == pytest.approx(sigma, rel=4.0 * np.sqrt(0.5 / y.size))


def test_same_seed_same_record(bench_gear):
    a, ma = synth_record(bench_gear, 0.14, 15.0, duration=5.0, seed=123)
    b, mb = synth_record(bench_gear, 0.14, 15.0, duration=5.0, seed=123)
    c, _ = synth_record(bench_gear, 0.14, 15.0, duration=5.0, seed=124)
    np.testing.assert_array_equal(a, b)
    assert ma == mb
    assert not np.array_equal(a, c)


def test_record_length_dtype_and_rates(bench_gear):
    y, meta = synth_record(bench_gear, 0.11, 5.0, fs=25000, duration=1.5, seed=1)
    assert y.dtype == np.float64 and y.shape == (37500,)
    assert meta["fs"] == 25000.0 and meta["n_samples"] == 37500 and meta["unit"] == "m/s"
    with pytest.raises(ConditionError):
        synth_record(bench_gear, 0.11, 5.0, fs=2000.5, duration=1.0)
    with pytest.raises(ConditionError):
        synth_record(bench_gear, 0.11, 5.0, duration=1.0, truth={"q": -1.0})


def test_unstable_record_is_a_limit_cycle_near_the_spec_frequency(bench_gear):
    """BENCH.md section 8.4: c_theta = 0.20, V = 5 m/s, L1 = 0.17 m -> limit cycle, f_d pred 8.8401 Hz."""
    y, meta = synth_record(bench_gear, 0.17, 5.0, duration=20.0, seed=3, truth={"c_theta": 0.20})
    assert not meta["linearly_stable"] and meta["start"] == "deterministic" and meta["pre_roll"] == 30.0
    t = np.arange(y.size) / meta["fs"]
    # the 180 Hz bending resonance carries broadband power: look at the shimmy band only
    f = dominant_frequency(t, _lowpass(y, meta["fs"], 50.0))
    assert f == pytest.approx(8.8401, abs=0.02)
    # amplitude ~10 x the stable one (BENCH.md section 8.4): A_d pred 2.78e-4 m/s, RMS of the tone
    assert 2.0e-4 < np.std(_lowpass(y, meta["fs"], 20.0)) < 3.5e-4


def _lowpass(y: np.ndarray, fs: float, fc: float) -> np.ndarray:
    import scipy.signal

    sos = scipy.signal.butter(6, fc, fs=fs, output="sos")
    return scipy.signal.sosfiltfilt(sos, y)


def test_torsion_channel_uses_the_same_noise_path(bench_gear):
    lat, _ = synth_record(bench_gear, 0.17, 10.0, duration=2.0, seed=9)
    tor, meta = synth_record(bench_gear, 0.17, 10.0, duration=2.0, seed=9, channel="torsion")
    assert meta["channel"] == "torsion" and meta["z_m"] is None
    assert tor.shape == lat.shape and not np.array_equal(tor, lat)

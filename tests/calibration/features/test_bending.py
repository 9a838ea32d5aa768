"""Bending-peak features (BENCH.md 9.3): measured against predicted, availability, smoothness."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.bench import BenchRuns, predict_channels
from calibration.features import (
    BendingFeatures,
    bending_bins,
    bending_from_psd,
    bending_grid,
    expected_welch,
    expected_welch_bending,
    measure_bending,
)
from calibration.synth import synth_record

TRUTH = {"k_lambda": 1.0, "c_theta": 0.30, "C_phi": 3.0, "q": 1.0e-6}


def test_expected_welch_bending_is_the_spec_sum():
    S = lambda f: 1.0 / (1.0 + ((f - 180.3) / 1.7) ** 2) + 1e-3  # noqa: E731
    f = bending_bins()
    assert f[0] == pytest.approx(95.0) and f[-1] == pytest.approx(525.0)
    np.testing.assert_allclose(expected_welch_bending(S(bending_grid())), expected_welch(f, S), rtol=1e-12)


@pytest.mark.study   # long simulated records
@pytest.mark.parametrize("L1, V, seed", [(0.17, 10.0, 11), (0.11, 20.0, 12)])
def test_measured_bending_agrees_with_prediction(bench_gear, L1, V, seed):
    x, _ = synth_record(bench_gear, L1, V, fs=2000, duration=60.0, seed=seed)
    b = measure_bending(x, 2000)
    assert b.available and b.reason is None
    pred = predict_channels(bench_gear, BenchRuns.from_records(bench_gear, [{"strut_outer_length": L1, "speed": V}]),
                            TRUTH)
    assert pred.bending_available[0]
    # BENCH.md 9.3: u(f_b) 0.05-0.07 Hz, u(A_b) 1-2 %, u(zeta_b) at its 0.001 floor (60 s: a bit wider)
    assert 0.01 <= b.frequency_std < 0.2
    assert 0.01 * b.amplitude <= b.amplitude_std < 0.05 * b.amplitude
    assert b.zeta_std >= 0.001
    for meas, std, p in ((b.frequency_hz, b.frequency_std, pred.bending_frequency_hz[0]),
                         (np.log(b.amplitude), b.amplitude_std / b.amplitude, np.log(pred.bending_amplitude[0])),
                         (b.zeta, b.zeta_std, pred.bending_zeta[0])):
        assert abs(meas - p) / std < 3.5


def test_bending_unavailable_when_fs_too_low(bench_gear):
    x, _ = synth_record(bench_gear, 0.17, 10.0, fs=1000, duration=40.0, seed=1)
    b = measure_bending(x, 1000)
    assert not b.available and b.flags == ("bending_unavailable",)
    assert "Nyquist" in b.reason and "500" in b.reason and "1050" in b.reason
    assert np.isnan(b.frequency_hz) and np.isnan(b.zeta_std)
    y, _ = synth_record(bench_gear, 0.17, 10.0, fs=150, duration=40.0, seed=1)
    low = measure_bending(y, 150)
    assert not low.available and "below the bending-peak band" in low.reason
    assert BendingFeatures.from_dict(low.to_dict()) == low


def test_no_peak_in_band_is_flagged_not_an_error():
    f = bending_bins()
    P = np.exp(-f / 100.0)  # monotone: the maximum sits at the 100 Hz band edge
    feats, fit = bending_from_psd(f, P)
    assert not feats.available and fit is None and "band edge" in feats.reason


def test_bending_features_are_smooth_under_small_parameter_steps(bench_gear):
    """BENCH.md 9.3: without the taper and the multistart the fit jumped (+-0.04 Hz) under 1e-3 steps."""
    runs = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": V}
                                               for L, V in ((0.17, 5.0), (0.11, 20.0))])
    for name in ("C_phi", "k_lambda"):
        rows = []
        for i in range(-6, 7):
            th = dict(TRUTH)
            th[name] = TRUTH[name] * np.exp(1e-3 * i)
            p = predict_channels(bench_gear, runs, th)
            rows.append(np.concatenate([p.bending_frequency_hz, np.log(p.bending_amplitude), p.bending_zeta]))
        v = np.array(rows)
        d1 = np.diff(v, axis=0)
        d2 = np.diff(v, 2, axis=0)
        # a jump between local minima would show as one second difference of the size of the steps;
        # a smooth curve has second differences ~1e-3 of the first ones
        scale = np.abs(d1).max(axis=0) + np.array([1e-6] * 2 + [1e-7] * 2 + [1e-7] * 2)
        assert np.all(np.abs(d2).max(axis=0) < 0.02 * scale), name
        # the sensitivities have the physics' signs (BENCH.md 9.2-9.3)
        if name == "C_phi":
            assert np.all(d1[:, 4:] > 0) and np.all(d1[:, 2:4] < 0)   # zeta_b up, A_b down
        else:
            assert np.all(d1[:, 2:4] > 0)                              # A_b ~ sqrt(q) k_lambda

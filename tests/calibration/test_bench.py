"""Bench forward model (BENCH.md section 4) against the spec's independent check values and synthetic records."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.linalg

from calibration.bench import BenchRuns, bench_parameters, predict_channels, velocity_psd
from calibration.features import measure_features
from calibration.model import jacobian
from calibration.synth import synth_record

TRUTH = {"k_lambda": 1.0, "c_theta": 0.30, "C_phi": 3.0, "q": 1.0e-6}

# BENCH.md section 1.3: predicted f_d [Hz], A_d [m/s], zeta_d on the 3 x 4 grid (independent implementation)
TABLE_1_3 = {
    (0.17, 5): (9.783, 2.889e-05, 0.0134), (0.17, 10): (10.384, 1.532e-05, 0.0356),
    (0.17, 15): (10.616, 1.085e-05, 0.0518), (0.17, 20): (10.730, 8.708e-06, 0.0629),
    (0.14, 5): (9.786, 1.946e-05, 0.0146), (0.14, 10): (10.379, 1.040e-05, 0.0390),
    (0.14, 15): (10.606, 7.405e-06, 0.0575), (0.14, 20): (10.708, 5.981e-06, 0.0703),
    (0.11, 5): (9.784, 1.362e-05, 0.0160), (0.11, 10): (10.366, 7.336e-06, 0.0428),
    (0.11, 15): (10.583, 5.275e-06, 0.0617), (0.11, 20): (10.680, 4.308e-06, 0.0729),
}


def grid_runs(gear, cells):
    return BenchRuns.from_records(gear, [{"strut_outer_length": L, "speed": V, "id": f"{L}-{V}"} for L, V in cells])


def test_predicted_features_match_spec_table(bench_gear):
    runs = grid_runs(bench_gear, TABLE_1_3)
    pf = predict_channels(bench_gear, runs, TRUTH, bending=False)
    expected = np.array(list(TABLE_1_3.values()))
    assert np.all(pf.stable) and np.all(pf.resolved)
    np.testing.assert_allclose(pf.frequency_hz, expected[:, 0], atol=6e-4)
    np.testing.assert_allclose(pf.amplitude, expected[:, 1], rtol=6e-4)
    np.testing.assert_allclose(pf.zeta, expected[:, 2], atol=6e-5)


def test_amplitude_falls_as_strut_shortens(bench_gear):
    """The paper's bench claim (Figure 12b), reproduced through 1/K_phi(L1): A(11 cm)/A(17 cm) = 0.47-0.49."""
    runs = grid_runs(bench_gear, [(L, V) for V in (5, 10, 15, 20) for L in (0.17, 0.11)])
    a = predict_channels(bench_gear, runs, TRUTH, bending=False).amplitude.reshape(4, 2)
    np.testing.assert_allclose(a[:, 1] / a[:, 0], [0.47, 0.48, 0.49, 0.49], atol=0.006)


def test_limit_cycle_branch_matches_spec(bench_gear):
    """BENCH.md section 8.4: c_theta = 0.20, V = 5 m/s is unstable; predicted features of the limit cycle."""
    runs = grid_runs(bench_gear, [(0.17, 5), (0.11, 5)])
    pf = predict_channels(bench_gear, runs, dict(TRUTH, c_theta=0.20), bending=False)
    assert not np.any(pf.stable) and not np.any(pf.resolved)
    np.testing.assert_allclose(pf.max_real, [1.280, 1.250], atol=6e-4)
    np.testing.assert_allclose(pf.frequency_hz, [8.8401, 8.8629], atol=3e-3)
    np.testing.assert_allclose(pf.amplitude, [2.7834e-04, 1.3319e-04], rtol=3e-3)


def test_velocity_psd_integrates_to_stationary_variance(bench_gear):
    runs = grid_runs(bench_gear, [(0.17, 5), (0.14, 15), (0.11, 20)])
    params = bench_parameters(bench_gear, runs, TRUTH)
    f = np.linspace(0.0, 3000.0, 600_001)
    var = np.trapezoid(velocity_psd(params, runs.z_m, TRUTH["q"], f), f, axis=1)
    A = jacobian(params)
    B = np.zeros((6, 1))
    B[4] = B[5] = 1.0
    for k in range(runs.size):
        Q = TRUTH["q"] * runs.speed[k] / 2.0  # two-sided intensity S_w/2
        sigma = scipy.linalg.solve_continuous_lyapunov(A[k], -Q * (B @ B.T))
        assert var[k] == pytest.approx(runs.z_m[k] ** 2 * sigma[3, 3], rel=2e-4)


@pytest.mark.study   # long simulated records
def test_prediction_matches_long_synthetic_records(bench_gear):
    """The forward model's features agree with those measured on 180 s synthetic records (BENCH.md 8.2)."""
    cells = [(0.17, 10), (0.14, 20), (0.11, 15)]
    pf = predict_channels(bench_gear, grid_runs(bench_gear, cells), TRUTH, bending=False)
    for k, (L, V) in enumerate(cells):
        v, meta = synth_record(bench_gear, L, V, fs=2000.0, duration=180.0, seed=100 + k, truth=TRUTH)
        m = measure_features(v, meta["fs"])
        assert abs(m.frequency_hz - pf.frequency_hz[k]) < 3.5 * m.frequency_std
        assert abs(np.log(m.amplitude / pf.amplitude[k])) < 3.5 * m.amplitude_std / m.amplitude
        assert abs(m.zeta - pf.zeta[k]) < 3.5 * m.zeta_std


def test_limit_cycles_and_peak_fits_on_threads_equal_the_sequential_ones(bench_gear):
    """The compiled kernels that release the GIL (ETD2 limit cycle, peak model) give bit-identical spectra and
    features on concurrent threads: the re-extracted prediction and Jacobian rely on it."""
    from calibration.bench import Channel, channel_spectra, limit_cycle_psds, thread_map
    from calibration.features import features_from_psd

    runs = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": 12.0, "load": 250.0,
                                                "channels": [Channel("lateral", 0.08), Channel("torsion", 0.05)]}
                                               for L in (0.12, 0.13, 0.14, 0.15)])
    sp = channel_spectra(bench_gear, runs, {"k_lambda": 1.0, "c_theta": 0.3, "C_phi": 3.0, "q": 1e-6})
    assert (sp.max_real_run > 0).all()                  # every run on the limit-cycle branch
    out = sp.table.output_matrix()[:2]

    def one(k):
        f, P = limit_cycle_psds(sp.params.values[k], out, 0.0)
        return P, [features_from_psd(f, row)[:3] for row in P]

    sequential = [one(k) for k in range(runs.size)]
    threaded = thread_map(one, list(range(runs.size)), workers=4)
    for (P1, f1), (P2, f2) in zip(sequential, threaded, strict=True):
        np.testing.assert_array_equal(P1, P2)
        assert f1 == f2


def test_sibling_fits_started_from_each_other_are_the_cold_fits(bench_gear):
    """Each main peak fit of a run's siblings starts from the previous sibling's fit; every pass ends at its
    minimum, so the features are those of a cold-started fit of the same spectrum to round-off."""
    from calibration.bench import Channel, channel_features, channel_spectra
    from calibration.features import features_from_psd

    theta = {"k_lambda": 0.85, "c_theta": 0.33, "C_phi": 3.6, "q": 1.3e-6}
    chans = [Channel("lateral", float(z)) for z in np.linspace(0.02, 0.16, 5)] + \
        [Channel("torsion", float(r)) for r in np.linspace(0.02, 0.09, 4)]
    runs = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": V, "channels": chans}
                                               for L, V in ((0.17, 5.0), (0.11, 20.0))])
    sp = channel_spectra(bench_gear, runs, theta, bending=False)
    pred, fits = channel_features(sp, bending=False)
    for c in range(sp.table.size):
        fd, ad, zd, resolved, flags, state = features_from_psd(sp.bins, sp.psd[c])
        np.testing.assert_allclose([pred.frequency_hz[c], pred.amplitude[c], pred.zeta[c]], [fd, ad, zd], rtol=1e-11)
        assert resolved and pred.resolved[c] and fits.main[c].n_passes == state.n_passes

def test_sibling_channels_share_their_run_and_role_spectrum(bench_gear):
    """Channels of one run and role (siblings) take pos^2 x the unit-position expected spectrum + N0: the same
    spectra as each channel predicted alone (its own transfer function) to round-off, the same features to the
    peak fits' stopping tolerance; a run without siblings keeps the channel-by-channel path bit for bit."""
    from calibration.bench import Channel, channel_features, channel_spectra, sibling_groups

    theta = {"k_lambda": 0.85, "c_theta": 0.33, "C_phi": 3.6, "q": 1.3e-6}
    chans = [Channel("lateral", z, n0) for z, n0 in ((0.02, 1e-12), (0.09, 4e-12), (0.16, None))] + \
        [Channel("torsion", r) for r in (0.02, 0.05, 0.09)]
    cells = ((0.17, 5.0), (0.11, 20.0))
    runs = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": V, "channels": chans}
                                               for L, V in cells])
    sp = channel_spectra(bench_gear, runs, theta)
    group, shared = sibling_groups(sp.table, np.arange(sp.table.size))
    assert shared.all() and np.unique(group).size == 4           # 2 runs x 2 roles
    pred = channel_features(sp)[0].feature_matrix()
    for c, ch in enumerate(chans * len(cells)):
        L, V = cells[c // len(chans)]
        alone = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": V, "channels": [ch]}])
        one = channel_spectra(bench_gear, alone, theta)
        np.testing.assert_allclose(sp.psd[c], one.psd[0], rtol=1e-13, atol=0)
        if ch.role == "lateral":
            np.testing.assert_allclose(sp.bending_psd[c], one.bending_psd[0], rtol=1e-13, atol=0)
        else:
            assert np.isnan(sp.bending_psd[c]).all()
        # a 1e-14 change of the spectrum moves a fit's stopping point by up to a few 1e-9 (zeta)
        np.testing.assert_allclose(pred[c], channel_features(one)[0].feature_matrix()[0], rtol=2e-8)

    pair = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": V,
                                                "channels": [Channel("lateral", 0.08), Channel("torsion", 0.05)]}
                                               for L, V in cells])
    sp2 = channel_spectra(bench_gear, pair, theta)
    assert not sibling_groups(sp2.table, np.arange(sp2.table.size))[1].any()
    for c in range(sp2.table.size):
        alone = BenchRuns.from_records(bench_gear, [{"strut_outer_length": cells[c // 2][0], "speed": cells[c // 2][1],
                                                     "channels": [pair.channels[c // 2][c % 2]]}])
        one = channel_spectra(bench_gear, alone, theta)
        np.testing.assert_array_equal(sp2.psd[c], one.psd[0])
        np.testing.assert_array_equal(sp2.bending_psd[c], one.bending_psd[0])

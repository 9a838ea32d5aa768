"""Multi-channel runs at the library level: torsion output, the linear step, synth_run, bad input."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.bench import BenchRuns, Channel, predict_channels
from calibration.errors import ConditionError
from calibration.features import ChannelError, ChannelRecord, check_channels, measure_channels
from calibration.model import jacobian
from calibration.synth import synth_record, synth_run

TRUTH = {"k_lambda": 1.0, "c_theta": 0.30, "C_phi": 3.0, "q": 1.0e-6}
GRID = [(0.17, 5.0), (0.14, 15.0), (0.11, 20.0)]


def _runs(gear, channels, noise=None):
    return BenchRuns.from_records(gear, [{"strut_outer_length": L, "speed": V, "channels": channels,
                                          "noise_psd": noise} for L, V in GRID])


def test_lateral_channel_predicts_exactly_what_single_channel_runs_did(bench_gear):
    single = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": V} for L, V in GRID])
    pf = predict_channels(bench_gear, single, TRUTH)
    pc = predict_channels(bench_gear, _runs(bench_gear, [Channel("lateral", 0.08), Channel("torsion", 0.05)]), TRUTH)
    lat = np.array([r == "lateral" for r in pc.table.role])
    np.testing.assert_allclose(pc.frequency_hz[lat], pf.frequency_hz, rtol=1e-12)
    np.testing.assert_allclose(pc.amplitude[lat], pf.amplitude, rtol=1e-12)
    np.testing.assert_allclose(pc.zeta[lat], pf.zeta, rtol=1e-10)
    assert np.all(np.isnan(pc.bending_frequency_hz[~lat])) and np.all(pc.bending_available[lat])


def test_torsion_output_is_r_theta_dot(bench_gear):
    """A torsion spot reads r theta': without noise its amplitude is proportional to r, its shape is not."""
    a = predict_channels(bench_gear, _runs(bench_gear, [Channel("torsion", 0.05, 0.0)]), TRUTH, bending=False)
    b = predict_channels(bench_gear, _runs(bench_gear, [Channel("torsion", 0.10, 0.0)]), TRUTH, bending=False)
    np.testing.assert_allclose(b.amplitude, 2.0 * a.amplitude, rtol=1e-9)
    np.testing.assert_allclose(b.frequency_hz, a.frequency_hz, rtol=1e-9)
    # and it sees the torsional mode (BENCH.md 1.3: mode 1 at 9.7-10.4 Hz), far stronger than the lateral spot
    lat = predict_channels(bench_gear, _runs(bench_gear, [Channel("lateral", 0.08)]), TRUTH, bending=False)
    assert np.all(a.amplitude > 100 * lat.amplitude)
    assert np.all((a.frequency_hz > 9.5) & (a.frequency_hz < 10.6))


def test_the_linear_step_can_be_substituted(bench_gear):
    runs = _runs(bench_gear, [Channel("lateral", 0.08), Channel("torsion", 0.05)])
    base = predict_channels(bench_gear, runs, TRUTH)
    same = predict_channels(bench_gear, runs, TRUTH, linearisation=jacobian)
    np.testing.assert_array_equal(same.amplitude, base.amplitude)

    def softer(params):  # an 'equivalent-linear' A with 5 % less aligning stiffness in the theta row
        A = jacobian(params).reshape(-1, 6, 6).copy()
        A[:, 1, 0] *= 0.95
        return A

    other = predict_channels(bench_gear, runs, TRUTH, linearisation=softer)
    assert np.all(other.frequency_hz < base.frequency_hz)


def test_statistical_linear_step_is_the_studied_equivalent_linearisation_on_every_channel(bench_gear):
    """linearisation="statistical" gives, on the lateral channel, exactly the A_eq prediction whose Monte
    Carlo study (benchmarks/bench_linearisation_bias.py) removed the 5 m/s bias; torsion and bending move
    the same way (softening: lower f, lower A), and "jacobian" is the default."""
    runs = _runs(bench_gear, [Channel("lateral", 0.08), Channel("torsion", 0.05)])
    base = predict_channels(bench_gear, runs, TRUTH)
    jac = predict_channels(bench_gear, runs, TRUTH, linearisation="jacobian")
    np.testing.assert_array_equal(jac.amplitude, base.amplitude)
    stat = predict_channels(bench_gear, runs, TRUTH, linearisation="statistical")
    single = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": V} for L, V in GRID])
    study = predict_channels(bench_gear, single, TRUTH, linearisation="statistical")
    lat = np.array([r == "lateral" for r in stat.table.role])
    np.testing.assert_allclose(stat.frequency_hz[lat], study.frequency_hz, rtol=1e-12)
    np.testing.assert_allclose(stat.amplitude[lat], study.amplitude, rtol=1e-12)
    assert np.all(stat.frequency_hz < base.frequency_hz) and np.all(stat.amplitude < base.amplitude)
    assert np.all(stat.bending_frequency_hz[lat] < base.bending_frequency_hz[lat])
    # at 5 m/s the correction is the size BENCH.md 8.3 measured (f_d -0.013 Hz, A_d -1.5 to -1.8 %)
    slow = lat & (runs.speed[stat.table.run] == 5.0)
    assert -0.02 < float(np.diff([base.frequency_hz[slow][0], stat.frequency_hz[slow][0]])[0]) < -0.005
    with pytest.raises(ConditionError, match="linearisation"):
        predict_channels(bench_gear, runs, TRUTH, linearisation="equivalent")


def test_statistical_linear_step_keeps_the_limit_cycle_of_unstable_runs(bench_gear):
    """Stability is decided from the Jacobian: an unstable run is the same limit cycle either way."""
    runs = BenchRuns.from_records(bench_gear, [{"strut_outer_length": 0.17, "speed": V,
                                                "channels": [Channel("lateral", 0.08)]} for V in (5.0, 20.0)])
    theta = dict(TRUTH, c_theta=0.20)
    base = predict_channels(bench_gear, runs, theta, bending=False)
    stat = predict_channels(bench_gear, runs, theta, bending=False, linearisation="statistical")
    assert not base.stable[0] and not stat.stable[0]
    np.testing.assert_array_equal(stat.max_real, base.max_real)
    assert stat.frequency_hz[0] == base.frequency_hz[0] and stat.amplitude[0] == base.amplitude[0]
    if base.stable[1]:
        assert stat.frequency_hz[1] != base.frequency_hz[1]


def test_synth_run_one_path_two_outputs_independent_noise(bench_gear):
    y, meta = synth_run(bench_gear, 0.14, 10.0, channels=[("lateral", 0.08), ("torsion", 0.05)], fs=2000,
                        duration=5.0, seed=7)
    assert y.shape == (10000, 2) and [c["role"] for c in meta["channels"]] == ["lateral", "torsion"]
    lat, _ = synth_record(bench_gear, 0.14, 10.0, fs=2000, duration=5.0, seed=7)
    np.testing.assert_array_equal(y[:, 0], lat)          # same path and the lateral noise drawn first
    clean, _ = synth_run(bench_gear, 0.14, 10.0, channels=[("lateral", 0.08), ("torsion", 0.05)], fs=2000,
                         duration=5.0, seed=7, noise_asd=0.0)
    tors, _ = synth_record(bench_gear, 0.14, 10.0, fs=2000, duration=5.0, seed=7, channel="torsion", noise_asd=0.0)
    np.testing.assert_allclose(clean[:, 1], tors, rtol=0, atol=1e-15)
    n = y - clean
    sigma = meta["noise_rms"]
    assert np.std(n, axis=0) == pytest.approx([sigma, sigma], rel=0.03)
    assert abs(np.corrcoef(n.T)[0, 1]) < 0.05            # independent measurement noise per channel


def _rec(role, pos, n=80000, fs=2000.0, seed=0):
    return ChannelRecord(role, pos, np.random.default_rng(seed).standard_normal(n), fs)


@pytest.mark.parametrize("records, field, words", [
    ([_rec("lateral", 0.08), _rec("torsion", 0.05, fs=2500.0)], "channels[1].fs", "sampling rate"),
    ([_rec("lateral", 0.08), _rec("torsion", 0.05, n=70000)], "channels[1].samples", "same length"),
    ([_rec("lateral", 0.08), _rec("torsion", 0.0)], "channels[1].position", "steering axis"),
    ([_rec("lateral", 0.40)], "channels[0].position", "outside the strut"),
    ([_rec("lateral", -0.01)], "channels[0].position", "outside the strut"),
    ([_rec("torsion", None)], "channels[0].position", "needs its position"),
    ([_rec("vertical", 0.1)], "channels[0].role", "expected one of"),
])
def test_bad_channels_are_refused_naming_the_field(records, field, words):
    with pytest.raises(ChannelError) as exc:
        check_channels(records, strut_below_clamp=0.17 + 0.08)
    assert exc.value.field == field and words in str(exc.value)
    with pytest.raises(ChannelError):
        measure_channels(records, strut_below_clamp=0.17 + 0.08)


@pytest.mark.parametrize("channel, words", [
    (Channel("torsion", 0.0), "steering axis"),
    (Channel("lateral", 0.5), "outside the strut"),
    (Channel("lateral", float("nan")), "needs its position"),
    (Channel("other", 0.1), "not predicted"),
])
def test_forward_model_refuses_bad_channels(bench_gear, channel, words):
    with pytest.raises(ConditionError, match=words):
        predict_channels(bench_gear, _runs(bench_gear, [channel]), TRUTH)


def test_measure_channels_features_per_role(bench_gear):
    y, _ = synth_run(bench_gear, 0.17, 10.0, fs=2000, duration=40.0, seed=3)
    recs = [ChannelRecord("lateral", 0.08, y[:, 0], 2000.0), ChannelRecord("torsion", 0.05, y[:, 1], 2000.0),
            ChannelRecord("other", None, y[:, 1], 2000.0)]
    out = measure_channels(recs, strut_below_clamp=0.25)
    assert out[0].bending.available and out[0].main.amplitude > 0
    assert out[1].bending is None and out[1].main.amplitude > 100 * out[0].main.amplitude
    assert out[2].main is None and out[2].bending is None

"""Bench artefacts of the synthetic generator (calibration.artefacts, BENCH.md section 11).

What a user of the generator relies on: no artefacts means exactly the ideal record; the clean twin differs
from the artefact record by exactly the documented additions; lines sit where the physics puts them with the
model's forced amplitude (the transfer function computed here, independently of the code); drop-outs, the
tacho and the scanned (non-simultaneous) channels behave as stated. Records are 30-40 s long.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.signal

from calibration.artefacts import Artefacts
from calibration.errors import ConditionError
from calibration.features import welch_psd
from calibration.model import jacobian
from calibration.synth import condition_parameters, synth_record, synth_run

FS = 2000
L1, V = 0.17, 10.0
R_FW = 0.4
B_BOTH = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0])


def _additions(meta: dict, n: int, fs: float, column: int) -> np.ndarray:
    """The documented additions of one channel (lines, offset, drift), rebuilt from the metadata alone."""
    art = meta["artefacts"]
    t = np.arange(n) / fs
    out = art["offset"] + art["drift"] * t
    for line in art["lines"]:
        out = out + line["amplitude"][column] * np.cos(2 * np.pi * line["frequency"] * t + line["phase"][column])
    return out


def _dropout_mask(meta: dict, n: int, column: int) -> np.ndarray:
    mask = np.zeros(n, dtype=bool)
    for d in meta["artefacts"]["dropouts"]:
        if d["channel"] == column:
            mask[d["start"]:d["start"] + d["length"]] = True
    return mask


def _edges(tacho: np.ndarray, level: float = 2.5) -> np.ndarray:
    """Sample indices of the tacho's rising edges."""
    high = tacho > level
    return np.flatnonzero(high[1:] & ~high[:-1]) + 1


def test_all_off_is_bit_identical_to_no_artefacts(bench_gear):
    kw = dict(fs=FS, duration=3.0, seed=11)
    ref, ref_meta = synth_record(bench_gear, L1, V, **kw)
    for art in (None, Artefacts(), Artefacts(rim_radius=R_FW, mains_frequency=60.0, seed=5)):
        y, meta = synth_record(bench_gear, L1, V, artefacts=art, **kw)
        assert y.tobytes() == ref.tobytes() and meta == ref_meta
    ref, ref_meta = synth_run(bench_gear, L1, V, **kw)
    for art in (None, Artefacts()):
        y, meta = synth_run(bench_gear, L1, V, artefacts=art, simultaneous=True, **kw)
        assert y.tobytes() == ref.tobytes() and meta == ref_meta
    assert "artefacts" not in ref_meta and "tacho" not in ref_meta


ALL = Artefacts(rim_radius=R_FW, rim_runout=(1e-4, 5e-5, 2e-4), wheel_runout=(3e-5, 1e-5), mains=(3e-5, 1e-5, 5e-6),
                offset=1e-4, drift=1e-6, dropout_rate=1.0, tacho=True, tacho_speed_bias=0.01)


@pytest.mark.parametrize("simultaneous", [True, False])
def test_clean_twin_differs_by_exactly_the_documented_additions(bench_gear, simultaneous):
    kw = dict(channels=[("lateral", 0.08), ("torsion", 0.05)], fs=FS, duration=30.0, seed=4,
              simultaneous=simultaneous)
    clean, clean_meta = synth_run(bench_gear, L1, V, **kw)
    y, meta = synth_run(bench_gear, L1, V, artefacts=ALL, **kw)
    n = y.shape[0]
    sources = {line["source"] for line in meta["artefacts"]["lines"]}
    assert sources == {"rim k=1", "rim k=2", "rim k=3", "wheel k=1", "wheel k=2", "mains k=1", "mains k=2",
                       "mains k=3"}
    assert {line["wheel"] for line in meta["artefacts"]["lines"] if line["source"].startswith("wheel")} == {
        "left", "right"}
    for j in range(2):
        keep = ~_dropout_mask(meta, n, j)
        assert keep.sum() < n                                              # there are drop-outs to leave out
        diff = y[keep, j] - clean[keep, j]
        expected = _additions(meta, n, FS, j)[keep]
        np.testing.assert_allclose(diff, expected, rtol=0, atol=1e-12 * np.abs(y[:, j]).max() + 1e-15)
    assert (meta["tacho"].ndim == 1) is simultaneous


def test_clean_twin_of_a_record(bench_gear):
    art = Artefacts(rim_radius=0.3, rim_runout=(2e-4,), mains=(1e-5,), mains_frequency=60.0, offset=-2e-4,
                    drift=3e-6, dropout_rate=0.5, seed=99)
    clean, _ = synth_record(bench_gear, 0.14, 5.0, fs=1000, duration=30.0, seed=2, channel="torsion")
    y, meta = synth_record(bench_gear, 0.14, 5.0, fs=1000, duration=30.0, seed=2, channel="torsion", artefacts=art)
    keep = ~_dropout_mask(meta, y.size, 0)
    np.testing.assert_allclose(y[keep] - clean[keep], _additions(meta, y.size, 1000, 0)[keep], rtol=0, atol=1e-15)
    assert meta["artefacts"]["seed"] == 99


def test_rim_order_line_sits_at_its_frequency_with_the_forced_amplitude(bench_gear):
    """Order 3 of a 0.4 m rim at 10 m/s: 11.94 Hz, near the shimmy mode; amplitude |C (iwI - A)^-1 B W|."""
    k, e_k, r = 3, 3e-4, 0.05
    art = Artefacts(rim_radius=R_FW, rim_runout=(0.0, 0.0, e_k), seed=7)
    kw = dict(channels=[("torsion", r)], fs=FS, duration=40.0, seed=1)
    clean, _ = synth_run(bench_gear, L1, V, **kw)
    y, meta = synth_run(bench_gear, L1, V, artefacts=art, **kw)
    f_k = k * V / (2 * np.pi * R_FW)
    A = jacobian(condition_parameters(bench_gear, L1, V))
    c = np.array([0.0, r, 0.0, 0.0, 0.0, 0.0])
    amplitude = abs(c @ np.linalg.solve(2j * np.pi * f_k * np.eye(6) - A, B_BOTH)) * V * (k / R_FW) * e_k
    (line,) = meta["artefacts"]["lines"]
    assert line["source"] == "rim k=3" and line["frequency"] == pytest.approx(f_k, rel=1e-12)
    assert line["amplitude"][0] == pytest.approx(amplitude, rel=1e-9)

    f, p = welch_psd(y[:, 0], FS)
    _, p0 = welch_psd(clean[:, 0], FS)
    df = f[1] - f[0]
    band = (f >= 2.0) & (f <= 50.0)
    assert abs(f[band][np.argmax(p[band])] - f_k) <= df           # the record's dominant peak is the line
    near = np.abs(f - f_k) < 4.5 * df
    # The line's power in the record's PSD over its kernel, the clean twin's background taken out
    # (the line x path cross term leaves a few per cent).
    assert np.sqrt(2 * np.sum((p - p0)[near]) * df) == pytest.approx(amplitude, rel=0.10)
    _, p_line = welch_psd(y[:, 0] - clean[:, 0], FS)
    assert np.sqrt(2 * np.sum(p_line[near]) * df) == pytest.approx(amplitude, rel=1e-3)


def test_wheel_orders_at_the_tyre_radius_on_one_tyre_each(bench_gear):
    art = Artefacts(wheel_runout=(1e-4,), seed=3)
    _, meta = synth_run(bench_gear, L1, V, channels=[("torsion", 0.05)], fs=FS, duration=1.0, artefacts=art)
    R = condition_parameters(bench_gear, L1, V)["R"]
    A = jacobian(condition_parameters(bench_gear, L1, V))
    c = np.array([0.0, 0.05, 0.0, 0.0, 0.0, 0.0])
    lines = {line["wheel"]: line for line in meta["artefacts"]["lines"]}
    omega = V / R
    for wheel, b in (("left", np.eye(6)[4]), ("right", np.eye(6)[5])):
        assert lines[wheel]["source"] == "wheel k=1"
        assert lines[wheel]["frequency"] == pytest.approx(omega / (2 * np.pi), rel=1e-12)
        expected = abs(c @ np.linalg.solve(1j * omega * np.eye(6) - A, b)) * V / R * 1e-4
        assert lines[wheel]["amplitude"][0] == pytest.approx(expected, rel=1e-9)
    assert lines["left"]["runout_phase"] != lines["right"]["runout_phase"]


@pytest.mark.parametrize("mains_hz", [50.0, 60.0])
def test_mains_lines_land_where_stated(bench_gear, mains_hz):
    amps = (2e-4, 1e-4)                  # well above the lateral response near 100-120 Hz (~8e-6 m/s here)
    art = Artefacts(mains_frequency=mains_hz, mains=amps)
    clean, _ = synth_record(bench_gear, L1, V, fs=1000, duration=30.0, seed=5)
    y, meta = synth_record(bench_gear, L1, V, fs=1000, duration=30.0, seed=5, artefacts=art)
    f, p = scipy.signal.welch(y, 1000, window="hann", nperseg=10_000)
    _, p0 = scipy.signal.welch(clean, 1000, window="hann", nperseg=10_000)
    df = f[1] - f[0]
    for h, a in enumerate(amps, start=1):
        f_h = h * mains_hz
        window = np.abs(f - f_h) < 5.0
        assert f[window][np.argmax(p[window])] == pytest.approx(f_h, abs=1e-9)
        near = np.abs(f - f_h) < 4.5 * df
        assert np.sqrt(2 * np.sum((p - p0)[near]) * df) == pytest.approx(a, rel=0.10)
    assert [line["source"] for line in meta["artefacts"]["lines"]] == ["mains k=1", "mains k=2"]
    assert [line["frequency"] for line in meta["artefacts"]["lines"]] == [mains_hz, 2 * mains_hz]


def test_dropouts_at_the_stated_rate_bursts_and_holds(bench_gear):
    rate, T, fs = 2.0, 40.0, 1000
    art = Artefacts(dropout_rate=rate, dropout_duration=(2e-3, 1e-2), dropout_level=30.0, seed=21)
    clean, _ = synth_record(bench_gear, L1, V, fs=fs, duration=T, seed=8)
    y, meta = synth_record(bench_gear, L1, V, fs=fs, duration=T, seed=8, artefacts=art)
    drops = meta["artefacts"]["dropouts"]
    mean = rate * T
    assert abs(len(drops) - mean) < 4 * np.sqrt(mean)
    assert all(2 <= d["length"] <= 10 for d in drops)
    holds = [d for d in drops if d["kind"] == "hold"]
    bursts = [d for d in drops if d["kind"] == "burst"]
    assert abs(len(holds) - len(drops) / 2) < 4 * np.sqrt(len(drops) / 4)
    mask = _dropout_mask(meta, y.size, 0)
    np.testing.assert_array_equal(y[~mask], clean[~mask])
    covered = np.zeros(y.size, dtype=int)
    for d in drops:
        covered[d["start"]:d["start"] + d["length"]] += 1
    alone = [d for d in holds if covered[d["start"] - 1:d["start"] + d["length"]].max() == 1]
    assert alone
    for d in alone:                                                 # the hold really holds the last value
        seg = y[d["start"]:d["start"] + d["length"]]
        assert np.all(seg == y[d["start"] - 1]) and not np.all(seg == clean[d["start"]:d["start"] + d["length"]])
    burst = np.concatenate([y[d["start"]:d["start"] + d["length"]] for d in bursts])
    assert np.sqrt(np.mean(burst ** 2)) == pytest.approx(30.0 * meta["noise_rms"], rel=0.25)


def test_tacho_one_pulse_per_revolution_at_the_true_speed(bench_gear):
    bias = 0.02
    art = Artefacts(rim_radius=R_FW, tacho=True, tacho_speed_bias=bias, seed=2)
    y, meta = synth_run(bench_gear, L1, V, channels=[("lateral", 0.08)], fs=FS, duration=30.0, seed=3,
                        artefacts=art)
    tacho = meta["tacho"]
    assert tacho.shape == (y.shape[0],) and meta["speed"] == V
    f_rev = V * (1 + bias) / (2 * np.pi * R_FW)
    edges = _edges(tacho)
    intervals = np.diff(edges) / FS
    assert np.all(np.abs(intervals - 1 / f_rev) <= 1.01 / FS)            # every revolution, and only those
    assert abs(len(edges) - 30.0 * f_rev) <= 1
    assert meta["artefacts"]["tacho"]["revolution_frequency"] == pytest.approx(f_rev, rel=1e-12)
    assert np.median(tacho[tacho < 2.5]) == pytest.approx(0.0, abs=0.01)
    assert np.median(tacho[tacho > 2.5]) == pytest.approx(5.0, abs=0.01)
    # A stated speed 2 % off the tacho's is what a tacho check must see.
    tacho_speed = 2 * np.pi * R_FW / intervals.mean()
    assert tacho_speed / V - 1 == pytest.approx(bias, abs=1e-3)


def test_tacho_speed_wander_and_phase_continuity_across_scan_points(bench_gear):
    wander = 0.005
    art = Artefacts(rim_radius=R_FW, rim_runout=(1e-4,), tacho=True, speed_wander=wander, seed=4)
    kw = dict(channels=[("lateral", 0.08), ("torsion", 0.05)], fs=FS, duration=30.0, seed=3, simultaneous=False)
    clean, _ = synth_run(bench_gear, L1, V, **kw)
    y, meta = synth_run(bench_gear, L1, V, artefacts=art, **kw)
    tacho = meta["tacho"]
    assert tacho.shape == y.shape
    speeds = []
    for j in range(2):
        edges = _edges(tacho[:, j])
        speeds.append(2 * np.pi * R_FW * FS / np.diff(edges))
        # The rim order's phase follows the wandering flywheel: at every mark (psi = 2 pi n, to one sample)
        # the line has the same value, although its nominal phase drifts by ~0.3 rad over the record.
        line = (y - clean)[edges, j]
        amplitude = meta["artefacts"]["lines"][0]["amplitude"][j]
        assert np.ptp(line) < 0.05 * amplitude
    rel = np.concatenate(speeds) / V - 1
    assert np.sqrt(np.mean(rel ** 2)) == pytest.approx(wander, rel=0.1)
    assert abs(rel.mean()) < 0.3 * wander

    # Without wander the flywheel angle continues from one scan point's record to the next.
    art = Artefacts(rim_radius=R_FW, tacho=True, seed=4)
    _, meta = synth_run(bench_gear, L1, V, channels=[("lateral", 0.08), ("torsion", 0.05)], fs=FS, duration=30.0,
                        seed=3, artefacts=art, simultaneous=False)
    first, second = (_edges(meta["tacho"][:, j]) for j in range(2))
    n = meta["n_samples"]
    gap = (n - first[-1] + second[0]) / FS
    assert gap == pytest.approx(2 * np.pi * R_FW / V, abs=1.01 / FS)
    assert meta["channel_start"] == [0.0, 30.0]


def test_scanned_channels_have_independent_noise_paths(bench_gear):
    kw = dict(channels=[("torsion", 0.05), ("torsion", 0.05)], fs=1000, duration=30.0, seed=6, noise_asd=0.0)
    together, meta_t = synth_run(bench_gear, L1, V, **kw)
    apart, meta = synth_run(bench_gear, L1, V, simultaneous=False, **kw)
    assert np.corrcoef(together.T)[0, 1] > 0.999999                # one path seen twice
    assert abs(np.corrcoef(apart.T)[0, 1]) < 0.4                   # two paths (sampling scatter ~0.1)
    assert np.std(apart[:, 0]) == pytest.approx(np.std(apart[:, 1]), rel=0.25)  # the same process
    assert meta["simultaneous"] is False and "simultaneous" not in meta_t
    # A scan point's record does not depend on the points after it.
    one, _ = synth_run(bench_gear, L1, V, simultaneous=False, **(kw | {"channels": kw["channels"][:1]}))
    assert one[:, 0].tobytes() == apart[:, 0].tobytes()


def test_one_effect_does_not_change_another_s_realisation(bench_gear):
    base = Artefacts(rim_radius=R_FW, rim_runout=(1e-4,), dropout_rate=5.0, seed=1)
    more = Artefacts(rim_radius=R_FW, rim_runout=(1e-4,), dropout_rate=5.0, mains=(1e-5,), wheel_runout=(1e-5,),
                     tacho=True, offset=1e-4, seed=1)
    _, a = synth_record(bench_gear, L1, V, fs=1000, duration=2.0, artefacts=base)
    _, b = synth_record(bench_gear, L1, V, fs=1000, duration=2.0, artefacts=more)
    assert a["artefacts"]["dropouts"] == b["artefacts"]["dropouts"]
    assert a["artefacts"]["lines"][0] == b["artefacts"]["lines"][0]


def test_bad_artefacts_are_refused():
    with pytest.raises(ConditionError, match="rim_radius"):
        Artefacts(rim_runout=(1e-4,))
    with pytest.raises(ConditionError, match="rim_radius"):
        Artefacts(tacho=True)
    with pytest.raises(ConditionError, match="mains"):
        Artefacts(mains=(-1e-5,))
    with pytest.raises(ConditionError, match="dropout_duration"):
        Artefacts(dropout_duration=(1e-2, 1e-3))
    with pytest.raises(ConditionError, match="artefacts"):
        synth_record("bench-uav", L1, V, duration=1.0, artefacts={"offset": 1e-4})

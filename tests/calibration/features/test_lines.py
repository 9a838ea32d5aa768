"""Lines, drift and drop-outs out of a bench record before its features are read
(calibration/features/lines.py).

Records come from the project's generator with bench artefacts (calibration/artefacts.py) and their clean
twins (the same noise path without them): the features read after cleaning must agree with the twin's
within 2 u, and the lines taken out must be the ones the generator put in.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.artefacts import Artefacts
from calibration.features import (
    BenchLines,
    ChannelError,
    ChannelRecord,
    LineError,
    clean_record,
    measure_channels,
    measure_features,
    read_tacho,
)
from calibration.gear import load_gear
from calibration.synth import synth_run

GEAR = load_gear("bench-uav")
R = float(GEAR.params["R"])
DURATION = 60.0


def _z(clean, dirty, key: str, std: str) -> float:
    return (getattr(dirty, key) - getattr(clean, key)) / getattr(clean, std)


def _within(clean, dirty, limit: float = 2.0) -> list[str]:
    """The main features of ``dirty`` more than ``limit`` u from ``clean``'s (u the clean twin's)."""
    out = []
    for key, std in (("frequency_hz", "frequency_std"), ("amplitude", "amplitude_std"), ("zeta", "zeta_std")):
        z = _z(clean, dirty, key, std)
        if not (math.isfinite(z) and abs(z) <= limit):
            out.append(f"{key} z={z:.2f}")
    return out


@pytest.fixture(scope="module")
def twins():
    """A lateral + torsion run at 0.14 m, 10 m/s, with and without artefacts: rim orders of a 0.5247 m rim
    (order 3 at 9.10 Hz, 1.1 Hz below the shimmy mode), wheel orders, 50 Hz mains and two harmonics at
    the band edge, offset and drift, drop-outs at 1 per second, a wandering speed and a tacho."""
    art = Artefacts(rim_radius=0.5247, rim_runout=(1e-4, 5e-5, 2e-4, 3e-5), wheel_runout=(5e-5, 2e-5),
                    mains_frequency=50.0, mains=(2e-4, 5e-5, 2e-5), offset=1e-4, drift=1e-6, dropout_rate=1.0,
                    speed_wander=0.002, tacho=True, seed=4242)
    y0, m0 = synth_run(GEAR, 0.14, 10.0, duration=DURATION, seed=31337)
    y1, m1 = synth_run(GEAR, 0.14, 10.0, duration=DURATION, seed=31337, artefacts=art)
    return y0, m0, y1, m1


def _records(y, meta, tacho=None):
    return [ChannelRecord(c["role"], c["position"], y[:, j], meta["fs"], reference=tacho)
            for j, c in enumerate(meta["channels"])]


def test_an_ideal_record_is_left_exactly_as_it_is(twins):
    y0, m0, _, _ = twins
    for j in range(y0.shape[1]):
        x, cond = clean_record(y0[:, j], m0["fs"], BenchLines(10.0, R, 0.5247, 50.0))
        assert np.array_equal(x, y0[:, j])
        assert cond.lines == () and cond.dropouts == 0 and cond.drift == 0.0 and cond.flags == ()


def test_artefact_features_agree_with_the_clean_twin(twins):
    y0, m0, y1, m1 = twins
    bench = BenchLines(10.0, R, 0.5247, 50.0)
    clean = measure_channels(_records(y0, m0), bench=bench)
    dirty = measure_channels(_records(y1, m1, m1["tacho"]), bench=bench)
    raw = [measure_features(y1[:, j], m1["fs"]) for j in range(2)]
    # without the cleaning the lateral channel reads the rim order at 9.10 Hz, and the torsion channel's
    # features are off too
    assert raw[0].frequency_hz == pytest.approx(9.10, abs=0.1) and not raw[0].resolved
    assert _within(clean[1].main, raw[1])
    for c0, c1 in zip(clean, dirty, strict=True):
        assert not _within(c0.main, c1.main), (c1.role, _within(c0.main, c1.main))
        assert c1.main.resolved and "edge" not in c1.main.flags
        for line in c1.conditioning.lines:  # no feature sits on a removed line
            assert abs(line.frequency_hz - c1.main.frequency_hz) > 0.1 or line.amplitude < c1.main.amplitude / 10
    b0, b1 = clean[0].bending, dirty[0].bending
    assert abs(b1.frequency_hz - b0.frequency_hz) <= 2 * b0.frequency_std
    assert abs(b1.amplitude - b0.amplitude) <= 2 * b0.amplitude_std


def test_the_mains_line_at_the_band_edge_is_never_the_dominant_frequency(twins):
    """The lateral channel's dominant frequency was the 50 Hz mains line at the band edge in every run of a
    bench scan with artefacts; now the peak search passes over the edge, and the line is taken out."""
    y0, m0, _, _ = twins
    fs = m0["fs"]
    t = np.arange(y0.shape[0]) / fs
    x = y0[:, 0] + 5e-4 * np.cos(2 * np.pi * 50.003 * t)
    clean = measure_features(y0[:, 0], fs)
    raw = measure_features(x, fs)
    assert raw.psd[np.argmax(raw.psd[19:500]) + 19] == raw.psd[499]  # the spectrum's maximum is the edge bin
    assert "edge" not in raw.flags and not _within(clean, raw)
    cleaned, cond = clean_record(x, fs, BenchLines(10.0, R, None, 50.0))
    assert [ln.source for ln in cond.lines] == ["mains k=1"]
    assert cond.lines[0].amplitude == pytest.approx(5e-4, rel=1e-3)
    assert not _within(clean, measure_features(cleaned, fs), 0.1)


def test_the_lines_taken_out_are_the_generators(twins):
    _, _, y1, m1 = twins
    x, cond = clean_record(y1[:, 1], m1["fs"], BenchLines(10.0, R, 0.5247, 50.0), reference=m1["tacho"])
    truth = {d["source"]: d for d in m1["artefacts"]["lines"]}
    got = {ln.source: ln for ln in cond.lines}
    assert {"rim k=3", "mains k=1", "mains k=2"} <= set(got), sorted(got)
    assert set(got) <= set(truth), sorted(got)  # no line the generator did not put in
    for source, line in got.items():
        assert line.frequency_hz == pytest.approx(truth[source]["frequency"], abs=0.01)
        if not source.startswith("wheel"):  # (the two wheels' lines coincide: their sum is fitted)
            assert line.amplitude == pytest.approx(truth[source]["amplitude"][1], rel=0.05), source
    n_true = len(m1["artefacts"]["dropouts"]) // 2  # two channels
    assert 0.7 * n_true <= cond.dropouts <= 1.1 * n_true
    assert "dropouts" in cond.flags
    # the decoder's drift is significant against the lateral channel's slow content (not the torsion's)
    assert cond.drift == 0.0
    assert clean_record(y1[:, 0], m1["fs"], BenchLines(10.0, R, 0.5247, 50.0))[1].drift == pytest.approx(1e-6, rel=0.05)
    assert cond.tacho.speed == pytest.approx(10.0, rel=1e-3) and 0.001 < cond.tacho.wander < 0.004


def test_mains_at_60_hz_and_an_unexplained_line_are_taken_out(twins):
    y0, m0, _, _ = twins
    fs = m0["fs"]
    t = np.arange(y0.shape[0]) / fs
    x = y0[:, 0] + 1e-4 * np.cos(2 * np.pi * 60.01 * t) + 3e-5 * np.cos(2 * np.pi * 120.02 * t + 1) \
        + 2e-5 * np.cos(2 * np.pi * 37.7 * t + 2)
    cleaned, cond = clean_record(x, fs, BenchLines(10.0, R, None, 60.0))
    got = {ln.source: ln.frequency_hz for ln in cond.lines}
    assert got.get("mains k=1") == pytest.approx(60.01, abs=0.005)
    assert got.get("mains k=2") == pytest.approx(120.02, abs=0.005)
    assert got.get("detected") == pytest.approx(37.7, abs=0.005)
    assert not _within(measure_features(y0[:, 0], fs), measure_features(cleaned, fs), 0.5)


def test_a_dominant_tone_is_the_structures_own_and_is_kept():
    """A limit cycle is a line too: a tone carrying more power than the band's random response stays."""
    fs, n = 1000.0, 60000
    rng = np.random.default_rng(5)
    t = np.arange(n) / fs
    x = 1e-3 * np.sin(2 * np.pi * 10.3 * t) + 2e-4 * np.sin(2 * np.pi * 30.9 * t) + 1e-5 * rng.standard_normal(n)
    cleaned, cond = clean_record(x, fs, BenchLines(10.0, R, None, 50.0))
    assert cond.kept_tones and cond.kept_tones[0] == pytest.approx(10.3, abs=0.01)
    assert all(abs(ln.frequency_hz - 10.3) > 0.05 and abs(ln.frequency_hz - 30.9) > 0.05 for ln in cond.lines)
    assert measure_features(cleaned, fs).frequency_hz == pytest.approx(10.3, abs=0.01)


def test_a_tacho_far_from_the_stated_speed_is_flagged(twins):
    _, m1, y1, _ = twins
    art = Artefacts(rim_radius=0.4, tacho=True, tacho_speed_bias=0.02, seed=1)
    y, meta = synth_run(GEAR, 0.14, 10.0, duration=30.0, seed=2, artefacts=art, channels=[("lateral", 0.08)])
    _, cond = clean_record(y[:, 0], meta["fs"], BenchLines(10.0, R, 0.4, 50.0), reference=meta["tacho"])
    assert cond.tacho.speed == pytest.approx(10.2, rel=1e-3)
    assert "speed_mismatch" in cond.flags
    _, cond = clean_record(y[:, 0], meta["fs"], BenchLines(10.2, R, 0.4, 50.0), reference=meta["tacho"])
    assert "speed_mismatch" not in cond.flags


def test_a_tacho_without_pulses_is_refused_naming_the_channel(twins):
    y0, m0, _, _ = twins
    with pytest.raises(LineError, match="no pulses"):
        read_tacho(np.full(y0.shape[0], 0.3), m0["fs"])
    flat = 0.01 * np.random.default_rng(0).standard_normal(y0.shape[0])  # noise only: no once-per-rev pulses
    recs = _records(y0, m0, flat)
    with pytest.raises(ChannelError) as exc:
        measure_channels(recs, bench=BenchLines(10.0, R, 0.4, 50.0))
    assert exc.value.field == "channels[0].reference"


def test_the_bundled_ideal_scan_runs_have_nothing_taken_out():
    """The 24 channels of the bundled synthetic scan runs carry no line, drop-out or drift: nothing may be
    found in them (a 6th mains harmonic was once reported in one torsion channel)."""
    import json
    from pathlib import Path

    import pyuff

    folder = Path(__file__).resolve().parents[3] / "data" / "bench" / "scan"
    manifest = json.loads((folder / "manifest.json").read_text())
    found = []
    for run in manifest["runs"]:
        sets = [d for d in pyuff.UFF(str(folder / run["file"])).read_sets() if d["type"] == 58]
        for d in sets:
            x = np.asarray(d["data"], dtype=float)
            _, cond = clean_record(x, run["fs"], BenchLines(run["speed"], R, 0.4, 50.0))
            if cond.lines or cond.dropouts or cond.drift:
                found.append((run["id"], d["rsp_node"], cond.to_dict()))
    assert not found, found


def test_drop_outs_on_a_record_with_an_offset_are_filled_at_its_level(twins):
    """The AR fill works about the record's own level: with a 0.01 m/s decoder offset the features of a
    record with drop-outs still agree with the clean twin's."""
    y0, m0, _, _ = twins
    fs, x = m0["fs"], y0[:, 0] + 0.01
    rng = np.random.default_rng(8)
    dirty = x.copy()
    for s in rng.integers(100, x.size - 100, 60):
        dirty[s:s + 12] = dirty[s - 1]  # holds of 6 ms
    cleaned, cond = clean_record(dirty, fs, BenchLines(10.0, R, None, 50.0))
    assert cond.dropouts >= 55
    assert not _within(measure_features(x, fs), measure_features(cleaned, fs), 1.0)


def test_a_lightly_damped_mode_is_not_a_line():
    """The peak of a random mode with zeta = 0.005 is narrow, but it neither keeps its phase over the
    record nor is as narrow as the window: nothing is taken out of it."""
    import scipy.signal

    fs, n = 1000.0, 60_000
    for seed in range(4):
        rng = np.random.default_rng(seed)
        w = 2 * np.pi * 10.0
        b, a = scipy.signal.bilinear([1e-4 * w, 0.0], [1.0, 2 * 0.005 * w, w * w], fs)
        x = scipy.signal.lfilter(b, a, rng.standard_normal(n)) + 1e-6 * rng.standard_normal(n)
        _, cond = clean_record(x, fs, BenchLines(10.0, R, None, 50.0))
        assert not cond.lines, (seed, cond.lines)


def test_a_tacho_of_either_polarity_with_a_missing_pulse_reads_the_speed():
    fs, n, rev = 2000.0, 60_000, 10.0 / (2 * np.pi * 0.4)
    t = np.arange(n) / fs
    pulses = (np.mod(t * rev, 1.0) < 1e-3 * rev).astype(float) * 5.0
    k = int(np.flatnonzero(np.diff(pulses) > 0)[40]) + 1
    pulses[k:k + 4] = 0.0  # one pulse lost
    for signal in (pulses, 5.0 - pulses):
        tacho = read_tacho(signal + 0.01 * np.random.default_rng(1).standard_normal(n), fs, 0.4)
        assert tacho.speed == pytest.approx(10.0, rel=1e-4) and tacho.wander < 0.01


def test_a_quantised_record_has_no_false_drop_outs(twins):
    """16-bit data repeat neighbouring values by chance; a hold is only what is longer than chance allows."""
    y0, m0, _, _ = twins
    step = 2.0 / 65536 * 0.5  # a +-0.5 m/s range on 16 bits
    x = np.round(y0[:, 0] / step) * step
    _, cond = clean_record(x, m0["fs"], BenchLines(10.0, R, None, 50.0))
    assert cond.dropouts == 0

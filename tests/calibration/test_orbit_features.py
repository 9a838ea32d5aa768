"""Limit-cycle features from the periodic orbit (collocation) against the time simulation they replace.

At an unstable condition the bench features are those of the noise-free limit cycle (BENCH.md 4): the
reference is :func:`calibration.bench.limit_cycle_psds` (ETD2, 30 s discarded, 40 s kept); the orbit path
samples the branch's orbit over the same 40 s and runs the same resampling, Welch estimate and feature code.
Tolerance: 0.05 of the features' uncertainty floors (BENCH.md 5.3: 0.01 Hz, 1 % of A_d) and 1e-3 relative.
"""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from calibration.bench import (
    BenchRuns,
    Channel,
    calibrated_overrides,
    nominal_coefficients,
    orbit_feature_matrix,
    predict_channels,
    validate_channels,
)
from calibration.cycles import orbit_at
from calibration.features.main_peak import FLOOR_AMPLITUDE_REL, FLOOR_FREQUENCY
from calibration.predict import Condition, _feature_prediction, _names_and_centre, _orbit_features, predict
from tests.calibration.prediction_cases import calibration as _calibration


def _two_channels(gear, L1: float, speed: float, load: float) -> BenchRuns:
    runs = BenchRuns.from_records(gear, [{"strut_outer_length": L1, "speed": speed, "load": load}])
    ch = (Channel("lateral", float(runs.z_m[0])), Channel("torsion", 0.05))
    return BenchRuns(runs.strut_outer_length, runs.speed, runs.load, runs.p_L, runs.p_R, runs.z_m, runs.noise_psd,
                     runs.ids, (ch,))


def _orbit(gear, two: BenchRuns, theta):
    kw = {"load": float(two.load[0]), "p_L": float(two.p_L[0]), "p_R": float(two.p_R[0]),
          **{k: float(v) for k, v in calibrated_overrides(theta).items()}}
    v = float(two.speed[0])
    return orbit_at(gear, v, (0.25 * v, 4.0 * v), strut_outer_length=float(two.strut_outer_length[0]), fast=True,
                    **kw)


@pytest.mark.parametrize(("L1", "speed"), [(0.131, 12.0), (0.12, 15.0)])
def test_orbit_features_match_the_simulated_limit_cycle(bench_gear, L1, speed):
    theta = nominal_coefficients(bench_gear)
    two = _two_channels(bench_gear, L1, speed, 250.0)
    sim = predict_channels(bench_gear, two, theta)
    assert not sim.stable.any()
    orbit = _orbit(bench_gear, two, theta)
    assert orbit is not None and orbit.point.stable
    table = validate_channels(bench_gear, two)
    got = orbit_feature_matrix(orbit, table.output_matrix(), table.noise_psd)
    ref = sim.feature_matrix()
    for c in range(2):
        fd, ad = got[c, 0], got[c, 1]
        assert abs(fd - ref[c, 0]) <= min(0.05 * FLOOR_FREQUENCY, 1e-3 * ref[c, 0])
        assert abs(ad - ref[c, 1]) <= min(0.05 * FLOOR_AMPLITUDE_REL, 1e-3) * ref[c, 1]
        assert math.isnan(got[c, 2]) and math.isnan(ref[c, 2])       # a tone: unresolved on both paths


def test_orbit_features_do_not_depend_on_the_phase(bench_gear):
    theta = nominal_coefficients(bench_gear)
    two = _two_channels(bench_gear, 0.15, 10.0, 250.0)
    orbit = _orbit(bench_gear, two, theta)
    table = validate_channels(bench_gear, two)
    a = orbit_feature_matrix(orbit, table.output_matrix(), table.noise_psd)
    b = orbit_feature_matrix(orbit, table.output_matrix(), table.noise_psd, phase=0.37)
    np.testing.assert_allclose(b[:, :2], a[:, :2], rtol=1e-8)


def test_unstable_prediction_gives_the_branch_amplitude_and_orbit_features(bench_gear):
    cal = _calibration()
    out = predict(bench_gear, cal, Condition(0.131, 12.0, 250.0), n_samples=50)
    assert out["stable"] is False
    lc = out["limit_cycle"]
    assert lc["stable"] and lc["amplitudes"]["theta"] > 0.05 and lc["amplitudes"]["velocity"] > 0
    pred = out["predicted"]
    assert pred["source"] == "orbit"
    assert abs(pred["frequency_hz"] - lc["frequency_hz"]) < 0.01     # the tone at 1/T, read off 0.1 Hz bins
    assert pred["frequency_std"] > 0 and pred["amplitude_std"] > 0 and pred["torsion"]["amplitude_std"] > 0
    # the same features as the branch's orbit gives directly
    two = _two_channels(bench_gear, 0.131, 12.0, 250.0)
    orbit = _orbit(bench_gear, two, cal.values())
    table = validate_channels(bench_gear, two)
    direct = orbit_feature_matrix(orbit, table.output_matrix(), table.noise_psd)
    assert pred["frequency_hz"] == pytest.approx(direct[0, 0], rel=1e-12)
    assert pred["torsion"]["amplitude"] == pytest.approx(direct[1, 1], rel=1e-12)


def test_unstable_orbit_falls_back_to_the_simulation(bench_gear):
    cal = replace(_calibration(), covariance=None)     # no band: one evaluation of the centre
    runs = Condition(0.131, 12.0, 250.0).runs(bench_gear)
    names, centre, logs = _names_and_centre(cal)
    orbit = _orbit(bench_gear, _two_channels(bench_gear, 0.131, 12.0, 250.0), cal.values())
    unstable = replace(orbit, point=replace(orbit.point, stable=False))
    X = centre[None, :]
    sim = _feature_prediction(bench_gear, cal, runs, names, logs, centre, X, "linearised", orbit=unstable,
                              unstable=True)
    assert sim["source"] == "simulation"
    ref = _feature_prediction(bench_gear, cal, runs, names, logs, centre, X, "linearised", orbit=None,
                              unstable=True)
    assert sim["frequency_hz"] == ref["frequency_hz"] and ref["source"] == "simulation"
    via = _feature_prediction(bench_gear, cal, runs, names, logs, centre, X, "linearised", orbit=orbit,
                              unstable=True)
    assert via["source"] == "orbit"
    assert abs(via["frequency_hz"] - sim["frequency_hz"]) <= 0.05 * FLOOR_FREQUENCY


@pytest.mark.parametrize(("L1", "speed", "load"), [(0.131, 12.0, 250.0), (0.17, 9.0, 150.0)])
def test_orbit_features_without_the_centre_fit_equal_the_whole_feature_code(bench_gear, L1, speed, load):
    # the fast path reads the centre's tone as unresolved without the peak fit; the reference runs the fit
    # (features_from_psd) on the centre's spectra. Same values and standard deviations to 1e-12 relative.
    cal = _calibration()
    runs = Condition(L1, speed, load).runs(bench_gear)
    names, centre, logs = _names_and_centre(cal)
    two = _two_channels(bench_gear, L1, speed, load)
    orbit = _orbit(bench_gear, two, cal.values())
    assert orbit is not None and orbit.point.stable
    cov = cal.log_covariance()
    fast = _orbit_features(bench_gear, cal, runs, two, names, logs, centre, cov, orbit)
    ref = _orbit_features(bench_gear, cal, runs, two, names, logs, centre, cov, orbit, fit_centre=True)
    assert fast is not None and ref is not None
    for got, want in zip(fast, ref, strict=True):
        assert np.isfinite(want[[0, 1, 5, 6]]).all()       # lateral and torsion f_d, A_d
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=0.0, equal_nan=True)


def test_a_perturbed_orbit_is_corrected_once_per_system(bench_gear):
    # the predicted features and the limit cycle's band ask for the same perturbed orbits: the second asks get the
    # first's orbit, which equals a fresh correction; another system gets its own
    from calibration.cycles import ModelSystem

    theta = nominal_coefficients(bench_gear)
    two = _two_channels(bench_gear, 0.131, 12.0, 250.0)
    orbit = _orbit(bench_gear, two, theta)
    kw = {"strut_outer_length": 0.131, "load": 250.0, **{k: float(v) for k, v in calibrated_overrides(theta).items()}}

    def system(scale: float) -> ModelSystem:
        return ModelSystem(bench_gear, "speed", None, **{**kw, "C_theta": kw["C_theta"] * scale})

    first = orbit.corrected(system(1.001), multipliers=False)
    assert orbit.corrected(system(1.001), multipliers=False) is first
    fresh = orbit._corrected(system(1.001), multipliers=False)
    np.testing.assert_array_equal(first.nodes, fresh.nodes)
    other = orbit.corrected(system(0.999), multipliers=False)
    assert other is not first and not np.array_equal(other.nodes, first.nodes)
    assert orbit.corrected(system(1.001), multipliers=True) is not first       # multipliers asked: computed


@pytest.mark.parametrize("scale", [1.001, 0.999, 1.05, 1.3])
def test_a_perturbed_orbit_from_the_shared_factorisation_equals_newtons(bench_gear, scale):
    # the perturbed orbits are corrected by chord iterations on the centre orbit's one factorisation (Newton's
    # method where they do not contract): the orbit, period and amplitudes are Newton's to its tolerance (1e-10 in
    # the weighted norm), the multipliers too
    from calibration.cycles import ModelSystem, _Collocation, _Mesh

    theta = nominal_coefficients(bench_gear)
    two = _two_channels(bench_gear, 0.131, 12.0, 250.0)
    orbit = _orbit(bench_gear, two, theta)
    kw = {"strut_outer_length": 0.131, "load": 250.0, **{k: float(v) for k, v in calibrated_overrides(theta).items()}}
    system = ModelSystem(bench_gear, "speed", None, **{**kw, "C_theta": kw["C_theta"] * scale})
    got = orbit._corrected(system, multipliers=True)
    p = orbit.point.parameter
    assert "bordered" in orbit._factors            # the shared factorisation was used
    col = _Collocation(system, _Mesh(system.n, orbit.intervals, orbit.degree), orbit.period, max(abs(p), 1.0))
    e = np.zeros(col.mesh.size + 2)
    e[-1] = 1.0
    y0 = np.concatenate([orbit.nodes.ravel(), [orbit.period, p]])
    y, _, _ = col.newton(y0, col.mesh.phase_row(orbit.nodes), e, lambda yy: float(yy[-1] - p), max_iter=12)
    d = np.concatenate([got.nodes.ravel(), [got.period, got.point.parameter]]) - y
    assert math.sqrt(float(np.sum(col.weights * d * d))) < 1e-10
    assert got.point.parameter == p
    np.testing.assert_allclose(got.period, y[-2], rtol=1e-12)
    np.testing.assert_allclose(got.point.multipliers, col.multipliers(y), rtol=1e-8, atol=1e-12)
    assert got.point.stable == bool(np.all(np.abs(col.multipliers(y)) < 1.0))


def test_a_perturbed_orbit_too_far_for_the_chord_is_corrected_by_newton(bench_gear):
    # a change the shared matrix does not contract on: the chord gives up and Newton's method gives the orbit
    from calibration.cycles import ModelSystem, _Collocation, _Mesh

    theta = nominal_coefficients(bench_gear)
    two = _two_channels(bench_gear, 0.131, 12.0, 250.0)
    orbit = _orbit(bench_gear, two, theta)
    kw = {"strut_outer_length": 0.131, "load": 250.0, **{k: float(v) for k, v in calibrated_overrides(theta).items()}}
    system = ModelSystem(bench_gear, "speed", None, **{**kw, "C_theta": kw["C_theta"] * 1.6})
    p = orbit.point.parameter
    col = _Collocation(system, _Mesh(system.n, orbit.intervals, orbit.degree), orbit.period, max(abs(p), 1.0))
    y0 = np.concatenate([orbit.nodes.ravel(), [orbit.period, p]])
    assert orbit._chord(col, y0) is None
    got = orbit._corrected(system, multipliers=False)
    r = col.residual(np.concatenate([got.nodes.ravel(), [got.period, got.point.parameter]]))
    assert np.max(np.abs(r)) < 1e-8 * np.max(np.abs(got.nodes))
    assert got.period != orbit.period


def test_an_orbit_pickles_after_its_factorisation_was_used(bench_gear):
    # the shared factorisation (not picklable) stays behind: the copy is the same orbit and corrects the same
    import pickle

    from calibration.cycles import ModelSystem

    theta = nominal_coefficients(bench_gear)
    two = _two_channels(bench_gear, 0.131, 12.0, 250.0)
    orbit = _orbit(bench_gear, two, theta)
    kw = {"strut_outer_length": 0.131, "load": 250.0, **{k: float(v) for k, v in calibrated_overrides(theta).items()}}
    system = ModelSystem(bench_gear, "speed", None, **{**kw, "C_theta": kw["C_theta"] * 1.001})
    first = orbit._corrected(system, multipliers=False)
    copy = pickle.loads(pickle.dumps(orbit))
    assert orbit._factors and not copy._factors
    np.testing.assert_array_equal(copy.nodes, orbit.nodes)
    np.testing.assert_array_equal(copy._corrected(system, multipliers=False).nodes, first.nodes)

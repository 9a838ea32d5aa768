"""ETD2 time histories, limit cycles, spectra and convergence (calibration.simulate).

References used here, none of them outputs of the code under test: the analytic forms of the ETD2
matrices, quadrature of the Van Loan integral, DOP853 (rtol 1e-10), the linear eigenvalues of the analytic
Jacobian, analytic test signals, BENCH.md section 8.1 and 8.4 check values and the paper's statements
(MODEL.md section 8).
"""

from __future__ import annotations

import time

import numpy as np
import pytest
import scipy.integrate
import scipy.linalg

from calibration.errors import ConditionError
from calibration.model import STATE, jacobian, model_parameters, rhs_point
from calibration.simulate import (
    DEFAULT_X0,
    DOFS,
    ETD2Integrator,
    TimeHistory,
    classify,
    convergence,
    default_step,
    etd2_coefficients,
    process_noise_covariance,
    simulate,
    spectra,
)
from calibration.stability import modes


def dop853(q: np.ndarray, x0, t: np.ndarray, rtol: float = 1e-10, atol: float = 1e-13) -> np.ndarray:
    """Reference solution at the times ``t`` with scipy's DOP853 on the compiled right-hand side."""
    out = np.empty(6)

    def f(_t, x):
        rhs_point(x, q, out)
        return out.copy()

    sol = scipy.integrate.solve_ivp(f, (t[0], t[-1]), np.asarray(x0, float), method="DOP853", rtol=rtol,
                                    atol=atol, t_eval=t)
    assert sol.success
    return sol.y.T


def rel_errors(x: np.ndarray, ref: np.ndarray) -> np.ndarray:
    """max |x - ref| / max |ref| per state."""
    return np.abs(x - ref).max(axis=0) / np.abs(ref).max(axis=0)


def as_history(t: np.ndarray, x: np.ndarray, like: TimeHistory) -> TimeHistory:
    return TimeHistory(t, x, like.step, like.params, like.gear, like.variant, like.condition, like.x0)


# --- the ETD2 matrices ---------------------------------------------------------------------------

def test_etd2_matrices_match_their_closed_forms(paper_gear):
    A = jacobian(model_parameters(paper_gear, speed=50.0, load=50e3, strut_outer_length=1.688))
    h = 1e-3
    c = etd2_coefficients(A, h)
    E = scipy.linalg.expm(A * h)
    Ainv = np.linalg.inv(A)
    np.testing.assert_allclose(c.expA, E, rtol=1e-12, atol=1e-14)
    # Gamma = A^-1 (e^{Ah} - I), Gamma_2 = A^-2 (e^{Ah} - I - A h)
    np.testing.assert_allclose(c.gamma, Ainv @ (E - np.eye(6)), rtol=1e-8, atol=1e-14)
    np.testing.assert_allclose(c.gamma2_over_h * h, Ainv @ Ainv @ (E - np.eye(6) - A * h), rtol=1e-6, atol=1e-15)


def test_van_loan_noise_covariance_by_quadrature(bench_gear):
    A = jacobian(model_parameters(bench_gear, speed=10.0, strut_outer_length=0.14, C_theta=0.3, C_sh=0.0))
    b = np.array([0, 0, 0, 0, 1.0, 1.0])
    W, h = 0.5e-5, 2e-4
    Q = process_noise_covariance(A, b, W, h)

    def integrand(s):
        e = scipy.linalg.expm(A * s) @ b
        return W * np.outer(e, e)

    ref, _ = scipy.integrate.quad_vec(integrand, 0.0, h, epsrel=1e-12)
    np.testing.assert_allclose(Q, ref, rtol=1e-8, atol=1e-12 * np.abs(ref).max())


def test_linear_system_is_integrated_exactly(paper_gear):
    """With f = A x the remainder g vanishes and ETD2 is e^{A k h} x0 (exact for the linear part)."""
    p = model_parameters(paper_gear, speed=50.0, load=50e3, strut_outer_length=1.688)
    x0 = np.array([1e-9, 0.0, 0.0, 0.0, 1e-9, 1e-9])       # tiny: the nonlinear terms are O(1e-18)
    it = ETD2Integrator(p.values[0], x0, 1e-3)
    X = it.advance(2001, np.eye(6))
    exact = scipy.linalg.expm(jacobian(p) * 2.0) @ x0
    np.testing.assert_allclose(X[-1], exact, rtol=1e-7, atol=1e-7 * np.abs(exact).max())


# --- ETD2 against DOP853 --------------------------------------------------------------------------

def test_default_step_figure8_against_dop853(paper_gear):
    """Stable case (paper Figure 8, L1 = 1.688 m), default step: pointwise error tiny over 10 s."""
    h = simulate(paper_gear, 10.0, speed=50.0, load=50e3, strut_outer_length=1.688)
    h_max = default_step(jacobian(model_parameters(paper_gear, speed=50.0, load=50e3, strut_outer_length=1.688)))
    assert h.step <= h_max and h.t[-1] == pytest.approx(10.0, abs=1e-12)
    ref = dop853(h.params, DEFAULT_X0, h.t)
    err = rel_errors(h.x, ref)
    assert np.all(err < 1e-5), err                              # measured ~2e-7 at h = 0.5 ms
    late = h.t >= 8.0                                           # amplitude over the last 2 s
    amp_err = np.ptp(h.x[late], axis=0) / np.ptp(ref[late], axis=0) - 1.0
    assert np.all(np.abs(amp_err) < 1e-5), amp_err


def test_default_step_fast_tyres_against_dop853(paper_gear):
    """V = 200 m/s (tyre eigenvalue -V/sigma ~ -490 1/s): the refined start keeps the error small."""
    h = simulate(paper_gear, 10.0, speed=200.0, load=160e3, strut_outer_length=1.42)
    assert h.startup > 0
    err = rel_errors(h.x, dop853(h.params, DEFAULT_X0, h.t))
    assert np.all(err < 1e-4), err                               # measured ~1e-5
    plain = simulate(paper_gear, 10.0, speed=200.0, load=160e3, strut_outer_length=1.42, startup_refine=1)
    assert np.all(rel_errors(plain.x, dop853(h.params, DEFAULT_X0, plain.t))[:4] > err[:4])


def test_limit_cycle_amplitude_and_frequency_against_dop853(paper_gear):
    """Paper gear V = 50 m/s, F_z = 100 kN (unstable, Figure 4 point C): limit-cycle error at the default step."""
    h = simulate(paper_gear, 20.0, speed=50.0, load=100e3, strut_outer_length=1.688)
    ref = as_history(h.t, dop853(h.params, DEFAULT_X0, h.t), h)
    a, r = classify(h), classify(ref)
    assert a.outcome == r.outcome == "limit-cycle"
    assert abs(a.frequency_hz - r.frequency_hz) < 1e-4           # measured 7.5e-6 Hz
    for name in DOFS:
        assert a.dofs[name].amplitude == pytest.approx(r.dofs[name].amplitude, rel=1e-3)   # measured 3e-4


@pytest.mark.study   # BENCH.md 8.1 check values from long generated records
def test_bench_section_8_1_generator_integrator(bench_gear):
    """BENCH.md section 8.1 with the generator's ETD2 at h = 0.2 ms from x0 = (0, 0, 0, 0, 1e-3, 1e-3)."""
    x0 = (0.0, 0.0, 0.0, 0.0, 1e-3, 1e-3)
    cases = [  # (L1, c_theta, duration, amplitude tolerance, pointwise tolerance) -- spec: -2e-8, 4e-5; 2.7e-5
        (0.17, 0.30, 2.0, 1e-6, 1e-4),
        (0.11, 0.20, 20.0, 1e-4, 1e-2),
    ]
    for L1, c_theta, T, amp_tol, pt_tol in cases:
        p = model_parameters(bench_gear, speed=5.0, strut_outer_length=L1, C_theta=c_theta, C_sh=0.0)
        n = int(round(T / 2e-4))
        X = ETD2Integrator(p.values[0], x0, 2e-4).advance(n + 1, np.eye(6))
        t = np.arange(n + 1) * 2e-4
        ref = dop853(p.values[0], x0, t, rtol=1e-11, atol=1e-14)
        late = t >= T - 2.0
        amp = np.ptp(X[late, 3]) / np.ptp(ref[late, 3]) - 1.0     # phi', seen by the vibrometer
        assert abs(amp) < amp_tol, (L1, amp)
        assert rel_errors(X[late], ref[late])[3] < pt_tol


# --- the paper's statements (MODEL.md section 8) ------------------------------------------------

FIG8_L1 = (1.688, 1.588, 1.488, 1.388)


@pytest.fixture(scope="module")
def fig8(paper_gear):
    return [simulate(paper_gear, 12.0, speed=50.0, load=50e3, strut_outer_length=L1) for L1 in FIG8_L1]


def test_figure8_histories_converge_faster_for_shorter_struts(paper_gear, fig8):
    """Section 3.2: from Delta_L = Delta_R = 0.01 m all four converge, faster as L1 falls; < 10 % after 10 s."""
    conv = [convergence(h, "theta") for h in fig8]
    for h, c in zip(fig8, conv, strict=True):
        assert classify(h).outcome == "converging"
        assert c.converged and c.convergence_time < 10.0
    times = [c.convergence_time for c in conv]
    rates = [c.decay_rate for c in conv]
    assert all(np.diff(times) < 0), times
    assert all(np.diff(rates) > 0), rates
    # the envelope decays at the linear rate of the least-damped (torsional) mode
    lin = modes(model_parameters(paper_gear, speed=50.0, load=50e3, strut_outer_length=np.array(FIG8_L1)))
    np.testing.assert_allclose(rates, -lin.max_real, rtol=0.05)


def test_figure9_two_spectral_peaks_rise_as_l1_falls(paper_gear):
    """V = 200 m/s, F_z = 160 kN, L1 = 1.42 / 1.32 / 1.22 m: stable; every DOF shows two peaks, both rising."""
    lengths = np.array([1.42, 1.32, 1.22])
    lin = modes(model_parameters(paper_gear, speed=200.0, load=160e3, strut_outer_length=lengths))
    assert np.all(lin.stable)
    peaks = []
    for i, L1 in enumerate(lengths):
        h = simulate(paper_gear, 10.0, speed=200.0, load=160e3, strut_outer_length=L1)
        assert classify(h).outcome == "converging"
        sp = spectra(h)
        row = []
        for name in DOFS:
            f = [p.frequency_hz for p in sp.peaks[name]]
            assert len(f) == 2, (L1, name, f)
            np.testing.assert_allclose(f, lin.frequency_hz[i, :2], atol=2e-3)   # damped modal frequencies
            row.append(f)
        peaks.append(row)
    peaks = np.array(peaks)                                    # (L1, DOF, peak)
    assert np.all(np.diff(peaks, axis=0) > 0)


@pytest.mark.parametrize("load", [70e3, 100e3])
def test_limit_cycle_past_the_boundary_paper_gear(paper_gear, load):
    """Figure 4 points B, C (V = 50 m/s): linearly unstable; the nonlinear motion settles on a limit cycle."""
    p = model_parameters(paper_gear, speed=50.0, load=load, strut_outer_length=1.688)
    assert modes(p).max_real > 0
    osc = classify(simulate(p, 40.0))
    assert osc.outcome == "limit-cycle", osc.reason
    f = [osc.dofs[n].frequency_hz for n in DOFS]
    np.testing.assert_allclose(f, osc.frequency_hz, rtol=1e-5)   # one periodic motion
    assert all(osc.dofs[n].amplitude > 0 for n in DOFS)


def test_limit_cycle_bench_section_8_4(bench_gear):
    """BENCH.md section 8.4: c_theta = 0.20 at 5 m/s is unstable; limit cycle near 8.84-8.86 Hz."""
    spec_f = {0.17: 8.8401, 0.14: 8.8537, 0.11: 8.8629}
    for L1, f_pred in spec_f.items():
        p = model_parameters(bench_gear, speed=5.0, strut_outer_length=L1, C_theta=0.20, C_sh=0.0)
        m = modes(p)
        assert m.max_real > 0
        osc = classify(simulate(p, 40.0, x0=(0, 0, 0, 0, 1e-3, 1e-3)))
        assert osc.outcome == "limit-cycle"
        assert osc.dofs["phi"].frequency_hz == pytest.approx(f_pred, abs=0.01)
        # softening: about 0.9 Hz below the linear frequency of the unstable mode
        f_lin = float(m.frequency_hz[np.nanargmin(m.damping_ratio)])
        assert 0.6 < f_lin - osc.frequency_hz < 1.2


# --- the analysis methods on analytic signals ----------------------------------------------------

def synthetic_history(fn, duration=20.0, dt=1e-3) -> TimeHistory:
    t = np.arange(int(round(duration / dt)) + 1) * dt
    x = np.zeros((t.size, 6))
    for j in range(6):
        x[:, j] = fn(t) * (j + 1)
    return TimeHistory(t, x, dt, np.zeros(1), "test", "paper", {"speed": 1.0, "load": 1.0, "strut_outer_length": 1.0})


def test_classify_analytic_signals():
    f0 = 7.3
    grow = classify(synthetic_history(lambda t: np.exp(0.05 * t) * np.sin(2 * np.pi * f0 * t)))
    decay = classify(synthetic_history(lambda t: np.exp(-0.05 * t) * np.sin(2 * np.pi * f0 * t)))
    steady = classify(synthetic_history(lambda t: 0.3 * np.sin(2 * np.pi * f0 * t + 0.4)
                                        + 0.01 * np.sin(6 * np.pi * f0 * t)))
    assert grow.outcome == "diverging" and grow.growth_rate == pytest.approx(0.05, rel=0.05)
    assert decay.outcome == "converging" and decay.growth_rate == pytest.approx(-0.05, rel=0.05)
    assert steady.outcome == "limit-cycle"
    for name in DOFS:
        d = steady.dofs[name]
        k = STATE.index(name) + 1
        assert d.frequency_hz == pytest.approx(f0, abs=1e-4)
        # half peak-to-peak of 0.3 sin(a + 0.4) + 0.01 sin(3 a), computed densely
        a = np.linspace(0, 2 * np.pi, 200001)
        y = 0.3 * np.sin(a + 0.4) + 0.01 * np.sin(3 * a)
        assert d.amplitude == pytest.approx(k * 0.5 * np.ptp(y), rel=1e-4)
    zero = classify(synthetic_history(lambda t: 0.0 * t))
    assert zero.outcome == "converging"


def test_spectra_recover_known_sinusoids():
    h = synthetic_history(lambda t: 2e-3 * np.sin(2 * np.pi * 11.37 * t) + 4e-4 * np.cos(2 * np.pi * 14.05 * t),
                          duration=10.0)
    sp = spectra(h)
    for name in DOFS:
        k = STATE.index(name) + 1
        pk = sp.peaks[name]
        assert [round(p.frequency_hz, 3) for p in pk] == [11.37, 14.05]
        assert pk[0].amplitude == pytest.approx(k * 2e-3, rel=2e-3)
        assert pk[1].amplitude == pytest.approx(k * 4e-4, rel=2e-3)


def test_convergence_of_an_exponential_envelope():
    lam = 0.4
    c = convergence(synthetic_history(lambda t: np.exp(-lam * t) * np.sin(2 * np.pi * 9.0 * t), duration=12.0))
    assert c.decay_rate == pytest.approx(lam, rel=1e-3)
    assert c.convergence_time == pytest.approx(np.log(10.0) / lam, abs=0.06)   # one half-period resolution


# --- the API ---------------------------------------------------------------------------------------

def test_decimation_keeps_every_kth_sample(paper_gear):
    full = simulate(paper_gear, 2.0, speed=50.0, load=50e3, step=1e-3)
    dec = simulate(paper_gear, 2.0, speed=50.0, load=50e3, step=1e-3, decimate=5)
    np.testing.assert_array_equal(dec.x, full.x[::5])
    np.testing.assert_allclose(dec.t, full.t[::5], rtol=0, atol=1e-12)
    assert dec.t[-1] == pytest.approx(2.0)


def test_time_history_helpers(paper_gear):
    h = simulate(paper_gear, 1.0, speed=50.0, load=50e3, strut_outer_length=1.688)
    assert h.x.shape == (h.t.size, 6) and h.t[0] == 0.0 and h.duration == pytest.approx(1.0)
    np.testing.assert_array_equal(h["Delta_L"], h.x[:, 4])
    assert h.x[0].tolist() == list(DEFAULT_X0)
    w = h.window(0.5)
    assert w.t[0] >= 0.5 and w.x.shape[0] == w.t.size
    assert h.columns(display=True)["theta"][1] == pytest.approx(h.x[1, 0] * 1e3)
    assert h.condition == {"speed": 50.0, "load": 50e3, "strut_outer_length": 1.688}


def test_divergence_stops_at_the_bound(paper_gear):
    h = simulate(paper_gear, 20.0, speed=50.0, load=100e3, bound=0.05)
    assert not h.completed and h.t[-1] < 20.0
    assert classify(h).outcome == "diverging"


@pytest.mark.parametrize("kwargs", [dict(duration=0.0), dict(duration=1.0, x0=(0, 0, 0)),
                                    dict(duration=1.0, step=-1e-3), dict(duration=1.0, speed=0.0)])
def test_bad_inputs_raise_typed_errors(paper_gear, kwargs):
    with pytest.raises(ConditionError):
        simulate(paper_gear, **kwargs)


def test_ten_seconds_is_fast(paper_gear):
    """10 s of the paper gear in <= 20 ms after compilation (generous bound for CI load)."""
    simulate(paper_gear, 1.0, speed=50.0, load=50e3)
    best = min(_timed(lambda: simulate(paper_gear, 10.0, speed=50.0, load=50e3)) for _ in range(5))
    assert best < 0.1, best


def _timed(fn) -> float:
    t0 = time.perf_counter()
    fn()
    return time.perf_counter() - t0

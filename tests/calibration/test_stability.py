"""Modes and stability verdicts: the paper's statements (MODEL.md section 8), check values of BENCH.md."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.model import jacobian, model_parameters
from calibration.stability import LATERAL, NO_MODE, TORSIONAL, modes


@pytest.mark.parametrize(("load", "stable"), [(50e3, True), (70e3, False), (100e3, False), (200e3, False)])
def test_paper_v_fz_points_at_50_m_s(paper_gear, load, stable):
    """Paper section 3.1, Figure 4: at V = 50 m/s, L1 = 1.688 m, point A (50 kN) is stable, B-D are not."""
    m = modes(model_parameters(paper_gear, speed=50.0, load=load, strut_outer_length=1.688))
    assert bool(m.stable) is stable


@pytest.mark.parametrize(("speed", "length", "stable"), [
    (148.0, 1.6, False), (148.0, 1.3, False), (100.0, 1.4, False), (200.0, 1.3, True)])
def test_paper_v_l1_points(paper_gear, speed, length, stable):
    """Paper section 3.1, Figure 7: A [148, 1.6], B [148, 1.3], C [100, 1.4] unstable; D [200, 1.3] stable."""
    m = modes(model_parameters(paper_gear, speed=speed, load=160e3, strut_outer_length=length))
    assert bool(m.stable) is stable


def test_two_shimmy_pairs_and_labels_at_low_load(paper_gear):
    m = modes(model_parameters(paper_gear, speed=50.0, load=50e3))
    assert np.count_nonzero(m.label != NO_MODE) == 2
    assert set(m.label[:2].tolist()) == {TORSIONAL, LATERAL}
    tor = m.label.tolist().index(TORSIONAL)
    assert m.torsional_fraction[tor] > 0.5 > m.torsional_fraction[1 - tor]


def test_bench_gear_check_values(bench_gear):
    """BENCH.md section 1.3: eigenvalues on the 3 x 4 bench grid from an independent implementation."""
    table = {  # (L1, V): (f1, zeta1, f2, zeta2)
        (0.17, 5): (9.73, 0.0159, 178.0, 0.0100), (0.17, 20): (10.44, 0.0735, 178.0, 0.0105),
        (0.14, 10): (10.23, 0.0436, 229.6, 0.0095), (0.14, 15): (10.38, 0.0622, 229.6, 0.0096),
        (0.11, 5): (9.74, 0.0164, 293.7, 0.0092), (0.11, 20): (10.44, 0.0737, 293.7, 0.0093),
    }
    keys = list(table)
    length = np.array([k[0] for k in keys])
    speed = np.array([k[1] for k in keys], dtype=float)
    m = modes(model_parameters(bench_gear, speed=speed, strut_outer_length=length))
    expected = np.array(list(table.values()))
    np.testing.assert_allclose(m.frequency_hz[:, 0], expected[:, 0], atol=0.006)
    np.testing.assert_allclose(m.damping_ratio[:, 0], expected[:, 1], atol=6e-5)
    np.testing.assert_allclose(m.frequency_hz[:, 1], expected[:, 2], atol=0.06)
    np.testing.assert_allclose(m.damping_ratio[:, 1], expected[:, 3], atol=6e-5)
    assert np.all(m.label[:, 0] == TORSIONAL) and np.all(m.label[:, 1] == LATERAL)
    assert np.all(m.stable)
    # the remaining real eigenvalues include the decoupled Delta_L - Delta_R mode -V/sigma (BENCH.md 1.3, 1.2)
    sigma = 0.0679
    real = m.eigenvalues[np.abs(m.eigenvalues.imag) < 1e-9]
    for v in speed:
        assert np.min(np.abs(real.real + v / sigma)) < 0.002 * v / sigma


def test_mode_shapes_match_full_eigenvectors(paper_gear):
    rng = np.random.default_rng(3)
    n = 200
    p = model_parameters(paper_gear, speed=rng.uniform(5, 200, n), load=rng.uniform(10e3, 600e3, n),
                         strut_outer_length=rng.uniform(1.2, 1.7, n), p_L=rng.uniform(0.8, 1.2, n))
    m = modes(p)
    A = jacobian(p)
    w, v = np.linalg.eig(A)
    i_th, i_ph = p["I_theta"], p["I_phi"]
    for k in range(n):
        for j in range(3):
            if m.label[k, j] == NO_MODE:
                continue
            idx = np.argmin(np.abs(w[k] - m.pair[k, j]))
            vec = v[k][:, idx]
            et, ep = abs(vec[0]) ** 2 * i_th[k], abs(vec[2]) ** 2 * i_ph[k]
            assert m.torsional_fraction[k, j] == pytest.approx(et / (et + ep), abs=1e-8)
    np.testing.assert_allclose(np.sort_complex(m.eigenvalues), np.sort_complex(w), rtol=1e-9, atol=1e-9)


def test_frequency_and_damping_definitions(paper_gear):
    m = modes(model_parameters(paper_gear, speed=120.0, load=250e3))
    z = m.pair[0]
    assert m.frequency_hz[0] == pytest.approx(z.imag / (2 * np.pi))
    assert m.damping_ratio[0] == pytest.approx(-z.real / abs(z))
    assert m.max_real == pytest.approx(m.eigenvalues.real.max())
    assert bool(m.stable) is bool(np.all(m.eigenvalues.real < 0))


def test_shorter_strut_stiffens_and_raises_frequencies(paper_gear):
    """Paper section 3.3: spectral peak frequencies rise as L1 falls (V = 200 m/s, F_z = 160 kN)."""
    m = modes(model_parameters(paper_gear, speed=200.0, load=160e3, strut_outer_length=np.array([1.42, 1.32, 1.22])))
    assert np.all(m.stable)
    assert np.all(np.diff(m.frequency_hz[:, 0]) > 0) and np.all(np.diff(m.frequency_hz[:, 1]) > 0)


def test_unstable_label_classification(paper_gear):
    p = model_parameters(paper_gear, speed=np.array([50.0, 50.0, 148.0]), load=np.array([50e3, 100e3, 160e3]),
                         strut_outer_length=np.array([1.688, 1.688, 1.6]))
    m = modes(p)
    cls = m.unstable_label()
    assert cls[0] == 0
    for k in (1, 2):
        unstable = m.pair[k].real > 0
        expect = (1 if np.any(unstable & (m.label[k] == TORSIONAL)) else 0) + \
                 (2 if np.any(unstable & (m.label[k] == LATERAL)) else 0)
        assert cls[k] == expect != 0


def test_point_json_shape(paper_gear):
    d = modes(model_parameters(paper_gear, speed=50.0, load=50e3)).point()
    assert set(d) == {"stable", "eigenvalues", "modes"}
    assert len(d["eigenvalues"]) == 6 and all(len(e) == 2 for e in d["eigenvalues"])
    for mode in d["modes"]:
        assert set(mode) == {"eigenvalue", "frequency_hz", "damping_ratio", "torsional_fraction", "label"}
        assert mode["label"] in ("torsional", "lateral")


def test_orderings_match_numpy_sorts_with_ties_and_nan():
    """The kernel's orders are NumPy's stable sorts (NaN last): all eigenvalues by real part, largest first
    (a conjugate pair keeps its order), the oscillatory pairs by frequency."""
    from calibration.stability import _modes_kernel

    rng = np.random.default_rng(5)
    J = rng.standard_normal((400, 6, 6))
    lam = np.linalg.eigvals(J)
    lam[::5, 1] = lam[::5, 4]                      # equal eigenvalues in one row
    lam[::7, 2] = complex(np.nan, np.nan)
    lam[::9, 0] = complex(np.nan, 2.0)
    eig, pair, freq, *_ = _modes_kernel(J, lam, rng.uniform(0.1, 1.0, (400, 2)))
    order = np.argsort(-lam.real, axis=1, kind="stable")
    np.testing.assert_array_equal(eig, np.take_along_axis(lam, order, axis=1))
    for k in range(len(lam)):
        z = [v for v in lam[k] if v.imag > 1e-9 * (abs(v) + 1e-300)][:3]
        z = [z[i] for i in np.argsort([v.imag for v in z], kind="stable")]
        np.testing.assert_array_equal(pair[k, :len(z)], z)
        np.testing.assert_array_equal(freq[k, :len(z)], [v.imag / (2 * np.pi) for v in z])

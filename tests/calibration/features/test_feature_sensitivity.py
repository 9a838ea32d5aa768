"""The prediction's feature uncertainty without re-fitting: fit sensitivities against re-fitted features.

:func:`calibration.features.feature_sensitivity` and :func:`calibration.features.bending_sensitivity` give the
first-order change of the features of a PSD along a direction dP by the implicit-function theorem on the
peak fit. The reference is the definition itself: the features of P +- eps dP, each fitted from cold, with
eps large enough that the change dwarfs the fit's re-centring tolerance (1e-4 Hz) yet small enough that
the second-order term is negligible.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration import features
from calibration.features import bending as bend
from calibration.features import main_peak
from calibration.predict import Condition, predict
from tests.calibration.test_predict import _calibration


def _sdof(f: np.ndarray, fn: float, zeta: float, a: float, floor: float) -> np.ndarray:
    u = f / fn
    return a * u * u / ((1 - u * u) ** 2 + (2 * zeta * u) ** 2) + floor


def _main_features(f, P):
    fd, ad, z, resolved, _, state = features.features_from_psd(f, P)
    return np.array([fd, ad, z]), resolved, state


@pytest.mark.parametrize("fn, zeta", [(10.3, 0.03), (14.0, 0.08)])
def test_main_sensitivity_equals_refitted_difference(fn, zeta):
    f = 0.1 * np.arange(1, 601)
    base = lambda g, z: features.expected_welch(f, lambda x: _sdof(x, g, z, 1e-9, 2e-12))  # noqa: E731
    P = base(fn, zeta)
    # direction: the peak moves up in frequency and widens (what a change of c_theta does)
    dP = (base(fn * 1.001, zeta * 1.01) - base(fn / 1.001, zeta / 1.01)) / 2.0
    v0, resolved, state = _main_features(f, P)
    assert resolved
    sens = features.feature_sensitivity(f, P, dP[None, :], state, resolved)[:, 0]
    eps = 2.0
    ref = (_main_features(f, P + eps * dP)[0] - _main_features(f, P - eps * dP)[0]) / (2 * eps)
    assert sens[0] == pytest.approx(ref[0], rel=0.01)      # d f_d: about 0.01 Hz per unit
    assert sens[1] == pytest.approx(ref[1], rel=0.01)
    assert sens[2] == pytest.approx(ref[2], rel=0.02)
    assert abs(sens[0]) > 1e-3 and abs(sens[2]) > 1e-6     # the direction does move the features


def test_bending_sensitivity_equals_refitted_difference():
    f = bend.bending_bins()
    base = lambda g, z: _sdof(f, g, z, 1e-7, 1e-11)  # noqa: E731
    P = base(240.0, 0.01)
    dP = (base(240.0 * 1.001, 0.01 * 1.01) - base(240.0 / 1.001, 0.01 / 1.01)) / 2.0

    def feats(Q):
        b, fit = bend.bending_from_psd(f, Q)
        return np.array([b.frequency_hz, b.amplitude, b.zeta]), fit

    _, fit = feats(P)
    sens = bend.bending_sensitivity(f, P, dP[None, :], fit)[:, 0]
    eps = 0.1  # the bending fit re-centres to 1e-6 Hz: a small step is clean (1.0 is already 4 % off in zeta)
    ref = (feats(P + eps * dP)[0] - feats(P - eps * dP)[0]) / (2 * eps)
    assert sens[0] == pytest.approx(ref[0], rel=0.01)
    assert sens[1] == pytest.approx(ref[1], rel=0.01)
    assert sens[2] == pytest.approx(ref[2], rel=0.02)
    assert sens[0] == pytest.approx(0.240, rel=0.05)       # f_b moves with f_n: 240 Hz x 1e-3 per unit


def test_prediction_feature_std_equals_the_refitted_difference(bench_gear, monkeypatch):
    """The predicted block's std by the sensitivities equals the central difference of re-extracted features
    (the path used before, and still used at unstable conditions)."""
    import calibration.predict as pr

    cal = _calibration()
    cond = Condition(strut_outer_length=0.15, speed=12.0, load=70.0)
    fast = predict(bench_gear, cal, cond)
    assert fast["stable"]
    monkeypatch.setattr(pr, "_linearised_features", lambda *a, **k: None)
    slow = predict(bench_gear, cal, cond)["predicted"]
    fast = fast["predicted"]
    for block in (None, "bending", "torsion"):
        a, b = (fast, slow) if block is None else (fast[block], slow[block])
        for key in ("frequency", "amplitude", "zeta"):
            if f"{key}_std" not in a or a[f"{key}_std"] is None:
                continue
            value = "frequency_hz" if key == "frequency" else key
            assert a[value] == b[value]                        # the same centre features
            assert a[f"{key}_std"] == pytest.approx(b[f"{key}_std"], rel=0.02), (block, key)
            assert math.isfinite(a[f"{key}_std"]) and a[f"{key}_std"] > 0


@pytest.mark.parametrize("fd", [3.7, 10.3])    # half band B = 0.5 Hz (fixed), B = 0.1 f_d (moves with f_d)
def test_amplitude_sensitivity_is_the_derivative_of_the_band_amplitude(fd):
    """dA_d along (dP, d f_d) equals the central difference of A_d = sqrt(integral of P over f_d +- B)."""
    f = 0.1 * np.arange(1, 601)
    P = _sdof(f, fd, 0.05, 1e-9, 2e-12)
    rng = np.random.default_rng(7)
    dP = 0.1 * P * rng.standard_normal((3, f.size))
    d_fd = np.array([0.0, 0.3, -0.7])
    wide = 0.1 * fd > 0.5
    sens = features.amplitude_sensitivity(f, P, dP, fd, d_fd, max(0.5, 0.1 * fd), 0.1 if wide else 0.0)
    eps = 1e-5
    amp = lambda s, i: main_peak._amplitude(f, P + s * eps * dP[i], fd + s * eps * d_fd[i])  # noqa: E731
    ref = [(amp(1, i) - amp(-1, i)) / (2 * eps) for i in range(3)]
    np.testing.assert_allclose(sens, ref, rtol=1e-6)
    assert abs(sens[2]) > 1e-3 * main_peak._amplitude(f, P, fd)       # the band's motion does change A_d

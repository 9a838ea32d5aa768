"""Critical-speed uncertainty of a prediction: the implicit-function propagation against re-solving.

The prediction's spread of each critical speed comes from Re lambda(V, theta) = 0 of the critical pair
(linearised: implicit-function derivative; samples: every sample's own crossing by a vectorised
Newton/secant iteration). The reference here re-solves the crossing from scratch with
:func:`calibration.hopf.critical_speeds` for perturbed and sampled coefficients.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration.bench import calibrated_overrides
from calibration.hopf import critical_speeds
from calibration.predict import Condition, _names_and_centre, _theta, crossing_samples, parameter_samples, predict
from tests.calibration.prediction_cases import SIGMA  # ln k_lambda, ln c_theta, ln q
from tests.calibration.prediction_cases import calibration as _calibration

# A condition of the bench gear with two shimmy crossings in 0.75-12 m/s (load 120 N, L1 0.125 m).
COND = Condition(strut_outer_length=0.125, speed=3.0, load=120.0)


def _resolved(gear, cal, x, target, window):
    names, _, logs = _names_and_centre(cal)
    th = _theta(cal, names, logs, x)
    kw = {"load": COND.load, **{k: float(v) for k, v in calibrated_overrides(th).items()}}
    cs = critical_speeds(gear, window, variant=cal.variant, lyapunov=False, samples=80,
                         strut_outer_length=COND.strut_outer_length, **kw)
    same = [c.value for c in cs if c.direction == target.direction and c.label == target.label]
    return min(same, key=lambda v: abs(v - target.value)) if same else math.nan


def test_linearised_spread_equals_re_solving_the_crossing(bench_gear):
    cal = _calibration()
    out = predict(bench_gear, cal, COND, features=False)
    assert len(out["critical_speeds"]) >= 1
    names, centre, _ = _names_and_centre(cal)
    crossings = critical_speeds(bench_gear, tuple(out["speed_range"]), lyapunov=False,
                                strut_outer_length=COND.strut_outer_length, load=COND.load,
                                **calibrated_overrides(_theta(cal, names, [True] * 3, centre)))
    for entry, target in zip(out["critical_speeds"], crossings, strict=True):
        v0 = target.value
        window = (0.5 * v0, 2.0 * v0)
        grad = np.empty(3)
        for j in range(3):
            h = np.zeros(3)
            h[j] = 1e-3
            grad[j] = (_resolved(bench_gear, cal, centre + h, target, window)
                       - _resolved(bench_gear, cal, centre - h, target, window)) / 2e-3
        reference = math.sqrt(grad @ SIGMA @ grad)
        assert entry["std"] == pytest.approx(reference, rel=2e-3)
        assert entry["ci95"][0] < v0 < entry["ci95"][1]


def test_each_sample_keeps_its_own_crossing(bench_gear):
    cal = _calibration()
    out = predict(bench_gear, cal, COND, features=False, uncertainty="samples", n_samples=200)
    assert all(c["std"] is not None and c["std"] > 0 for c in out["critical_speeds"])
    names, centre, _ = _names_and_centre(cal)
    crossings = critical_speeds(bench_gear, tuple(out["speed_range"]), lyapunov=False,
                                strut_outer_length=COND.strut_outer_length, load=COND.load,
                                **calibrated_overrides(_theta(cal, names, [True] * 3, centre)))
    X = parameter_samples(cal, 12, seed=5)
    for target in crossings:
        window = (0.5 * target.value, 2.0 * target.value)
        fast = crossing_samples(bench_gear, cal, COND.runs(bench_gear), target, X, window)
        slow = np.array([_resolved(bench_gear, cal, x, target, window) for x in X])
        both = np.isfinite(fast) & np.isfinite(slow)
        assert both.sum() >= 10
        np.testing.assert_allclose(fast[both], slow[both], rtol=1e-6)


"""The calibration's analytic Jacobian (for speed): fit sensitivities x the difference of the expected
spectra, against the central difference of re-extracted features, which is what a finite-difference
optimiser sees.

Every residual is a feature of a peak fit to an expected spectrum. Its derivative in ln theta, by the
implicit-function theorem on the fit, must equal the derivative of the re-fitted feature (to the fit's
tolerance and the differences' truncation); where the theorem does not apply (an unstable run: limit cycle),
the Jacobian falls back to re-extraction and must still agree.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from calibration import fit
from calibration.bench import BenchRuns, Channel, predict_channels
from calibration.fit import MeasuredChannels, calibrate

TRUTH = {"k_lambda": 0.9, "c_theta": 0.31, "C_phi": 3.3, "q": 1.1e-6}
#: Four stable conditions and one unstable one (250 N at 12 m/s is past the Hopf boundary of bench-uav).
CONDITIONS = [(0.17, 6.0, 70.0), (0.14, 11.0, 70.0), (0.11, 17.0, 70.0), (0.155, 14.0, 70.0), (0.13, 12.0, 250.0)]


def _perfect(gear, conditions=CONDITIONS) -> tuple[BenchRuns, MeasuredChannels]:
    """Lateral + torsion runs whose measured features are the prediction at TRUTH, with u = 0.02 Hz, 2 %,
    0.003 (main) and 0.2 Hz, 3 %, 0.002 (bending)."""
    recs = [{"strut_outer_length": L, "speed": V, "load": F, "id": f"{L}-{V}-{F}",
             "channels": [Channel("lateral", 0.08), Channel("torsion", 0.05)]} for L, V, F in conditions]
    runs = BenchRuns.from_records(gear, recs)
    p = predict_channels(gear, runs, TRUTH)
    n = p.frequency_hz.size
    m = MeasuredChannels(p.table.role, p.frequency_hz, np.full(n, 0.02), p.amplitude, 0.02 * p.amplitude,
                         p.zeta, np.full(n, 0.003), p.resolved, p.bending_frequency_hz, np.full(n, 0.2),
                         p.bending_amplitude, 0.03 * p.bending_amplitude, p.bending_zeta, np.full(n, 0.002),
                         p.bending_available.copy(), None)
    return runs, m


def _problem(gear) -> fit._Problem:
    runs, m = _perfect(gear)
    return fit._Problem(gear, runs, m, tuple(TRUTH), {}, "paper", True, features=fit.FEATURE_NAMES)


def test_the_forward_model_has_an_unstable_run_and_every_feature(bench_gear):
    """The premise of the comparison below: one run on the limit-cycle branch, bending peaks elsewhere."""
    runs, m = _perfect(bench_gear)
    pred = predict_channels(bench_gear, runs, TRUTH)
    assert (~pred.stable).sum() == 2 and not pred.stable[-1]
    assert pred.bending_available[pred.stable & (np.array(pred.table.role) == "lateral")].all()


def test_analytic_jacobian_equals_the_refitted_central_difference(bench_gear):
    problem = _problem(bench_gear)
    x = np.log([TRUTH[n] for n in problem.names]) + np.array([0.05, -0.04, 0.06, -0.08])
    J = problem.jacobian(x)
    _, J_ref = fit.identifiability(problem, x, rel_step=1e-3, return_jacobian=True, scheme="central")
    assert J.shape == J_ref.shape
    labels = problem.labels()
    unstable_rows = np.zeros(len(labels), dtype=bool)
    run = np.repeat(np.arange(problem.measured.size), 6).reshape(-1, 6)[problem.mask()]
    unstable_rows[:] = np.isin(problem.runs.channel_table().run[run], [len(CONDITIONS) - 1])
    assert unstable_rows.any() and not unstable_rows.all()
    # every column: the stable runs' rows (fit sensitivities) to 1e-3 of the column's size (measured: 1e-4 and
    # less), the unstable run's (re-extraction: a forward against a central difference of limit cycles) to 1 %
    for j in range(J.shape[1]):
        scale = np.max(np.abs(J_ref[:, j]))
        err = np.abs(J[:, j] - J_ref[:, j])
        assert err[~unstable_rows].max() <= 1e-3 * scale, (problem.names[j], labels[int(np.argmax(err))])
        assert err[unstable_rows].max() <= 1e-2 * scale, (problem.names[j], labels[int(np.argmax(err))])
    # the unstable run's rows are live (re-extracted), not zeros
    assert np.abs(J[unstable_rows]).max() > 0.1 * np.abs(J_ref).max()


@pytest.mark.parametrize("method", ["least_squares", "leastsq"])
def test_calibration_with_the_analytic_jacobian_recovers_perfect_data(bench_gear, method):
    runs, m = _perfect(bench_gear, CONDITIONS[:4])      # the stable runs (limit cycles cost seconds each)
    start = {"k_lambda": 0.7, "c_theta": 0.4, "C_phi": 4.5, "q": 0.8e-6}
    res = calibrate(bench_gear, runs, m, vary=tuple(TRUTH), start=start, features=["main", "bending", "torsion"],
                    method=method)
    assert res.njev > 0
    assert res.nfev <= 3 * res.njev + 2        # no finite-difference evaluations besides the iterates
    for name, est in res.parameters.items():
        assert est.value == pytest.approx(TRUTH[name], rel=2e-4), name
        assert est.stderr is not None and math.isfinite(est.stderr) and est.stderr > 0

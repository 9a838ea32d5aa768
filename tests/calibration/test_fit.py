"""Calibration against synthetic bench data with a known truth (BENCH.md section 9)."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np
import pytest
import pyuff

from calibration.bench import BenchRuns, bench_parameters
from calibration.errors import ShimmyError
from calibration.features import measure_features
from calibration.fit import MeasuredFeatures, calibrate
from calibration.stability import modes
from calibration.synth import synth_record

BENCH_DIR = Path(__file__).resolve().parents[2] / "data" / "bench"
GRID = [(L, V) for L in (0.17, 0.14, 0.11) for V in (5.0, 10.0, 15.0, 20.0)]


def _within(result, truth, n_se=2.0):
    for name, est in result.parameters.items():
        assert est.stderr is not None and est.stderr > 0, name
        z = (est.value - truth[name]) / est.stderr
        assert abs(z) < n_se, f"{name}: {est.value:.4g} +- {est.stderr:.2g}, truth {truth[name]:.4g} (z = {z:+.2f})"


@pytest.fixture(scope="module")
def bundled(bench_gear):
    manifest = json.loads((BENCH_DIR / "manifest.json").read_text())
    runs_meta = [r for r in manifest["runs"] if r["format"] == "uff58b"]
    feats = []
    for r in runs_meta:
        data = pyuff.UFF(str(BENCH_DIR / r["file"])).read_sets()
        feats.append(measure_features(np.asarray(data["data"], dtype=float), r["fs"]))
    runs = BenchRuns.from_records(bench_gear, [{"strut_outer_length": r["strut_outer_length"], "speed": r["speed"],
                                                "load": r["load"], "z_m": r["z_m"], "id": r["id"]} for r in runs_meta])
    return manifest, runs, MeasuredFeatures.from_features(feats)


@pytest.fixture(scope="module")
def bundled_fit(bench_gear, bundled):
    manifest, runs, measured = bundled
    start = {"k_lambda": 0.6, "c_theta": 0.42, "q": 6.5e-7}  # -40 %, +40 %, -35 % (BENCH.md section 9)
    return calibrate(bench_gear, runs, measured, start=start)


def test_bundled_runs_recover_the_truth(bundled, bundled_fit):
    manifest, runs, _ = bundled
    assert manifest["synthetic"] is True and runs.size == 12
    _within(bundled_fit, manifest["truth"])
    assert bundled_fit.success
    assert 0.3 < bundled_fit.redchi < 3.0
    assert bundled_fit.parameters["c_theta"].stderr / bundled_fit.parameters["c_theta"].value < 0.03


def test_result_reports_what_an_engineer_needs(bundled_fit):
    d = bundled_fit.to_dict()
    json.dumps(d)  # serialisable, strict
    assert set(d["parameters"]) == {"k_lambda", "c_theta", "q"}
    assert d["nfev"] > 3 and d["ndata"] == len([x for r in d["residuals"] for x in
                                                (r["frequency"], r["amplitude"], r["zeta"]) if x is not None])
    assert d["aic"] < d["bic"]  # n > e^2: BIC penalises more
    corr = d["correlation"]
    assert corr["k_lambda"]["q"] == pytest.approx(corr["q"]["k_lambda"])
    # BENCH.md section 9.1: ln k_lambda and ln q are correlated -0.995 .. -0.998 -> a warning
    assert corr["k_lambda"]["q"] < -0.95
    assert any("k_lambda and q are strongly correlated" in w for w in d["warnings"])
    # identifiability: c_theta is the best-determined direction (BENCH.md section 9.2)
    ident = d["identifiability"]
    first = np.abs(np.asarray(ident["vectors"][0]))
    assert ident["parameters"][int(np.argmax(first))] == "c_theta"
    assert ident["singular_values"] == sorted(ident["singular_values"], reverse=True)


@pytest.mark.study   # 12 records of 90 s simulated and calibrated (benchmarks/bench_scan_recovery.py: scans)
def test_fresh_dataset_other_seed_other_truth(bench_gear):
    truth = {"k_lambda": 0.8, "c_theta": 0.34, "C_phi": 3.0, "q": 1.6e-6}
    runs = BenchRuns.from_records(bench_gear, [{"strut_outer_length": L, "speed": V} for L, V in GRID])
    feats = []
    for k, (L, V) in enumerate(GRID):
        v, meta = synth_record(bench_gear, L, V, fs=2000.0, duration=90.0, seed=9000 + k, truth=truth)
        feats.append(measure_features(v, meta["fs"]))
    result = calibrate(bench_gear, runs, MeasuredFeatures.from_features(feats),
                       start={"k_lambda": 1.2, "c_theta": 0.25, "q": 1.0e-6})
    _within(result, truth)


def test_uninfluential_parameter_is_flagged(bench_gear, bundled):
    """C_phi only damps the 180-290 Hz bending mode: invisible in the 2-50 Hz features (BENCH.md 9.2)."""
    _, runs, measured = bundled
    result = calibrate(bench_gear, runs, measured, vary=("k_lambda", "c_theta", "C_phi", "q"),
                       start={"k_lambda": 1.0, "c_theta": 0.3, "C_phi": 3.0, "q": 1e-6})
    ident = result.identifiability
    weakest = np.abs(np.asarray(ident["vectors"][-1]))
    assert ident["parameters"][int(np.argmax(weakest))] == "C_phi"
    assert ident["singular_values"][-1] < 0.05 * ident["singular_values"][-2]
    assert any(w.startswith("not identifiable") and "C_phi" in w for w in result.warnings)


def test_same_inputs_same_calibration(bench_gear, bundled, monkeypatch):
    """Deterministic; and the calibration costs fewer forward evaluations than residual calls: lmfit's
    repeated evaluation of the start and the final prediction at the optimum are memoised, not recomputed.
    (Four of the bundled runs, c_theta and q free: the property does not depend on the problem's size.)"""
    import calibration.fit as fit

    _, runs, measured = bundled
    keep = [0, 4, 7, 11]
    runs = BenchRuns.from_records(bench_gear, [{"strut_outer_length": runs.strut_outer_length[k],
                                                "speed": runs.speed[k], "load": runs.load[k], "z_m": runs.z_m[k],
                                                "id": runs.ids[k]} for k in keep])
    measured = MeasuredFeatures(*(np.asarray(getattr(measured, f.name))[keep] for f in dataclasses.fields(measured)))
    kw = {"vary": ("c_theta", "q"), "start": {"c_theta": 0.42, "q": 6.5e-7}}
    first = calibrate(bench_gear, runs, measured, **kw)
    calls = []
    original = fit.channel_features      # one call per forward evaluation (fit._Problem._evaluate)

    def counting(*args, **kwargs):
        calls.append(1)
        return original(*args, **kwargs)

    monkeypatch.setattr(fit, "channel_features", counting)
    again = calibrate(bench_gear, runs, measured, **kw)
    assert 0 < len(calls) < again.nfev
    a, b = first.to_dict(), again.to_dict()
    a.pop("wall_time")
    b.pop("wall_time")
    assert a == b


def test_statistical_linearisation_is_passed_through_and_recorded(bench_gear, bundled):
    """linearisation="statistical" reaches the forward model (softening read as damping by the Jacobian:
    the equivalent-linear model needs less c_theta) and the result says which linear step it used."""
    _, runs, measured = bundled
    kw = {"vary": ("c_theta",), "start": {"c_theta": 0.42}}    # k_lambda, q at the gear's values (the truth)
    jac = calibrate(bench_gear, runs, measured, **kw)
    stat = calibrate(bench_gear, runs, measured, linearisation="statistical", **kw)
    assert jac.linearisation == "jacobian" and stat.linearisation == "statistical"
    assert stat.to_dict()["linearisation"] == "statistical"
    assert stat.parameters["c_theta"].value < jac.parameters["c_theta"].value


def test_report_says_when_chi_square_is_improbable(bench_gear, bundled, bundled_fit):
    """The bundled fit's chi^2 lies inside its 95 % range; with every u divided by 3 (chi^2 x 9) the report
    gives its p-value from chi^2 with the fit's dof and says in words that it is improbable."""
    from scipy import stats

    _, runs, measured = bundled
    ok = bundled_fit.fit_statistics
    assert ok["dof"] == bundled_fit.ndata - bundled_fit.nvarys and ok["improbable"] is None
    assert ok["p_value"] == pytest.approx(stats.chi2.sf(bundled_fit.chisqr, ok["dof"]))
    assert not any("improbabl" in w for w in bundled_fit.warnings)
    tight = dataclasses.replace(measured, frequency_std=measured.frequency_std / 3,
                                amplitude_std=measured.amplitude_std / 3, zeta_std=measured.zeta_std / 3)
    res = calibrate(bench_gear, runs, tight, vary=("c_theta",), start={"c_theta": 0.3})
    s = res.to_dict()["fit_statistics"]
    assert s["chisqr"] == pytest.approx(res.chisqr) and s["dof"] == res.ndata - 1
    assert s["p_value"] == pytest.approx(stats.chi2.sf(res.chisqr, s["dof"])) and s["p_value"] < 1e-6
    assert s["improbable"] == "high" and s["redchi"] > s["redchi_range"][1]
    assert any(w.startswith("improbably large chi-square") and f"{s['dof']} dof" in w for w in res.warnings)


def test_calibrated_parameters_feed_the_model(bench_gear, bundled, bundled_fit):
    _, runs, _ = bundled
    theta = bundled_fit.values()
    p = bench_parameters(bench_gear, runs, theta)
    assert np.allclose(p["C_theta"], theta["c_theta"]) and np.all(p["C_sh"] == 0.0)
    assert np.allclose(p["k_lambda"], theta["k_lambda"])
    assert np.all(modes(p).stable)


@pytest.mark.parametrize(("kwargs", "fragment"), [
    (dict(vary=()), "nothing to vary"),
    (dict(vary=("no_such",)), "cannot vary"),
    (dict(vary=("c_theta", "C_sh")), "not both"),
    (dict(start={"k_lambda": 100.0}, bounds={"k_lambda": (0.1, 10.0)}), "outside its bounds"),
    (dict(method="nelder"), "unknown method"),
])
def test_bad_setup_is_refused(bench_gear, bundled, kwargs, fragment):
    _, runs, measured = bundled
    with pytest.raises(ShimmyError, match=fragment):
        calibrate(bench_gear, runs, measured, **kwargs)


@pytest.mark.study   # about 3 min on a slow machine: python3 tasks.py test -m study
def test_posterior_brackets_the_truth_and_feeds_predictions(bench_gear, bundled):
    from calibration.predict import Condition, predict

    manifest, runs, measured = bundled
    result = calibrate(bench_gear, runs, measured, posterior=True, posterior_steps=400, seed=3)
    post = result.posterior
    assert post["surrogate_max_error"] < 0.5  # in measurement uncertainties, on held-out exact evaluations
    for name in ("k_lambda", "c_theta", "q"):
        samples = np.asarray(post["samples"][name])
        assert samples.size > 1000
        # the bundled fit has c_theta 1.7 linearised SE below the truth: a 99 % interval must hold it
        lo, hi = np.quantile(samples, [0.005, 0.995])
        assert lo < manifest["truth"][name] < hi, name
        assert post[name]["p2.5"] < post[name]["median"] < post[name]["p97.5"]
    # c_theta is well determined: the posterior agrees with the linearised standard error
    width = (post["c_theta"]["p84"] - post["c_theta"]["p16"]) / 2
    assert width == pytest.approx(result.parameters["c_theta"].stderr, rel=0.35)
    out = predict(bench_gear, result, Condition(0.125, 12.0), uncertainty="samples", n_samples=200)
    assert out["predicted"]["frequency_std"] > 0 and out["n_samples"] == 200

"""Predictions for strut heights nobody has tested, with uncertainty carried from a calibration.

For a calibration (fitted coefficients and their covariance, or posterior samples) and a condition
(strut length, speed, load, pressures): the stability verdict and the probability of stability, the
shimmy modes, the critical speeds over a speed range with a standard deviation and a 95 % interval each,
and the predicted dominant frequency and amplitude of the bench features (BENCH.md section 4).

Uncertainty, two ways:

- ``linearised``: ln theta ~ N(ln theta_hat, Sigma) pushed through a first-order (finite-difference)
  expansion of each output; intervals +- 1.96 sigma.
- ``samples``: posterior samples (or, without them, draws from that Gaussian) pushed through the model;
  intervals from the 2.5 / 97.5 % quantiles. The probability of stability always uses samples (the
  modal computation is vectorised, so a few hundred samples cost milliseconds).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration._numbers import finite_or_none
from calibration.bench import (
    BenchRuns,
    Channel,
    bench_parameters,
    calibrated_overrides,
    channel_features,
    channel_spectra,
    feature_derivatives,
    predict_channels,
    thread_map,
    tiled_runs,
)
from calibration.fit import SPECTRUM_STEP, CalibrationResult
from calibration.gear import Gear, envelope
from calibration.hopf import critical_speeds
from calibration.stability import modes

Z95 = 1.959963984540054
_FD_STEP = 1e-3  # step in ln theta for the linearised propagation
#: Lowest speed searched for the Hopf points of the limit-cycle branches, as a fraction of the condition's speed [-]
#: (the torsional Hopf points lie at a few m/s and their branches reach far above).
LIMIT_CYCLE_LOW = 0.05


@dataclass(frozen=True)
class Condition:
    """A condition to predict: strut length [m], speed [m/s], load [N] (default the gear's), pressures [-]."""

    strut_outer_length: float
    speed: float
    load: float | None = None
    p_L: float | None = None
    p_R: float | None = None
    z_m: float | None = None

    def runs(self, gear: Gear) -> BenchRuns:
        """The condition as a one-run :class:`BenchRuns` (z_m and noise from the gear's [bench])."""
        rec = {"strut_outer_length": self.strut_outer_length, "speed": self.speed, "load": self.load,
               "p_L": self.p_L, "p_R": self.p_R, "z_m": self.z_m}
        return BenchRuns.from_records(gear, [rec])


def _names_and_centre(cal: CalibrationResult) -> tuple[list[str], np.ndarray, list[bool]]:
    names = list(cal.parameters)
    logs = [cal.parameters[n].log for n in names]
    centre = np.array([math.log(cal.parameters[n].value) if lg else cal.parameters[n].value
                       for n, lg in zip(names, logs, strict=True)])
    return names, centre, logs


def _theta(cal: CalibrationResult, names: list[str], logs: list[bool], x: np.ndarray) -> dict[str, Any]:
    th: dict[str, Any] = dict(cal.fixed)
    for n, lg, v in zip(names, logs, x, strict=True):
        th[n] = np.exp(v) if lg else v
    return th


def parameter_samples(cal: CalibrationResult, n: int = 400, seed: int = 0) -> np.ndarray:
    """(``n``, p) samples of the internal (log) parameters of the calibration ``cal``: posterior samples if it
    has them, else draws from the linearised Gaussian (random ``seed``); the point estimate repeated if
    neither is available."""
    names, centre, logs = _names_and_centre(cal)
    rng = np.random.default_rng(seed)
    post = cal.posterior or {}
    if post.get("samples"):
        cols = [np.asarray(post["samples"][nm], dtype=float) for nm in names]
        m = min(c.size for c in cols)
        X = np.stack([np.log(c[:m]) if lg else c[:m] for c, lg in zip(cols, logs, strict=True)], axis=1)
        return X[rng.choice(m, size=min(n, m), replace=False)]
    cov = cal.log_covariance()
    if cov is None or not np.all(np.isfinite(cov)):
        return centre[None, :].repeat(1, axis=0)
    return rng.multivariate_normal(centre, cov, size=n, method="eigh")


def _theta_arrays(cal: CalibrationResult, X: np.ndarray) -> dict[str, Any]:
    names, _, logs = _names_and_centre(cal)
    return _theta(cal, names, logs, X.T)


def predict(gear: Gear, cal: CalibrationResult, condition: Condition, *,
            speed_range: tuple[float, float] | None = None, uncertainty: str = "linearised",
            n_samples: int = 400, seed: int = 0, features: bool = True, limit_cycle: bool | None = None,
            orbit_features: bool = True) -> dict:
    """Prediction at ``condition`` under calibration ``cal`` (module docstring).

    Parameters
    ----------
    gear : Gear
        The gear the calibration belongs to.
    cal : CalibrationResult
        Fitted coefficients (``cal.values()``) and their covariance / posterior.
    condition : Condition
        Strut length [m], speed [m/s], optional load [N], pressures [-], z_m [m].
    speed_range : (float, float), optional
        Speeds searched for critical speeds [m/s]; default 0.25 x to 4 x the condition's speed.
    uncertainty : str
        ``linearised`` or ``samples`` (for the critical speeds and the predicted features).
    n_samples : int
        Samples for the probability of stability (and for ``samples`` uncertainty).
    seed : int
        Seed of the sampling (same inputs -> same answer).
    features : bool
        Also predict the bench features (dominant frequency and amplitude) with their uncertainty.
    limit_cycle : bool, optional
        At an unstable condition, also give the orbit of the limit-cycle branch there; default as ``features``.
    orbit_features : bool
        At an unstable condition, predict the features from the branch's periodic orbit
        (:func:`_orbit_features`; linearised uncertainty only); False: from time simulations of the limit
        cycle (:func:`calibration.bench.limit_cycle_psds`), as the calibration does.

    Returns
    -------
    dict
        JSON-ready: ``stable``, ``probability_stable``, ``modes``, ``critical_speeds`` (speed, std, ci95,
        label, direction, frequency_hz), ``predicted`` (frequency_hz, frequency_std, amplitude,
        amplitude_std, ``source``: ``spectrum`` (linear spectra), ``orbit`` or ``simulation`` (limit
        cycles)), ``uncertainty``; at an unstable condition ``limit_cycle`` (the orbit of the limit-cycle branch
        there, :func:`calibration.cycles.limit_cycle_at`, with the standard deviations of its amplitudes, period
        and frequency, :func:`limit_cycle_band`; None when no branch reaches it; its Hopf points are searched
        over :func:`limit_cycle_range`).
    """
    if uncertainty not in ("linearised", "samples"):
        raise ValueError(f"uncertainty {uncertainty!r}: expected linearised or samples")
    names, centre, logs = _names_and_centre(cal)
    theta = _theta(cal, names, logs, centre)
    runs = condition.runs(gear)
    params = bench_parameters(gear, runs, theta, cal.variant)
    m = modes(params)
    point = m.point(0)

    # probability of stability from samples (vectorised over samples)
    X = parameter_samples(cal, n_samples, seed)
    rep = BenchRuns(*(np.repeat(a, X.shape[0]) for a in (runs.strut_outer_length, runs.speed, runs.load,
                                                          runs.p_L, runs.p_R, runs.z_m, runs.noise_psd)))
    ms = modes(bench_parameters(gear, rep, _theta_arrays(cal, X), cal.variant))
    prob_stable = float(np.mean(ms.stable))

    # critical speeds with uncertainty
    lo, hi = speed_range or (0.25 * condition.speed, 4.0 * condition.speed)
    fixed_conditions = _model_conditions(gear, runs, theta)
    crossings = critical_speeds(gear, (lo, hi), variant=cal.variant, lyapunov=False,
                                strut_outer_length=condition.strut_outer_length, **fixed_conditions)
    crit = []
    for c in crossings:
        window = (max(lo, 0.5 * c.value), min(2.0 * hi, 2.0 * c.value))
        values = _crossing_spread(gear, cal, runs, c, names, centre, X, uncertainty, window)
        entry = {"speed": c.value, "label": c.label, "direction": c.direction, "frequency_hz": c.frequency_hz}
        entry.update(values)
        crit.append(entry)

    out: dict[str, Any] = {
        "stable": point["stable"], "probability_stable": prob_stable, "modes": point["modes"],
        "eigenvalues": point["eigenvalues"], "critical_speeds": crit,
        "speed_range": [lo, hi], "uncertainty": uncertainty, "n_samples": int(X.shape[0]),
    }
    want_cycle = (features if limit_cycle is None else limit_cycle) and not point["stable"]
    orbit = None
    if want_cycle or (features and orbit_features and not point["stable"] and uncertainty == "linearised"):
        from calibration.cycles import orbit_at  # one branch computation for the limit cycle and the features

        z = float(runs.z_m[0])
        # a branch reaching the condition may start at a Hopf point outside the critical speeds' range
        lc_range = limit_cycle_range(gear, condition.speed, (lo, hi))
        orbit = orbit_at(gear, condition.speed, lc_range, variant=cal.variant, z_m=z if math.isfinite(z) else None,
                         strut_outer_length=condition.strut_outer_length, fast=True, **fixed_conditions)
    if features:
        use = orbit if orbit_features and uncertainty == "linearised" else None
        out["predicted"] = _feature_prediction(gear, cal, runs, names, logs, centre, X, uncertainty, orbit=use,
                                               unstable=not point["stable"])
    if want_cycle:
        out["limit_cycle"] = None if orbit is None else limit_cycle_band(
            gear, cal, orbit, lc_range, strut_outer_length=condition.strut_outer_length, **fixed_conditions)
    return out


def limit_cycle_range(gear: Gear, speed: float, speed_range: tuple[float, float]) -> tuple[float, float]:
    """Speeds searched for the Hopf points of the limit-cycle branch through a condition at ``speed`` [m/s]: from
    :data:`LIMIT_CYCLE_LOW` times the speed, or the start of ``speed_range`` if lower, to the end of
    ``speed_range`` or of the gear's speed envelope, whichever is higher [m/s] (a branch reaching the condition
    may start at a Hopf point outside the critical speeds' range)."""
    lo, hi = speed_range
    return (min(lo, LIMIT_CYCLE_LOW * speed), max(hi, envelope(gear)["speed"].hi))


def limit_cycle_band(gear: Gear, cal: CalibrationResult, orbit: Any, speed_range: tuple[float, float],
                     **conditions: Any) -> dict[str, Any]:
    """The ``limit_cycle`` of a prediction: the branch's orbit at the condition
    (:func:`calibration.cycles.orbit_summary`: speed [m/s], amplitudes of theta [rad], phi [rad] and the
    vibrometer velocity [m/s], frequency [Hz], period [s], stability, Hopf point) with the standard deviations
    of the amplitudes (``amplitude_std``), period (``period_std``) and frequency (``frequency_std``) from the
    calibration's covariance (:func:`calibration.cycles.amplitude_band`: each perturbed orbit corrected by
    Newton's method from ``orbit``, linearised), ``band_method`` and ``band_note`` (why a std is None). As for the
    limit-cycle branches, the stds are None with the reason in ``band_note`` within 2 standard deviations of the
    branch's Hopf speed or of a fold it passed, or where they depend on the difference step: there the linearised
    band does not hold.

    Parameters
    ----------
    gear : Gear
        The gear of the calibration.
    cal : CalibrationResult
        The calibration: point values, covariance [internal units squared], variant.
    orbit : Orbit
        The branch's orbit at the condition (:func:`calibration.cycles.orbit_at`), at the point values.
    speed_range : (float, float)
        Speeds of the branch [m/s], in which its Hopf point was found.
    **conditions
        The fixed conditions (the calibrated coefficients among them are replaced by the perturbed ones).
    """
    from calibration.cycles import amplitude_band, orbit_summary

    out = orbit_summary(orbit)
    band = amplitude_band(gear, cal, orbit.point.parameter, speed_range, orbit=orbit, hysteresis=False,
                          **conditions)
    assert band is not None     # the orbit is given
    out.update(amplitude_std=band["amplitude_std"], period_std=band["period_std"],
               frequency_std=band["frequency_std"], band_method=band["method"], band_note=band["note"])
    return out


def _model_conditions(gear: Gear, runs: BenchRuns, theta: Mapping[str, Any]) -> dict[str, Any]:
    """The fixed conditions and coefficient overrides of a one-run prediction, as model_parameters kwargs."""
    kw: dict[str, Any] = {"load": float(runs.load[0]), "p_L": float(runs.p_L[0]), "p_R": float(runs.p_R[0])}
    kw.update({k: float(v) for k, v in calibrated_overrides(theta).items()})
    return kw


def _critical_real_parts(gear: Gear, cal: CalibrationResult, runs: BenchRuns, X: np.ndarray, speed: np.ndarray,
                         lam_ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Re and the whole eigenvalue of the pair nearest to ``lam_ref`` [1/s], for each row of ``X`` (internal
    parameters) at flywheel speeds ``speed`` [m/s]: one vectorised modal evaluation for all rows."""
    k = X.shape[0]
    rep = BenchRuns(*(np.repeat(a, k) for a in (runs.strut_outer_length, runs.speed, runs.load, runs.p_L,
                                                  runs.p_R, runs.z_m, runs.noise_psd)))
    rep = BenchRuns(rep.strut_outer_length, np.asarray(speed, dtype=float) * np.ones(k), rep.load, rep.p_L,
                    rep.p_R, rep.z_m, rep.noise_psd)
    eig = modes(bench_parameters(gear, rep, _theta_arrays(cal, X), cal.variant)).eigenvalues.reshape(k, -1)
    pick = np.argmin(np.abs(eig - np.asarray(lam_ref).reshape(-1, 1)), axis=1)
    lam = eig[np.arange(k), pick]
    return lam.real, lam


def crossing_samples(gear: Gear, cal: CalibrationResult, runs: BenchRuns, target: Any, X: np.ndarray,
                     window: tuple[float, float], max_iter: int = 12) -> np.ndarray:
    """The critical speed [m/s] of the crossing ``target`` under each parameter sample, NaN where lost.

    A vectorised Newton/secant iteration on Re lambda(V) = 0 from ``target.value``, all samples at once
    (one modal evaluation per iteration), following the eigenvalue pair nearest to the previous one, so each
    sample keeps the same crossing (label and direction) as the point estimate.

    Parameters
    ----------
    gear : Gear
        The gear of the calibration.
    cal : CalibrationResult
        The calibration (names, variant and fixed coefficients of the samples).
    runs : BenchRuns
        The one-run condition (strut length [m], load [N], pressures [-]).
    target : Crossing
        The point estimate's crossing (speed [m/s], frequency [Hz], slope [1/s per m/s]).
    X : numpy.ndarray
        (n, p) internal parameter samples (ln theta for positive coefficients) [-].
    window : (float, float)
        Speeds a sample's crossing may take [m/s]; outside it the sample is NaN.
    max_iter : int
        Iterations at most.
    """
    v0, slope = float(target.value), float(target.slope)
    n = X.shape[0]
    lam = np.full(n, 1j * 2.0 * math.pi * float(target.frequency_hz))
    v = np.full(n, v0)
    re, lam = _critical_real_parts(gear, cal, runs, X, v, lam)
    v_prev, re_prev = v, re
    v = v - re / slope
    for _ in range(max_iter):
        v = np.clip(v, 0.5 * window[0], 2.0 * window[1])
        re, lam = _critical_real_parts(gear, cal, runs, X, v, lam)
        dv = v - v_prev
        with np.errstate(divide="ignore", invalid="ignore"):
            sec = (re - re_prev) / dv
        sec = np.where(np.isfinite(sec) & (np.sign(sec) == np.sign(slope)) & (np.abs(dv) > 0), sec, slope)
        v_prev, re_prev = v, re
        v = v - re / sec
        if np.all(np.abs(v - v_prev) < 1e-10 * max(v0, 1.0)):
            break
    ok = (np.abs(v - v_prev) < 1e-7 * max(v0, 1.0)) & (v >= window[0]) & (v <= window[1]) & np.isfinite(v)
    return np.where(ok, v, np.nan)


def _crossing_spread(gear: Gear, cal: CalibrationResult, runs: BenchRuns, target: Any,
                     names: list[str], centre: np.ndarray, X: np.ndarray, how: str,
                     window: tuple[float, float]) -> dict[str, Any]:
    """Standard deviation and 95 % interval of the critical speed ``target`` [m/s] under the calibration's
    uncertainty, by the implicit-function theorem on Re lambda(V, theta) = 0 of the critical pair.

    ``linearised``: dV*/d ln theta_j = -(d Re lambda/d ln theta_j) / (d Re lambda/dV), the numerator by a
    central difference of the eigenvalue at V* (one vectorised modal call), the denominator the crossing's
    analytic slope; sigma = sqrt(g^T Sigma g). ``samples``: every parameter sample's own crossing, by a
    vectorised Newton/secant iteration from V* that follows the same eigenvalue pair; samples whose
    crossing leaves ``window`` [m/s] or does not converge are dropped (fewer than 10 left: no interval).
    """
    v0 = float(target.value)
    lam0 = 1j * 2.0 * math.pi * float(target.frequency_hz)
    slope = float(target.slope)
    if not (math.isfinite(slope) and slope != 0.0):
        return {"std": None, "ci95": None}
    if how == "samples":
        vals = crossing_samples(gear, cal, runs, target, X[:200], window)
        vals = vals[np.isfinite(vals)]
        if vals.size < 10:
            return {"std": None, "ci95": None}
        return {"std": float(np.std(vals, ddof=1)), "ci95": [float(np.percentile(vals, 2.5)),
                                                           float(np.percentile(vals, 97.5))]}
    cov = cal.log_covariance()
    if cov is None:
        return {"std": None, "ci95": None}
    p = len(names)
    steps = np.vstack([centre + _FD_STEP * np.eye(p), centre - _FD_STEP * np.eye(p)])
    re, _ = _critical_real_parts(gear, cal, runs, steps, np.full(2 * p, v0), np.full(2 * p, lam0))
    grad = -(re[:p] - re[p:]) / (2.0 * _FD_STEP) / slope
    if not np.all(np.isfinite(grad)):
        return {"std": None, "ci95": None}
    std = float(math.sqrt(max(grad @ cov @ grad, 0.0)))
    return {"std": std, "ci95": [v0 - Z95 * std, v0 + Z95 * std]}


#: Radius of the torsion spot of the predicted torsion features [m] (BENCH.md 9.3).
PREDICTED_TORSION_RADIUS = 0.05
_FEATURE_KEYS = ("frequency_hz", "amplitude", "bending_frequency_hz", "bending_amplitude", "bending_zeta",
                 "torsion_frequency_hz", "torsion_amplitude", "torsion_zeta")


def _feature_prediction(gear: Gear, cal: CalibrationResult, runs: BenchRuns, names: list[str], logs: list[bool],
                        centre: np.ndarray, X: np.ndarray, how: str, orbit: Any = None,
                        unstable: bool = False) -> dict[str, Any]:
    """The ``predicted`` block: main features f_d [Hz], A_d [m/s] of the lateral spot at z_m, the bending-peak
    features f_b [Hz], A_b [m/s], zeta_b [-] of that spot (BENCH.md 9.3), and the main features of a torsion
    spot at r = :data:`PREDICTED_TORSION_RADIUS` [m], each with its standard deviation (linearised or from
    samples, as the rest of the prediction).

    Linearised, at a stable condition: the Jacobian of the features in ln theta is the sensitivity of the
    centre's peak fits to their spectra (:func:`calibration.features.feature_sensitivity`,
    :func:`calibration.features.bending_sensitivity`: implicit-function theorem on each fit) times the
    central difference of the expected spectra, all 2p + 1 spectra in one batched evaluation: three peak
    fits in all instead of 3 (2p + 1). At an unstable condition with the branch's stable ``orbit``
    (:class:`calibration.cycles.Orbit`), the limit-cycle features from the orbit and its Newton-corrected
    neighbours (:func:`_orbit_features`). Otherwise (near the boundary: a perturbed spectrum unstable; at
    unstable conditions without a usable orbit) the central difference of the features re-extracted from
    time simulations of the limit cycle. ``source`` says which.
    """
    ch = (Channel("lateral", float(runs.z_m[0])), Channel("torsion", PREDICTED_TORSION_RADIUS))
    two = BenchRuns(runs.strut_outer_length, runs.speed, runs.load, runs.p_L, runs.p_R, runs.z_m, runs.noise_psd,
                    runs.ids, (ch,))

    def feats(x: np.ndarray) -> np.ndarray:
        return _slots(predict_channels(gear, two, _theta(cal, names, logs, x), cal.variant).feature_matrix())

    cov = cal.log_covariance() if how != "samples" else None
    fast = _linearised_features(gear, cal, two, names, logs, centre, cov) if cov is not None else None
    source = "spectrum"
    if fast is None and unstable:
        source = "simulation"
    if fast is None and orbit is not None and how != "samples":
        fast = _orbit_features(gear, cal, runs, two, names, logs, centre, cov, orbit)
        source = "orbit" if fast is not None else source
    if fast is not None:
        v0, std = fast
    else:   # re-extracted features (limit cycles at unstable conditions): independent evaluations on threads
        p = len(names)
        if how == "samples":
            points = [centre, *X[:50]]
        elif cov is not None:
            step = _FD_STEP * np.eye(p)
            points = [centre, *(centre + step), *(centre - step)]
        else:
            points = [centre]
        vals = np.array(thread_map(feats, points))
        v0 = vals[0]
        std = np.full(v0.size, np.nan)
        if how == "samples":
            std = np.std(vals[1:], axis=0, ddof=1)
        elif cov is not None:
            J = ((vals[1:p + 1] - vals[p + 1:]) / (2 * _FD_STEP)).T
            std = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov, J), 0.0))

    val = dict(zip(_FEATURE_KEYS, v0, strict=True))
    sd = dict(zip(_FEATURE_KEYS, std, strict=True))
    return {
        "source": source, "frequency_hz": float(val["frequency_hz"]), "amplitude": float(val["amplitude"]),
        "frequency_std": finite_or_none(sd["frequency_hz"]), "amplitude_std": finite_or_none(sd["amplitude"]),
        "bending": {"available": bool(math.isfinite(val["bending_frequency_hz"])),
                    "frequency_hz": finite_or_none(val["bending_frequency_hz"]),
                    "frequency_std": finite_or_none(sd["bending_frequency_hz"]),
                    "amplitude": finite_or_none(val["bending_amplitude"]),
                    "amplitude_std": finite_or_none(sd["bending_amplitude"]),
                    "zeta": finite_or_none(val["bending_zeta"]), "zeta_std": finite_or_none(sd["bending_zeta"])},
        "torsion": {"radius": PREDICTED_TORSION_RADIUS,
                    "frequency_hz": finite_or_none(val["torsion_frequency_hz"]),
                    "frequency_std": finite_or_none(sd["torsion_frequency_hz"]),
                    "amplitude": finite_or_none(val["torsion_amplitude"]),
                    "amplitude_std": finite_or_none(sd["torsion_amplitude"]),
                    "zeta": finite_or_none(val["torsion_zeta"]), "zeta_std": finite_or_none(sd["torsion_zeta"])},
    }


#: The eight predicted features as (channel, column of the feature matrix) of the two-channel run: lateral f_d,
#: A_d, f_b, A_b, zeta_b; torsion f_d, A_d, zeta_d (the order of :data:`_FEATURE_KEYS`).
_SLOTS = ((0, 0), (0, 1), (0, 3), (0, 4), (0, 5), (1, 0), (1, 1), (1, 2))


def _slots(table: np.ndarray) -> np.ndarray:
    """The eight predicted features' rows of a (2, 6, ...) channel-by-feature array (values or derivatives)."""
    return np.array([table[c, k] for c, k in _SLOTS])


def _linearised_features(gear: Gear, cal: CalibrationResult, two: BenchRuns, names: list[str], logs: list[bool],
                         centre: np.ndarray, cov: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """(values, std) of the eight predicted features at a stable condition by the fit sensitivities
    (:func:`_feature_prediction`; the calibration's Jacobian, :func:`calibration.bench.feature_derivatives`,
    forward step :data:`calibration.fit.SPECTRUM_STEP`); None where the linearisation does not hold (the
    centre or a perturbed spectrum unstable, a fit on a bound or not converged)."""
    p = len(names)
    sp0 = channel_spectra(gear, two, _theta(cal, names, logs, centre), cal.variant)
    if not sp0.stable.all():
        return None
    pred, fits = channel_features(sp0)
    perturbed = channel_spectra(gear, tiled_runs(two, p), _theta_arrays(cal, centre + SPECTRUM_STEP * np.eye(p)),
                                cal.variant)
    d, exact = feature_derivatives(sp0, fits, perturbed, np.full(p, SPECTRUM_STEP))
    if not exact.all():
        return None
    values, J = _slots(pred.feature_matrix()), _slots(d)
    std = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov, J), 0.0))
    return values, np.where(np.isfinite(values), std, np.nan)      # no std for a feature that is absent



def _orbit_features(gear: Gear, cal: CalibrationResult, runs: BenchRuns, two: BenchRuns, names: list[str],
                    logs: list[bool], centre: np.ndarray, cov: np.ndarray | None,
                    orbit: Any, fit_centre: bool = False) -> tuple[np.ndarray, np.ndarray] | None:
    """(values, std) of the eight predicted features at an unstable condition from the branch's periodic orbit.

    Values: the features of the orbit's limit-cycle record (:func:`calibration.bench.orbit_feature_matrix`:
    the orbit sampled as the simulation's kept 40 s, the same resampling, Welch estimate, noise floor and
    feature code). Linearised band: the central difference (step :data:`_FD_STEP` in the internal parameters)
    of the features of the 2p perturbed orbits, each by Newton's method at the condition's speed from the
    centre's orbit (:meth:`calibration.cycles.Orbit.corrected`), no time simulation. A channel whose centre
    peak is unresolved (a tone, as limit cycles are) keeps that branch at the perturbed points
    (:func:`calibration.features.unresolved_features`, the values :func:`calibration.features.features_from_psd`
    gives there, without the peak fit). None (the caller simulates instead) when the orbit is unstable (the
    simulation would settle elsewhere) or a perturbed orbit does not converge.

    The centre's peaks: a periodic orbit's spectrum is lines (the Hann kernel's leakage about each harmonic on
    the flat floor N0), so its peak has no width and is unresolved (2 zeta f_n < delta_f / 2, BENCH.md 5.2);
    its features are :func:`calibration.features.unresolved_features` directly, the values the peak fit's
    unresolved branch gives, without the fit (a capped trust-region run of 500-1000 model evaluations per
    channel that cannot end resolved on a tone: 0.25-0.5 s, two thirds of this path). ``fit_centre``: the
    reference path, the whole feature code (:func:`calibration.features.features_from_psd`) on the centre's
    spectra, as the simulation path runs it; it gives the same numbers wherever it finds the tone unresolved
    (``tests/calibration/test_orbit_features.py`` compares the two).
    """
    from calibration.bench import orbit_psds, validate_channels
    from calibration.cycles import CycleError, ModelSystem
    from calibration.features import features_from_psd, unresolved_features

    if not orbit.point.stable:
        return None
    table = validate_channels(gear, two)
    C, noise = table.output_matrix(), table.noise_psd
    p = len(names)
    L1 = float(runs.strut_outer_length[0])
    speed = orbit.point.parameter
    row0 = orbit.system.row(speed)
    unchanged = object()

    def perturbed(x: np.ndarray) -> Any:
        th = _theta(cal, names, logs, x)
        system = ModelSystem(gear, "speed", cal.variant, strut_outer_length=L1, **_model_conditions(gear, runs, th))
        if np.array_equal(system.row(speed), row0):     # a coefficient the orbit does not depend on (q)
            return unchanged
        return orbit_psds(orbit.corrected(system, multipliers=False), C, noise)[1]

    def centre_features(_: Any) -> tuple[np.ndarray, np.ndarray, list[Any]]:
        f, P = orbit_psds(orbit, C, noise)
        if fit_centre:
            return f, P, thread_map(lambda i: features_from_psd(f, P[i]), range(C.shape[0]))
        return f, P, [(*unresolved_features(f, P[i]), math.nan, False) for i in range(C.shape[0])]

    # the centre's spectra (and fits) and the perturbed orbits' spectra are independent: one pool (the sparse LU,
    # the Welch FFTs and the fit kernel release the GIL)
    step = _FD_STEP * np.eye(p)
    jobs: list[Any] = [None]
    if cov is not None:
        jobs += [*(centre + step), *(centre - step)]
    try:
        done = thread_map(lambda x: centre_features(x) if x is None else perturbed(x), jobs)
    except CycleError:
        return None
    f, P, fits = done[0]
    v = np.full((C.shape[0], 6), np.nan)
    resolved = np.zeros(C.shape[0], dtype=bool)
    for i in range(C.shape[0]):
        fd, ad, z, resolved[i] = fits[i][:4]
        v[i, :3] = fd, ad, (z if resolved[i] else np.nan)
    values = _slots(v)
    if cov is None:
        return values, np.full(values.size, np.nan)

    def feats(Pq: Any) -> np.ndarray:
        if Pq is unchanged:
            return values
        out = np.full((C.shape[0], 6), np.nan)
        for i in range(C.shape[0]):
            if resolved[i]:     # a resolved peak: the whole feature code
                fd, ad, z, ok, _, _ = features_from_psd(f, Pq[i])
                out[i, :3] = fd, ad, (z if ok else np.nan)
            else:
                out[i, :2] = unresolved_features(f, Pq[i])
        return _slots(out)

    vals = np.array([feats(Pq) for Pq in done[1:]])
    J = ((vals[:p] - vals[p:]) / (2 * _FD_STEP)).T
    std = np.sqrt(np.maximum(np.einsum("ij,jk,ik->i", J, cov, J), 0.0))
    return values, np.where(np.isfinite(values), std, np.nan)

"""Calibration of chosen model coefficients to measured bench features (lmfit; BENCH.md sections 5.3 and 9).

Residuals (BENCH.md section 5.3), per run:

    (f_meas - f_pred) / u_f,   (ln A_meas - ln A_pred) / (u_A / A_meas),   (zeta_meas - zeta_pred) / u_zeta

the last one only where both peaks are resolved (and ``use_zeta``). Positive coefficients are fitted in
log form, so a standard error of a log-parameter is a relative error.

Features. A run may carry several channels (:class:`calibration.bench.Channel`); every channel
contributes its features, named

- ``lateral.frequency``, ``lateral.amplitude``, ``lateral.zeta``: the main features (f_d, A_d, zeta_d) of a
  lateral channel (group ``main``);
- ``bending.frequency``, ``bending.amplitude``, ``bending.zeta``: the bending-peak features (f_b, A_b,
  zeta_b) of a lateral channel (group ``bending``, BENCH.md 9.3);
- ``torsion.frequency``, ``torsion.amplitude``, ``torsion.zeta``: the main features of a torsion channel
  (group ``torsion``).

The bending residuals have the same three forms as the main ones. ``features=`` selects groups or single
features; the default is every feature the measurements hold.

**Default vary set** (:func:`default_vary`), decided from the features used (BENCH.md 9.2-9.3):

- any main feature (lateral or torsion) -> ``k_lambda, c_theta, q``: c_theta sets the shimmy-mode damping,
  the amplitudes set k_lambda^1.6 q (lateral) and q (torsion);
- any bending feature -> additionally ``C_phi``: zeta_b is mostly C_phi / (2 sqrt(K_phi I_phi)), and
  A_b ~ sqrt(q) k_lambda separates k_lambda from q.

So single-lateral-channel runs without bending features keep today's three, and C_phi stays fixed at the
gear's value whenever no bending feature is used (it is not identifiable from the 2-50 Hz band).
"""

from __future__ import annotations

import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import lmfit
import numpy as np

from calibration._numbers import plain
from calibration.bench import (
    BenchRuns,
    ChannelFits,
    ChannelSpectra,
    Linearisation,
    PredictedChannels,
    channel_features,
    channel_spectra,
    feature_derivatives,
    nominal_coefficients,
    predict_channels,
    subset_runs,
    thread_map,
    tiled_runs,
)
from calibration.fit_features import (  # noqa: F401 -- the feature vocabulary and measurements, re-exported
    _COLUMNS,
    CORRELATION_SHRINKAGE,
    FEATURE_GROUPS,
    FEATURE_NAMES,
    FEATURES,
    CalibrationError,
    MeasuredChannels,
    MeasuredFeatures,
    default_vary,
    select_features,
)
from calibration.fit_report import (  # noqa: F401 -- the report's public names, re-exported
    CHI2_RANGE,
    FEATURE_ROLE,
    PIN_FACTOR,
    chi_square_statistics,
    correlation_note,
    fit_warnings,
    identifiability_summary,
    left_out_words,
    residual_rows,
)
from calibration.gear import SCHEMA, SWITCHES, Gear

DEFAULT_VARY = ("k_lambda", "c_theta", "q")
#: Default bounds as factors of the start value (log-parameters).
DEFAULT_BOUND_FACTOR = 20.0
#: Forward evaluations the calibration memoises (keyed by the internal parameters).
MEMO_SIZE = 16
#: Relative finite-difference step of the local fit's Jacobian (scipy ``diff_step``) and of the covariance [-].
DIFF_STEP = 1e-3
#: Forward-difference step of the expected spectra in the analytic Jacobian, in the internal parameters (ln theta
#: for the positive coefficients, the value itself for the others) [-]: the spectra are smooth and free of fit
#: noise, so the truncation error (~1e-6 relative) rules.
SPECTRUM_STEP = 1e-6
#: The forward model's linear step of a calibration. The Jacobian stays the default: the
#: statistical linearisation removes the prediction's 5 m/s feature bias (benchmarks/bench_linearisation_bias.py)
#: and moved c_theta from +0.19 % to -0.07 % on fresh scan runs, but on the bundled 60 s single-channel runs
#: it moved c_theta from -1.6 % (z -1.9) to -2.1 % (z -2.3) and made q "identifiable" (SE 68 % -> 15 %)
#: through the amplitude dependence of A_eq alone; and c_theta's coverage shortfall over seeds is scatter
#: (SD of z 1.4-1.8, mean near 0), not bias: covered 6/9 with it, 8/9 without, on the same seeds. See
#: BENCHMARKS.md (the statistical linearisation). Pass "statistical" to use it.
DEFAULT_LINEARISATION = "jacobian"
#: Termination of the local fit (scipy least_squares / MINPACK): relative step in the internal (log)
#: parameters and relative change of chi^2 [-].
FIT_XTOL = 1e-5
FIT_FTOL = 1e-5


def start_values(gear: Gear, variant: str | None = None) -> dict[str, float]:
    """Nominal coefficients of a gear for the switch ``variant``: k_lambda [-], c_theta = C_theta + c_sh C_sh
    [N m s/rad], C_phi [N m s/rad], q [m] and every gear key (in the gear file's units)."""
    out: dict[str, float] = dict(gear.params)
    out.update(nominal_coefficients(gear, variant))
    return out


def _is_positive(name: str) -> bool:
    if name in ("k_lambda", "c_theta", "q"):
        return True
    spec = SCHEMA.get(name)
    return spec is not None and spec.lo >= 0.0


@dataclass
class _Problem:
    gear: Gear
    runs: BenchRuns
    measured: MeasuredChannels
    names: tuple[str, ...]
    fixed: dict[str, float]
    variant: str
    use_zeta: bool
    progress: Callable[[int, float], None] | None = None
    features: tuple[str, ...] = FEATURE_NAMES[:3]
    linearisation: Linearisation | None = None
    nfev: int = 0
    njev: int = 0
    #: (lower, upper) of the internal parameters, where the fit has bounds: the re-extraction steps stay inside.
    bounds: tuple[np.ndarray, np.ndarray] | None = None
    last: PredictedChannels | None = None
    _memo: dict = field(default_factory=dict)
    _jac_memo: dict = field(default_factory=dict)

    def theta(self, x: Sequence[float]) -> dict[str, float]:
        th = dict(self.fixed)
        for name, v in zip(self.names, x, strict=True):
            th[name] = math.exp(v) if _is_positive(name) else float(v)
        return th

    @property
    def bending(self) -> bool:
        return any(f.startswith("bending.") for f in self.features)

    def column_names(self) -> np.ndarray:
        """(C, 6) feature name of each residual slot: main f/A/zeta, then bending f/A/zeta."""
        out = np.empty((self.measured.size, 6), dtype=object)
        for c, role in enumerate(self.measured.role):
            for j, col in enumerate(_COLUMNS):
                out[c, j] = f"{role}.{col}"
                out[c, 3 + j] = f"bending.{col}" if role == "lateral" else None
        return out

    def _evaluate(self, x: Sequence[float]) -> tuple[PredictedChannels, ChannelSpectra, ChannelFits]:
        """The forward model at internal parameters ``x`` [-] with its spectra and fits; the last few
        evaluations are memoised (the forward model is deterministic, so the prediction at the optimum and
        the Jacobian's centre are not recomputed)."""
        key = tuple(float(v) for v in x)
        hit = self._memo.get(key)
        if hit is None:
            sp = channel_spectra(self.gear, self.runs, self.theta(x), self.variant, bending=self.bending,
                                 linearisation=self.linearisation)
            pred, fits = channel_features(sp, bending=self.bending)
            hit = (pred, sp, fits)
            if len(self._memo) >= MEMO_SIZE:
                self._memo.pop(next(iter(self._memo)))
            self._memo[key] = hit
        return hit

    def predict(self, x: Sequence[float]) -> PredictedChannels:
        """The forward model's features at internal parameters ``x`` [-] (memoised)."""
        return self._evaluate(x)[0]

    @property
    def analytic(self) -> bool:
        """The Jacobian comes from the fit sensitivities (:meth:`jacobian`): with the Jacobian linearisation,
        whose spectra take per-run parameter arrays."""
        return self.linearisation is None or self.linearisation == "jacobian"

    def jacobian(self, x: Sequence[float]) -> np.ndarray:
        """d residual / d x (n, p) at internal parameters ``x`` [-], without re-fitting the peaks.

        Each stable channel's feature derivatives are its fits' sensitivities times the forward difference
        of its expected spectra (step :data:`SPECTRUM_STEP`, the p perturbed spectra in one batched
        evaluation; :func:`calibration.bench.feature_derivatives`). Runs where that linearisation does not
        hold (unstable, stability changing within the step, a fit on a bound) are differenced by
        re-extracting their features (forward step :data:`DIFF_STEP`), as scipy's 2-point scheme did for
        every run. Residual slots that hold the soft penalty (a predicted peak lost) have derivative 0.
        """
        x = np.asarray(x, dtype=float)
        key = tuple(float(v) for v in x)
        if self._jac_memo.get("key") == key:   # scipy's last Jacobian is the covariance's
            return self._jac_memo["J"].copy()
        pred, sp, fits = self._evaluate(x)
        self.njev += 1
        p, n_runs = x.size, self.runs.size
        if self.analytic:
            sets = [self.theta(x + SPECTRUM_STEP * e) for e in np.eye(p)]
            thetas = {k: np.repeat([t[k] for t in sets], n_runs) for k in sets[0]}
            psp = channel_spectra(self.gear, tiled_runs(self.runs, p), thetas, self.variant, bending=self.bending)
            d, exact = feature_derivatives(sp, fits, psp, np.full(p, SPECTRUM_STEP), bending=self.bending)
        else:   # another linear step takes one q for all runs: every run by re-extraction
            d, exact = np.zeros((sp.table.size, 6, p)), np.zeros(sp.table.size, dtype=bool)
        run = sp.table.run
        bad = np.unique(run[~exact])
        if bad.size:
            sub = subset_runs(self.runs, bad)
            rows = np.flatnonzero(np.isin(run, bad))
            base = pred.feature_matrix()[rows]
            steps = _forward_steps(x, DIFF_STEP, *(self.bounds if self.bounds is not None else (None, None)))

            def shifted(j: int) -> PredictedChannels:
                xj = x.copy()
                xj[j] += steps[j]
                return predict_channels(self.gear, sub, self.theta(xj), self.variant, bending=self.bending,
                                        linearisation=self.linearisation)

            # independent evaluations (limit cycles: compiled, GIL released) on threads
            for j, pj in enumerate(thread_map(shifted, list(range(p)))):
                self.nfev += 1      # a forward evaluation (of these runs only)
                d[rows, :, j] = np.nan_to_num((pj.feature_matrix() - base) / float(steps[j]), nan=0.0)
        m = self.measured
        with np.errstate(invalid="ignore", divide="ignore"):
            scale = -np.stack([1.0 / m.frequency_std, m.amplitude / m.amplitude_std / pred.amplitude,
                               1.0 / m.zeta_std, 1.0 / m.bending_frequency_std,
                               m.bending_amplitude / m.bending_amplitude_std / pred.bending_amplitude,
                               1.0 / m.bending_zeta_std], axis=1)
        live = np.isfinite(self.residual_blocks(pred)) & np.isfinite(scale)
        dr = np.where(live[:, :, None], d * np.where(live, scale, 0.0)[:, :, None], 0.0)
        J = dr[self.mask()]
        self._jac_memo.update(key=key, J=J.copy())
        return J

    def residual_blocks(self, pred: PredictedChannels) -> np.ndarray:
        m = self.measured
        with np.errstate(invalid="ignore", divide="ignore"):
            rf = (m.frequency_hz - pred.frequency_hz) / m.frequency_std
            ra = (np.log(m.amplitude) - np.log(pred.amplitude)) / (m.amplitude_std / m.amplitude)
            rz = np.full_like(rf, np.nan)
            if self.use_zeta:
                ok = m.resolved & pred.resolved
                rz[ok] = (m.zeta[ok] - pred.zeta[ok]) / m.zeta_std[ok]
            bf = (m.bending_frequency_hz - pred.bending_frequency_hz) / m.bending_frequency_std
            ba = ((np.log(m.bending_amplitude) - np.log(pred.bending_amplitude))
                  / (m.bending_amplitude_std / m.bending_amplitude))
            bz = (m.bending_zeta - pred.bending_zeta) / m.bending_zeta_std
        return np.stack([rf, ra, rz, bf, ba, bz], axis=1)

    def selected(self) -> np.ndarray:
        """(C, 6) bool: the slot's feature is one the fit uses (``features``, ``use_zeta``)."""
        names = self.column_names()
        sel = np.vectorize(lambda n: n is not None and n in self.features, otypes=[bool])(names)
        if not self.use_zeta:
            sel[:, [2, 5]] = False
        return sel

    def mask(self) -> np.ndarray:
        """(C, 6) bool: the residual slots of the fit, the selected features that can be read
        (:meth:`MeasuredChannels.readable`): one unreadable feature leaves out that feature only."""
        return self.selected() & self.measured.readable()

    def left_out(self) -> list[dict]:
        """The selected features the fit leaves out because they cannot be read, with the reason (the form
        of :attr:`CalibrationResult.left_out`)."""
        table = self.runs.channel_table()
        names = self.column_names()
        lost = self.selected() & ~self.measured.readable()
        out = []
        for c, j in zip(*np.nonzero(lost), strict=True):
            k = int(table.run[c])
            label = table.labels[c]
            if label is None:   # unlabelled channels: their 1-based place in the run
                label = int(np.sum(table.run[:c] == k)) + 1
            out.append({"run": plain(self.runs.ids[k] if k < len(self.runs.ids) else k, finite=True),
                        "channel": plain(label, finite=True),
                        "role": table.role[c], "feature": str(names[c, j]), "reason": self.measured.reason(c, j)})
        return out

    def labels(self) -> list[str]:
        """Feature name of every residual, in residual order."""
        return [str(n) for n in self.column_names()[self.mask()]]

    def correlation_of(self, keep: np.ndarray | None = None) -> np.ndarray | None:
        """The (shrunk) correlation of the residuals kept (default: the problem's mask), None if every
        feature is independent: unknown entries 0, diagonal 1, then (1 - s) R + s I with
        s = :data:`CORRELATION_SHRINKAGE` (a correlation estimated from M replicates is noisy)."""
        corr = self.measured.correlation
        if corr is None:
            return None
        idx = np.flatnonzero((self.mask() if keep is None else keep).reshape(-1))
        R = np.nan_to_num(corr[np.ix_(idx, idx)], nan=0.0)
        np.fill_diagonal(R, 1.0)
        return (1.0 - CORRELATION_SHRINKAGE) * R + CORRELATION_SHRINKAGE * np.eye(idx.size)

    def residual(self, x: Sequence[float]) -> np.ndarray:
        # Cold-started feature extraction at every evaluation: warm starts from the previous evaluation
        # were 3x faster but shifted features by up to 0.05 u, i.e. made the objective path-dependent.
        pred = self.predict(x)
        self.nfev += 1
        self.last = pred
        r = self.residual_blocks(pred)
        keep = self.mask()
        # a channel whose prediction loses its resolved peak (or its bending peak) keeps a residual slot:
        # penalise softly
        r = np.where(keep & ~np.isfinite(r), 10.0, r)
        out = r[keep]
        if self.progress is not None:
            self.progress(self.nfev, float(np.sum(out**2)))
        return out


@dataclass(frozen=True)
class ParameterEstimate:
    """A fitted coefficient: value, standard error (linearised; for log-parameters value x SE(ln)).

    ``start``, ``lower`` and ``upper`` are the start value and bounds [SI units]; ``log`` says whether it
    was fitted as ln(value).
    """

    value: float
    stderr: float | None
    start: float
    lower: float
    upper: float
    log: bool

    def to_dict(self) -> dict:
        """JSON-friendly dict."""
        return asdict(self)


@dataclass(frozen=True)
class CalibrationResult:
    """Everything a calibration produced (serialises with :meth:`to_dict`)."""

    parameters: dict[str, ParameterEstimate]
    correlation: dict[str, dict[str, float]]
    chisqr: float
    redchi: float
    aic: float
    bic: float
    ndata: int
    nvarys: int
    nfev: int
    success: bool
    message: str
    residuals: list[dict]
    warnings: list[str]
    identifiability: dict
    method: str
    variant: str
    fixed: dict[str, float]
    wall_time: float
    posterior: dict | None = None
    run_ids: list = field(default_factory=list)
    covariance: list | None = None
    features: list = field(default_factory=lambda: list(FEATURE_NAMES[:3]))
    #: The forward model's linear step (``jacobian`` or ``statistical``; a callable's name); results stored
    #: before the setting existed were all ``jacobian``.
    linearisation: str = "jacobian"
    #: Analytic Jacobian evaluations (fit sensitivities x batched spectra, :meth:`_Problem.jacobian`); 0 when
    #: the Jacobian was a finite difference of forward evaluations (``nfev`` counts those).
    njev: int = 0
    #: The selected features the fit left out because they could not be read, one dict each:
    #: ``{"run": run id, "channel": channel label (or its 1-based place in the run), "role": "lateral" or
    #: "torsion", "feature": a name of FEATURE_NAMES, "reason": in words, e.g. "edge: no valid peak"}``.
    #: Results stored before this field existed load with an empty list.
    left_out: list = field(default_factory=list)
    #: How probable chi^2 is (:func:`chi_square_statistics`): dof, p-values and 95 % ranges of chi^2_red for
    #: independent features and with the runs' feature correlation, and a sentence; None for results stored
    #: before it existed.
    fit_statistics: dict | None = None

    def to_dict(self) -> dict:
        """JSON-serialisable form (NaN -> None)."""
        d = asdict(self)
        return plain(d, finite=True)

    def log_covariance(self) -> np.ndarray | None:
        """Covariance of the fitted internal parameters (ln theta for positive ones), order of :attr:`parameters`."""
        return None if self.covariance is None else np.asarray(self.covariance, dtype=float)

    def values(self) -> dict[str, float]:
        """Fitted values by name, plus the fixed ones."""
        out = dict(self.fixed)
        out.update({k: v.value for k, v in self.parameters.items()})
        return out


def calibrate(gear: Gear, runs: BenchRuns, measured: MeasuredFeatures | MeasuredChannels, *,
              vary: Sequence[str] | None = None, features: Sequence[str] | str | None = None,
              start: Mapping[str, float] | None = None, bounds: Mapping[str, tuple[float, float]] | None = None,
              variant: str = "paper", method: str = "least_squares", use_zeta: bool = True,
              global_start: bool = False, posterior: bool = False, posterior_steps: int = 300,
              posterior_walkers: int | None = None, posterior_exact: bool = False, seed: int = 0,
              progress: Callable[[int, float], None] | None = None,
              linearisation: Linearisation | None = DEFAULT_LINEARISATION) -> CalibrationResult:
    """Fit coefficients ``vary`` of the bench forward model to measured features.

    Parameters
    ----------
    gear : Gear
        Bench gear (its values are the starts and the fixed values).
    runs : BenchRuns
        Conditions of the N runs.
    measured : MeasuredFeatures or MeasuredChannels
        Their measured features and standard uncertainties: one lateral channel per run
        (:class:`MeasuredFeatures`), or every channel of ``runs.channel_table()`` (:class:`MeasuredChannels`).
    vary : sequence of str, optional
        Names to fit: ``k_lambda``, ``c_theta`` (C_theta + C_sh), ``C_phi``, ``q`` or any gear-file key.
        Default: :func:`default_vary` of the features used (module docstring).
    features : sequence of str or str, optional
        Feature groups (``main``, ``bending``, ``torsion``) or names of :data:`FEATURE_NAMES`; default
        every feature the measurements hold.
    start, bounds : mapping, optional
        Start values and (lower, upper) bounds [SI units]; defaults: the gear's values and start / 20 ..
        start x 20 for positive parameters.
    variant : str
        Model variant.
    method : str
        ``least_squares`` (scipy trust-region reflective) or ``leastsq`` (Levenberg-Marquardt); with the
        Jacobian linearisation both take the analytic Jacobian of the fits' sensitivities
        (:meth:`_Problem.jacobian`), otherwise finite differences of forward evaluations.
    use_zeta : bool
        Include the zeta residuals of resolved peaks (BENCH.md section 5.3 recommends it).
    global_start : bool
        Run ``differential_evolution`` inside the bounds first, then polish locally.
    posterior : bool
        Sample the posterior with lmfit's ``emcee`` after the fit (progress bar on stderr).
    posterior_steps, posterior_walkers : int
        emcee chain length and walkers (default 8 per parameter).
    posterior_exact : bool
        Sample on the exact forward model instead of its validated quadratic surrogate (see
        :func:`_posterior`; exact is walkers x steps forward evaluations).
    seed : int
        Seed of the global start and the sampler (same inputs -> same result).
    progress : callable, optional
        Called as ``progress(n_evaluations, chi_square)`` after every forward-model evaluation.
    linearisation : str or callable, optional
        The forward model's linear step (:func:`calibration.bench.linear_system`): ``"jacobian"`` (the
        default, :data:`DEFAULT_LINEARISATION`, and None: the exact Jacobian, BENCH.md section 4),
        ``"statistical"`` (the Gaussian-equivalent A_eq at the current q, which removes the linear
        prediction's model-form bias), or a callable; stable runs only, for every channel.
    """
    t0 = time.perf_counter()
    channels = measured.to_channels() if isinstance(measured, MeasuredFeatures) else measured
    table = runs.channel_table()
    if table.size != channels.size or tuple(table.role) != tuple(channels.role):
        raise CalibrationError(f"measured features of {channels.size} channels ({', '.join(channels.role)}) do not "
                               f"match the runs' {table.size} channels ({', '.join(table.role)})")
    present = channels.present()
    chosen = select_features(features)
    if chosen is None:
        chosen = present
    missing = [f for f in chosen if f not in present and not f.endswith("zeta")]
    if missing:
        raise CalibrationError(f"features {', '.join(missing)} were selected but no channel has them "
                               f"(present: {', '.join(present) or 'none'})")
    if not use_zeta:
        chosen = tuple(f for f in chosen if not f.endswith("zeta"))
    if vary is None:
        vary = default_vary(chosen)
    vary = tuple(dict.fromkeys(vary))
    if not vary:
        raise CalibrationError("nothing to vary: name at least one parameter")
    allowed = set(SCHEMA) | set(SWITCHES) | {"c_theta", "q"}
    for name in vary:
        if name not in allowed or name in ("speed", "load", "L1"):
            raise CalibrationError(f"cannot vary {name!r}: expected k_lambda, c_theta, C_phi, q or a gear-file key")
    if "c_theta" in vary and ("C_theta" in vary or "C_sh" in vary):
        raise CalibrationError("vary c_theta (= C_theta + C_sh) or C_theta/C_sh, not both")
    nominal = start_values(gear, variant)
    if "q" not in nominal:
        raise CalibrationError(f"gear {gear.name!r} has no [bench] q: a bench calibration needs the disturbance level")
    starts = {k: float((start or {}).get(k, nominal[k])) for k in vary}
    fixed = {k: nominal[k] for k in ("k_lambda", "c_theta", "C_phi", "q") if k not in vary}
    if "C_theta" in vary or "C_sh" in vary:
        fixed.pop("c_theta", None)
    params = lmfit.Parameters()
    for name in vary:
        s = starts[name]
        lo, hi = (bounds or {}).get(name, (s / DEFAULT_BOUND_FACTOR, s * DEFAULT_BOUND_FACTOR) if _is_positive(name)
                                    else (-np.inf, np.inf))
        if not lo < s < hi:
            raise CalibrationError(f"start of {name} = {s:g} lies outside its bounds ({lo:g}, {hi:g})")
        if _is_positive(name):
            if lo <= 0:
                raise CalibrationError(f"{name} is fitted in log form: its lower bound must be > 0")
            params.add(_pname(name), value=math.log(s), min=math.log(lo), max=math.log(hi))
        else:
            params.add(_pname(name), value=s, min=lo, max=hi)
    problem = _Problem(gear, runs, channels, vary, fixed, variant, use_zeta, progress, chosen, linearisation)
    problem.bounds = (np.array([params[_pname(n)].min for n in vary], dtype=float),
                      np.array([params[_pname(n)].max for n in vary], dtype=float))
    left_out = problem.left_out()
    n_res = int(problem.mask().sum())
    if n_res < len(vary) + 1:
        raise CalibrationError(
            f"{n_res} feature residuals cannot determine {len(vary)} parameters: a calibration needs at least "
            f"{len(vary) + 1} (one per varied parameter + 1); {len(left_out)} selected features could not be "
            f"read" + (f" ({left_out_words(left_out)})" if left_out else ""))

    def fcn(p: lmfit.Parameters) -> np.ndarray:
        return problem.residual([p[_pname(n)].value for n in vary])

    used = method
    if global_start:
        for name in vary:
            if not np.all(np.isfinite([params[_pname(name)].min, params[_pname(name)].max])):
                raise CalibrationError(f"a global start needs finite bounds for {name}")
        # a coarse global search (about 6 x p x 16 evaluations), then the local fit polishes
        de = lmfit.minimize(fcn, params, method="differential_evolution", seed=seed, maxiter=15, popsize=6,
                            polish=False, tol=1e-2)
        params = de.params
        used = f"differential_evolution + {method}"
    kws = ({"diff_step": DIFF_STEP, "xtol": FIT_XTOL, "ftol": FIT_FTOL} if method == "least_squares"
           else {"epsfcn": 1e-6, "xtol": FIT_XTOL, "ftol": FIT_FTOL})
    if method not in ("least_squares", "leastsq"):
        raise CalibrationError(f"unknown method {method!r}: expected least_squares or leastsq")
    analytic = problem.analytic
    if analytic:
        # the Jacobian from the fits' sensitivities (one cold-started forward evaluation per iterate, the
        # perturbed spectra batched) instead of p + 1 cold-started evaluations (_Problem.jacobian); lmfit
        # applies its bounds transformation's chain rule for leastsq
        kws.pop("diff_step" if method == "least_squares" else "epsfcn")
        kws["jac" if method == "least_squares" else "Dfun"] = \
            lambda p: problem.jacobian([p[_pname(n)].value for n in vary])
    out = lmfit.minimize(fcn, params, method=method, **kws)
    best = [out.params[_pname(n)].value for n in vary]
    final = problem.predict(best)

    # Covariance from the Jacobian at the optimum: Cov = (J^T J)^-1, unscaled, since the residuals are already
    # divided by their measured uncertainties (BENCH.md section 9). With the analytic Jacobian, that Jacobian
    # at the optimum. Otherwise, after least_squares, the forward difference at scipy's own steps: scipy
    # evaluated exactly these points for its last Jacobian, so the memoised evaluations are reused (every
    # evaluation is cold-started, so they are the forward model's values).
    if analytic:
        ident, J = identifiability(problem, best, return_jacobian=True, scheme="analytic")
    elif method == "least_squares":
        lower = np.array([out.params[_pname(n)].min for n in vary])
        upper = np.array([out.params[_pname(n)].max for n in vary])
        ident, J = identifiability(problem, best, DIFF_STEP, return_jacobian=True, scheme="forward",
                                   bounds=(lower, upper))
    else:
        ident, J = identifiability(problem, best, return_jacobian=True)
    ident["correlation"] = correlation_note(problem.correlation_of(), problem.mask(), runs.channel_table().run,
                                            runs.size)
    jtj = J.T @ J
    cov = np.linalg.inv(jtj) if np.linalg.cond(jtj) < 1e14 else None
    cov_independent = cov
    R = problem.correlation_of()
    if cov is not None and R is not None:
        # the sandwich: the estimate weighs every feature by 1/u alone; its covariance carries the features'
        # correlation within each run, (J^T J)^-1 J^T R J (J^T J)^-1 (BENCH.md 5.3: coverage of the SEs)
        cov = cov @ (J.T @ R @ J) @ cov
    estimates: dict[str, ParameterEstimate] = {}
    for i, name in enumerate(vary):
        par = out.params[_pname(name)]
        log = _is_positive(name)
        value = math.exp(par.value) if log else par.value
        se = None if cov is None else float(math.sqrt(max(cov[i, i], 0.0))) * (value if log else 1.0)
        lo, hi = (math.exp(par.min), math.exp(par.max)) if log else (par.min, par.max)
        estimates[name] = ParameterEstimate(float(value), se, starts[name], float(lo), float(hi), log)
    correlation: dict[str, dict[str, float]] = {}
    if cov is not None:
        d = np.sqrt(np.maximum(np.diag(cov), 1e-300))
        corr = cov / np.outer(d, d)
        correlation = {a: {b: float(corr[i, j]) for j, b in enumerate(vary)} for i, a in enumerate(vary)}

    residuals = residual_rows(runs, final, problem.residual_blocks(final), problem.mask(), problem.column_names())

    fit_stats = chi_square_statistics(float(out.chisqr), J, R)
    warnings = fit_warnings(out, estimates, correlation, ident, fit_stats)
    if left_out:
        warnings.append(f"{len(left_out)} of {len(left_out) + n_res} selected features could not be read and were "
                        f"left out (each alone; the channels' other features were used): "
                        f"{left_out_words(left_out)}")
    post = None
    if posterior:
        post = _posterior(problem, out.params, vary, cov, posterior_steps, posterior_walkers, seed, posterior_exact,
                          covar_independent=cov_independent)
        if post.get("surrogate_max_error", 0.0) > 0.1:
            warnings.append(f"posterior surrogate error up to {post['surrogate_max_error']:.2f} measurement "
                            "uncertainties: the posterior is approximate (use posterior_exact)")
        if post["fraction_near_box_edge"] > 0.01:
            warnings.append(f"{100 * post['fraction_near_box_edge']:.1f} % of the posterior samples lie near the "
                            f"+-{POSTERIOR_BOX_SIGMA:g} sigma prior box: the posterior is wider than the "
                            "linearised one")
    return CalibrationResult(
        parameters=estimates, correlation=correlation, chisqr=float(out.chisqr), redchi=float(out.redchi),
        aic=float(out.aic), bic=float(out.bic), ndata=int(out.ndata), nvarys=int(out.nvarys), nfev=problem.nfev,
        success=bool(out.success), message=str(out.message), residuals=residuals, warnings=warnings,
        identifiability=ident, method=used, variant=variant, fixed=fixed, wall_time=time.perf_counter() - t0,
        posterior=post, run_ids=list(runs.ids),
        covariance=None if cov is None else cov.tolist(), features=list(chosen),
        linearisation=("jacobian" if linearisation is None else linearisation if isinstance(linearisation, str)
                       else getattr(linearisation, "__name__", "callable")), njev=problem.njev,
        left_out=left_out, fit_statistics=fit_stats)


def _pname(name: str) -> str:
    return ("log_" if _is_positive(name) else "") + name


def _forward_steps(x: np.ndarray, rel_step: float, lower: np.ndarray | None, upper: np.ndarray | None
                   ) -> np.ndarray:
    """scipy's 2-point steps h_j = rel_step sign(x_j) max(1, |x_j|), reversed where x_j + h_j leaves the
    bounds, and rounded to representable differences (scipy.optimize._numdiff)."""
    h = rel_step * np.where(x >= 0, 1.0, -1.0) * np.maximum(1.0, np.abs(x))
    if lower is not None and upper is not None:
        out = (x + h < lower) | (x + h > upper)
        h = np.where(out, -h, h)
    return (x + h) - x


def identifiability(problem: _Problem, x: Sequence[float], rel_step: float = 1e-3,
                    return_jacobian: bool = False, scheme: str = "central",
                    bounds: tuple[np.ndarray, np.ndarray] | None = None) -> dict | tuple[dict, np.ndarray]:
    """SVD of the weighted sensitivity matrix J = d residual / d(ln theta) of ``problem`` at ``x`` (BENCH.md
    section 9.2).

    ``x`` holds the internal parameters [-] (ln theta for positive coefficients). With ``scheme`` ``central``
    J is a central difference with step ``rel_step`` [-] in these internal (log) parameters (2 p
    evaluations); with ``forward`` it is scipy's 2-point forward difference, steps rel_step max(1, |x_j|)
    [-] kept inside ``bounds`` (lower, upper) [-] -- the points where ``least_squares`` (diff_step =
    rel_step) evaluated its last Jacobian, so that after a fit the memoised evaluations are reused
    (0-p new evaluations); with ``analytic`` it is :meth:`_Problem.jacobian` (the fits' sensitivities times
    the spectra's difference, the default after a fit). Returns singular values, right singular vectors
    (columns = varied parameters), the linearised standard error of each direction (1/s; with the features'
    correlation, the sandwich's sqrt(u^T R u)/s), and a sentence per direction: which combination of the
    parameters the data determine, and how well; with ``return_jacobian`` also J.
    """
    x = np.asarray(x, dtype=float)
    cols = []
    if scheme == "analytic":
        cols = list(problem.jacobian(x).T)
    elif scheme == "forward":
        h = _forward_steps(x, rel_step, *(bounds if bounds is not None else (None, None)))
        base = problem.residual(x)
        for j in range(x.size):
            xp = x.copy()
            xp[j] += h[j]
            cols.append((problem.residual(xp) - base) / h[j])
    elif scheme == "central":
        for j in range(x.size):
            xp, xm = x.copy(), x.copy()
            xp[j] += rel_step
            xm[j] -= rel_step
            cols.append((problem.residual(xp) - problem.residual(xm)) / (2 * rel_step))
    else:
        raise CalibrationError(f"identifiability: scheme {scheme!r}: expected central, forward or analytic")
    J = np.stack(cols, axis=1)
    out = identifiability_summary(J, problem.names, problem.labels(), problem.correlation_of(),
                                  [_is_positive(n) for n in problem.names])
    return (out, J) if return_jacobian else out


def _poly_terms(Z: np.ndarray, degree: int = 3) -> np.ndarray:
    """Design matrix of a full polynomial of ``degree`` (2 or 3) in the columns of Z."""
    from itertools import combinations_with_replacement

    n, p = Z.shape
    cols = [np.ones(n)]
    for d in range(1, degree + 1):
        for idx in combinations_with_replacement(range(p), d):
            cols.append(np.prod(Z[:, list(idx)], axis=1))
    return np.stack(cols, axis=1)


#: Half-width of the posterior box in standard deviations along the principal axes of the covariance.
POSTERIOR_BOX_SIGMA = 4.0


def _whitening(covar: np.ndarray) -> np.ndarray:
    """L with L L^T = covar (eigen-decomposition; eigenvalues floored at 1e-12)."""
    w, V = np.linalg.eigh(0.5 * (covar + covar.T))
    return V * np.sqrt(np.maximum(w, 1e-12))


def _posterior(problem: _Problem, params: lmfit.Parameters, vary: Sequence[str], covar: np.ndarray | None,
               steps: int, walkers: int | None, seed: int, exact: bool = False, design_points: int = 128,
               covar_independent: np.ndarray | None = None) -> dict:
    """Posterior samples with lmfit's ``emcee`` (Gaussian likelihood of the weighted residuals).

    The sampler works in whitened coordinates z = L^-1 (x - x_hat), with x the internal (log) parameters
    and L L^T their covariance from the fit (``covar``, the sandwich where the features are correlated), so
    that the strongly correlated k_lambda-q valley of BENCH.md section 9.2 is an axis. The prior is uniform
    on |z_i| <= 4 inside the fit bounds.

    Correlated features (``covar_independent``, (J^T J)^-1, differs from ``covar``): the likelihood is the
    independence likelihood of the weighted residuals, curvature-adjusted (Chandler & Bate 2007, Biometrika
    94, 167-183): evaluated at x_hat + C (x - x_hat) with C = L_I L^-1 (L_I L_I^T = covar_independent), so
    that C^T J^T J C = covar^-1: the posterior keeps the shape of the residuals' likelihood and has the
    sandwich's curvature at the optimum. In z that is the residuals at x_hat + L_I z, reported at
    x_hat + L z; the prior box then also requires x_hat + L_I z inside the fit bounds (a further truncation
    only where the fit bounds are within 4 independent SEs).

    By default the likelihood uses a *surrogate* of the residual vector: a full cubic in z fitted to
    ``design_points`` exact forward-model evaluations on a scrambled Sobol design over the box, checked
    on 16 held-out exact evaluations (``surrogate_max_error``, in units of the measurement uncertainty;
    a warning is added above 0.1). With ``exact=True`` every likelihood evaluation runs the forward
    model (walkers x steps evaluations: hours for 12 runs).
    """
    from scipy.stats import qmc

    names = [_pname(n) for n in vary]
    p = len(names)
    x_hat = np.array([params[n].value for n in names])
    lo_b = np.array([params[n].min for n in names])
    hi_b = np.array([params[n].max for n in names])
    if covar is None or not np.all(np.isfinite(covar)):
        covar = np.diag(np.full(p, 0.1**2))
        covar_independent = None
    L = _whitening(covar)
    adjusted = covar_independent is not None and np.all(np.isfinite(covar_independent)) \
        and not np.allclose(covar_independent, covar, rtol=1e-12, atol=0.0)
    L_eval = _whitening(covar_independent) if adjusted else L
    box = POSTERIOR_BOX_SIGMA
    nwalkers = walkers or max(8 * p, 16)
    out: dict[str, Any] = {"steps": steps, "walkers": nwalkers, "burn": steps // 3, "samples": {},
                           "whitening": L.tolist(), "box_sigma": box,
                           "likelihood": ("independence likelihood of the weighted residuals, curvature-adjusted to "
                                          "the sandwich covariance (Chandler & Bate 2007)" if adjusted else
                                          "Gaussian, independent weighted residuals")}

    def to_x(z: np.ndarray) -> np.ndarray:
        return x_hat + z @ L.T

    def at(z: np.ndarray) -> np.ndarray:       # where the residuals are evaluated
        return x_hat + z @ L_eval.T

    def outside(z: np.ndarray) -> np.ndarray:
        return np.any((to_x(z) < lo_b) | (to_x(z) > hi_b) | (at(z) < lo_b) | (at(z) > hi_b), axis=-1)

    if exact:
        def resid_z(z: np.ndarray) -> np.ndarray:
            return problem.residual(at(z))
        out["method"] = "emcee on the exact forward model"
    else:
        design = qmc.scale(qmc.Sobol(p, scramble=True, seed=seed).random(design_points), -box, box)
        held = qmc.scale(qmc.Sobol(p, scramble=True, seed=seed + 1).random(16), -box, box)
        design = design[~outside(design)]
        held = held[~outside(held)]
        R = np.stack([problem.residual(at(z)) for z in design])
        coef, *_ = np.linalg.lstsq(_poly_terms(design), R, rcond=None)
        err = float(np.max(np.abs(_poly_terms(held) @ coef - np.stack([problem.residual(at(z)) for z in held]))))

        def resid_z(z: np.ndarray) -> np.ndarray:
            return (_poly_terms(z[None, :]) @ coef)[0]
        out["method"] = (f"emcee on a cubic surrogate of the residuals ({len(design)} exact design evaluations, "
                         f"{len(held)} held out)")
        out["surrogate_max_error"] = err

    zp = lmfit.Parameters()
    for i in range(p):
        zp.add(f"z{i}", value=0.0, min=-box, max=box)
    big = np.full(problem.mask().sum(), 1e3)

    def fcn(par: lmfit.Parameters) -> np.ndarray:
        z = np.array([par[f"z{i}"].value for i in range(p)])
        return big if outside(z) else resid_z(z)

    pos = np.clip(np.random.default_rng(seed).normal(0.0, 0.5, size=(nwalkers, p)), -box + 0.1, box - 0.1)
    res = lmfit.Minimizer(fcn, zp).minimize(method="emcee", steps=steps, nwalkers=nwalkers, burn=steps // 3, thin=1,
                                            is_weighted=True, progress=True, seed=seed, pos=pos)
    X = to_x(res.flatchain[[f"z{i}" for i in range(p)]].to_numpy())
    for j, name in enumerate(vary):
        vals = np.exp(X[:, j]) if _is_positive(name) else X[:, j]
        q = np.percentile(vals, [2.5, 16, 50, 84, 97.5])
        out["samples"][name] = vals[-min(2000, vals.size):].tolist()
        out[name] = {"median": float(q[2]), "p16": float(q[1]), "p84": float(q[3]), "p2.5": float(q[0]),
                     "p97.5": float(q[4])}
    z_abs = np.abs(res.flatchain.to_numpy()[:, :p])
    out["fraction_near_box_edge"] = float(np.mean(np.any(z_abs > 0.95 * box, axis=1)))
    af = getattr(res, "acceptance_fraction", None)
    if af is not None:
        out["acceptance_fraction"] = float(np.mean(af))
    return out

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
from scipy import stats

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
from calibration.errors import ShimmyError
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
#: Shrinkage of a run's jackknife feature correlation towards the identity (the sampling noise of a correlation
#: from M = 11-35 replicates is about 1/sqrt(M), 0.17-0.3) [-].
CORRELATION_SHRINKAGE = 0.1
FEATURES = ("frequency", "amplitude", "zeta")
#: Every feature a channel can contribute, in residual order within a channel.
FEATURE_NAMES = ("lateral.frequency", "lateral.amplitude", "lateral.zeta",
                 "bending.frequency", "bending.amplitude", "bending.zeta",
                 "torsion.frequency", "torsion.amplitude", "torsion.zeta")
#: Feature groups accepted by ``features=``.
FEATURE_GROUPS = {"main": FEATURE_NAMES[0:3], "lateral": FEATURE_NAMES[0:3], "bending": FEATURE_NAMES[3:6],
                  "torsion": FEATURE_NAMES[6:9]}
#: In words: what each feature mainly pins (BENCH.md 9.2-9.3); used in the identifiability report.
FEATURE_ROLE = {
    "lateral.frequency": "f_d of the lateral spot (shimmy-mode frequency, weakly k_lambda)",
    "lateral.amplitude": "A_d of the lateral spot (~ sqrt(q) k_lambda^0.8 over c_theta)",
    "lateral.zeta": "zeta_d of the lateral spot (shimmy-mode damping: c_theta)",
    "bending.frequency": "f_b of the lateral spot (bending mode K_phi/I_phi)",
    "bending.amplitude": "A_b of the lateral spot (~ sqrt(q) k_lambda over C_phi)",
    "bending.zeta": "zeta_b of the lateral spot (~ C_phi / 2 sqrt(K_phi I_phi))",
    "torsion.frequency": "f_d of the torsion spot",
    "torsion.amplitude": "A_d of the torsion spot (~ sqrt(q), free of k_lambda)",
    "torsion.zeta": "zeta_d of the torsion spot (c_theta)",
}
_CALIBRATED_ORDER = ("k_lambda", "c_theta", "C_phi", "q")


def select_features(features: Sequence[str] | str | None) -> tuple[str, ...] | None:
    """Expand a feature selection ``features``: group names (``main``/``lateral``, ``bending``, ``torsion``) and single
    names of :data:`FEATURE_NAMES`, comma-separated or as a sequence; None means every feature present.

    Raises
    ------
    CalibrationError
        For an unknown name.
    """
    if features is None:
        return None
    items = [x.strip() for x in features.split(",")] if isinstance(features, str) else list(features)
    out: list[str] = []
    for item in items:
        if not item:
            continue
        if item in FEATURE_GROUPS:
            out.extend(FEATURE_GROUPS[item])
        elif item in FEATURE_NAMES:
            out.append(item)
        else:
            raise CalibrationError(f"features: unknown feature {item!r}; expected a group "
                                   f"({', '.join(FEATURE_GROUPS)}) or one of {', '.join(FEATURE_NAMES)}")
    if not out:
        raise CalibrationError("features: the selection is empty")
    return tuple(dict.fromkeys(out))


def default_vary(features: Sequence[str]) -> tuple[str, ...]:
    """The coefficients the given features identify (module docstring, BENCH.md 9.2-9.3).

    Any main feature (``lateral.*`` or ``torsion.*``) -> k_lambda, c_theta, q; any ``bending.*`` feature ->
    additionally C_phi (and k_lambda, q).

    Parameters
    ----------
    features : sequence of str
        Feature names of :data:`FEATURE_NAMES` that enter the fit.
    """
    names: set[str] = set()
    for feat in features:
        group = feat.split(".")[0]
        if group in ("lateral", "torsion"):
            names.update(("k_lambda", "c_theta", "q"))
        elif group == "bending":
            names.update(("k_lambda", "C_phi", "q"))
    return tuple(n for n in _CALIBRATED_ORDER if n in names)


class CalibrationError(ShimmyError):
    """A calibration that cannot be set up (unknown parameter, no usable runs, bad bounds)."""


@dataclass(frozen=True)
class MeasuredFeatures:
    """Measured features of N runs with their standard uncertainties (BENCH.md section 5.3), arrays (N,).

    ``zeta``/``zeta_std`` are NaN where the measured peak is unresolved.
    """

    frequency_hz: np.ndarray
    frequency_std: np.ndarray
    amplitude: np.ndarray
    amplitude_std: np.ndarray
    zeta: np.ndarray
    zeta_std: np.ndarray
    resolved: np.ndarray

    @classmethod
    def from_features(cls, items: Sequence[Any]) -> MeasuredFeatures:
        """From ``items``, one per run: :class:`calibration.spectrum.Features` objects (or dicts with the same
        keys)."""
        def col(name: str) -> np.ndarray:
            out = []
            for it in items:
                v = it[name] if isinstance(it, Mapping) else getattr(it, name)
                out.append(np.nan if v is None else float(v))
            return np.asarray(out)

        resolved = np.asarray([bool(it["resolved"] if isinstance(it, Mapping) else it.resolved) for it in items])
        return cls(col("frequency_hz"), col("frequency_std"), col("amplitude"), col("amplitude_std"),
                   col("zeta"), col("zeta_std"), resolved)


    def to_channels(self) -> MeasuredChannels:
        """As one lateral channel per run without bending features."""
        n = self.frequency_hz.size
        nan = np.full(n, np.nan)
        return MeasuredChannels(("lateral",) * n, self.frequency_hz, self.frequency_std, self.amplitude,
                                self.amplitude_std, self.zeta, self.zeta_std, self.resolved,
                                nan, nan, nan, nan, nan, nan, np.zeros(n, dtype=bool))


@dataclass(frozen=True)
class MeasuredChannels:
    """Measured features of every channel of N runs, arrays (C,) in the order of
    :meth:`calibration.bench.BenchRuns.channel_table` (run order, then channel order).

    Attributes
    ----------
    role : tuple[str, ...]
        ``lateral`` or ``torsion`` per channel (must match the runs' channel table).
    frequency_hz, frequency_std : numpy.ndarray
        Main f_d and its uncertainty [Hz].
    amplitude, amplitude_std : numpy.ndarray
        Main A_d and its uncertainty [m/s].
    zeta, zeta_std : numpy.ndarray
        Main zeta_d and its uncertainty [-], NaN where unresolved.
    resolved : numpy.ndarray
        bool, the main peak is resolved.
    bending_frequency_hz, bending_frequency_std : numpy.ndarray
        f_b and u(f_b) [Hz]; NaN where unavailable (torsion channels, ``bending_unavailable``).
    bending_amplitude, bending_amplitude_std : numpy.ndarray
        A_b and u(A_b) [m/s].
    bending_zeta, bending_zeta_std : numpy.ndarray
        zeta_b and u(zeta_b) [-].
    bending_available : numpy.ndarray
        bool, the channel has bending features.
    correlation : numpy.ndarray or None
        (6 C, 6 C) correlation of the features' errors [-], slots in channel order then
        :data:`calibration.channels.FEATURE_SLOTS` order: the runs' jackknife correlations
        (:func:`calibration.channels.feature_correlation`) on the diagonal blocks, NaN where unknown (other
        runs are independent); the calibration's standard errors carry it (sandwich). None: every feature
        independent.
    reasons : tuple of dict or None
        Per channel, why a feature cannot be read: ``{slot: reason}`` with the slots of
        :data:`calibration.channels.FEATURE_SLOTS` (e.g. ``{"frequency": "edge: no valid peak"}``); only the
        slots that cannot be read appear. None: no reasons recorded (the calibration then words them from
        the values: missing value, missing uncertainty, unresolved peak).

    A feature that cannot be read (its value or its u not finite, an ``edge`` main peak, an unresolved
    peak's zeta, a bending peak that is unavailable) is left out of the fit on its own: the channel's other
    features and the run's other channels still count (:meth:`readable`).
    """

    role: tuple
    frequency_hz: np.ndarray
    frequency_std: np.ndarray
    amplitude: np.ndarray
    amplitude_std: np.ndarray
    zeta: np.ndarray
    zeta_std: np.ndarray
    resolved: np.ndarray
    bending_frequency_hz: np.ndarray
    bending_frequency_std: np.ndarray
    bending_amplitude: np.ndarray
    bending_amplitude_std: np.ndarray
    bending_zeta: np.ndarray
    bending_zeta_std: np.ndarray
    bending_available: np.ndarray
    correlation: np.ndarray | None = None
    reasons: tuple | None = None

    @property
    def size(self) -> int:
        """Number of channels C."""
        return len(self.role)

    def readable(self) -> np.ndarray:
        """(C, 6) bool: the feature slot (main f_d, A_d, zeta_d, bending f_b, A_b, zeta_b) has a finite value
        and a finite, positive uncertainty (amplitudes also > 0; zeta only for a resolved peak; bending only
        where available)."""
        def ok(value: np.ndarray, std: np.ndarray) -> np.ndarray:
            with np.errstate(invalid="ignore"):
                return np.isfinite(value) & np.isfinite(std) & (std > 0)

        with np.errstate(invalid="ignore"):
            pos_a = self.amplitude > 0
            pos_b = self.bending_amplitude > 0
        b = np.asarray(self.bending_available, dtype=bool)
        return np.stack([ok(self.frequency_hz, self.frequency_std),
                         ok(self.amplitude, self.amplitude_std) & pos_a,
                         ok(self.zeta, self.zeta_std) & np.asarray(self.resolved, dtype=bool),
                         b & ok(self.bending_frequency_hz, self.bending_frequency_std),
                         b & ok(self.bending_amplitude, self.bending_amplitude_std) & pos_b,
                         b & ok(self.bending_zeta, self.bending_zeta_std)], axis=1)

    def reason(self, c: int, slot: int) -> str:
        """Why feature slot ``slot`` (0-5, :data:`calibration.channels.FEATURE_SLOTS` order) of channel ``c``
        cannot be read, in words (the recorded reason, else one from the values)."""
        from calibration.channels import FEATURE_SLOTS

        recorded = (self.reasons[c] or {}).get(FEATURE_SLOTS[slot]) if self.reasons is not None else None
        if recorded:
            return str(recorded)
        if slot >= 3 and not self.bending_available[c]:
            return "bending peak unavailable"
        value, std = [(self.frequency_hz, self.frequency_std), (self.amplitude, self.amplitude_std),
                      (self.zeta, self.zeta_std), (self.bending_frequency_hz, self.bending_frequency_std),
                      (self.bending_amplitude, self.bending_amplitude_std),
                      (self.bending_zeta, self.bending_zeta_std)][slot]
        if slot == 2 and not self.resolved[c]:
            return _UNRESOLVED
        if not np.isfinite(value[c]):
            return "not measured"
        if slot in (1, 4) and not value[c] > 0:
            return "amplitude not positive"
        return "no uncertainty"

    @classmethod
    def from_features(cls, roles: Sequence[str], main: Sequence[Any],
                      bending: Sequence[Any | None] | None = None,
                      correlations: Sequence[Any | None] | None = None) -> MeasuredChannels:
        """From the channels' ``roles`` (``lateral``/``torsion``), their ``main`` features
        (:class:`calibration.spectrum.Features` or dicts), optionally their ``bending`` features
        (:class:`calibration.bending.BendingFeatures`, dicts, or None for none) and, optionally,
        ``correlations``: one per run in run order (:func:`calibration.channels.feature_correlation`,
        (6 c, 6 c) [-] for its c channels; None for the whole argument: independent)."""
        n = len(roles)
        if len(main) != n:
            raise CalibrationError(f"{len(main)} main feature sets for {n} channels")
        reasons: list[dict[str, str]] = [{} for _ in range(n)]
        items = []
        for i, it in enumerate(main):
            if it is None:          # a channel without main features: every main slot missing
                reasons[i].update({k: "no main features" for k in _COLUMNS})
                it = _NO_FEATURES
            flags = (it.get("flags") if isinstance(it, Mapping) else getattr(it, "flags", None)) or ()
            if "edge" in flags:     # no valid peak (calibration.spectrum.FLAGS): f_d, A_d are display values
                reasons[i].update({k: "edge: no valid peak" for k in _COLUMNS})
                it = {**_NO_FEATURES, "frequency_hz": _get(it, "frequency_hz"), "amplitude": _get(it, "amplitude")}
            elif not (it.get("resolved") if isinstance(it, Mapping) else getattr(it, "resolved", False)):
                reasons[i].setdefault("zeta", _UNRESOLVED)
            items.append(it)
        m = MeasuredFeatures.from_features(items)
        cols = {k: np.full(n, np.nan) for k in ("f", "fs", "a", "as", "z", "zs")}
        ok = np.zeros(n, dtype=bool)
        for i, b in enumerate(bending or [None] * n):
            if b is None:
                if roles[i] == "lateral":
                    reasons[i].update({f"bending.{k}": "bending features not computed" for k in _COLUMNS})
                continue
            get = (lambda key, b=b: b.get(key)) if isinstance(b, Mapping) else (lambda key, b=b: getattr(b, key))
            if not get("available"):
                why = get("reason")
                reasons[i].update({f"bending.{k}": f"bending peak unavailable{': ' + str(why) if why else ''}"
                                   for k in _COLUMNS})
                continue
            ok[i] = True
            for k, key in (("f", "frequency_hz"), ("fs", "frequency_std"), ("a", "amplitude"),
                           ("as", "amplitude_std"), ("z", "zeta"), ("zs", "zeta_std")):
                v = get(key)
                cols[k][i] = np.nan if v is None else float(v)
        corr = None
        if correlations is not None:
            corr = np.full((6 * n, 6 * n), np.nan)
            at = 0
            for R in correlations:
                if R is None:
                    raise CalibrationError("a correlation of None inside correlations: give None for all runs, "
                                           "or a (6 c, 6 c) matrix (NaN where unknown) for every run")
                R = np.asarray(R, dtype=float)
                k = R.shape[0]
                if R.shape != (k, k) or k % 6 or at + k > 6 * n:
                    raise CalibrationError(f"correlation of shape {R.shape} does not fit the {n} channels")
                corr[at:at + k, at:at + k] = R
                at += k
            if at != 6 * n:
                raise CalibrationError(f"the correlations cover {at // 6} channels, not {n}")
        return cls(tuple(roles), m.frequency_hz, m.frequency_std, m.amplitude, m.amplitude_std, m.zeta,
                   m.zeta_std, m.resolved, cols["f"], cols["fs"], cols["a"], cols["as"], cols["z"], cols["zs"], ok,
                   corr, tuple(reasons))

    def present(self) -> tuple[str, ...]:
        """The feature names these measurements can contribute: those that some channel can read
        (:meth:`readable`), in :data:`FEATURE_NAMES` order."""
        have = self.readable()
        out = []
        for name in FEATURE_NAMES:
            group, feat = name.split(".")
            j = _COLUMNS.index(feat)
            if group == "bending":
                rows = np.array([r == "lateral" for r in self.role], dtype=bool)
                j += 3
            else:
                rows = np.array([r == group for r in self.role], dtype=bool)
            if np.any(rows & have[:, j]):
                out.append(name)
        return tuple(out)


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


_COLUMNS = ("frequency", "amplitude", "zeta")
#: The reason an unresolved peak (a tone: a limit cycle) has no zeta_d (BENCH.md 5.2 step 3).
_UNRESOLVED = "unresolved peak (a tone): no zeta_d"
#: Main features of a channel that has none (every value missing).
_NO_FEATURES = {"frequency_hz": None, "frequency_std": None, "amplitude": None, "amplitude_std": None,
                "zeta": None, "zeta_std": None, "resolved": False}


def _get(item: Any, key: str) -> Any:
    return item.get(key) if isinstance(item, Mapping) else getattr(item, key)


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
            out.append({"run": _clean(self.runs.ids[k] if k < len(self.runs.ids) else k), "channel": _clean(label),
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
        return _clean(d)

    def log_covariance(self) -> np.ndarray | None:
        """Covariance of the fitted internal parameters (ln theta for positive ones), order of :attr:`parameters`."""
        return None if self.covariance is None else np.asarray(self.covariance, dtype=float)

    def values(self) -> dict[str, float]:
        """Fitted values by name, plus the fixed ones."""
        out = dict(self.fixed)
        out.update({k: v.value for k, v in self.parameters.items()})
        return out


def _clean(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _clean(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_clean(v) for v in x]
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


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
            f"read" + (f" ({_left_out_words(left_out)})" if left_out else ""))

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
    ident["correlation"] = _correlation_note(problem)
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

    residuals = _residual_rows(problem, final)

    fit_stats = chi_square_statistics(float(out.chisqr), J, R)
    warnings = _warnings(out, estimates, correlation, ident, fit_stats)
    if left_out:
        warnings.append(f"{len(left_out)} of {len(left_out) + n_res} selected features could not be read and were "
                        f"left out (each alone; the channels' other features were used): "
                        f"{_left_out_words(left_out)}")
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


#: Two-sided probability outside which chi^2 is reported as improbable [-].
CHI2_RANGE = 0.95


def chi_square_statistics(chisqr: float, J: np.ndarray, R: np.ndarray | None = None) -> dict:
    """How probable a fit's chi^2 is, for independent features and with their correlation.

    With n residuals r = (measured - predicted)/u and p fitted parameters, chi^2 = sum r^2. If every u is
    right and the features are independent, chi^2 ~ chi^2_(n - p): the fit's dof. The features of one run
    are correlated (correlation R, :meth:`_Problem.correlation_of`); the fit still weighs each by 1/u, so
    chi^2 = r^T P r with the residual projector P = I - J (J^T J)^-1 J^T and r ~ N(0, R): a weighted sum of
    chi^2_1 with the eigenvalues of A = P R P. Its mean is tr A (= n - p when R = I) and its variance
    2 tr A^2, larger than 2 (n - p) when features move together. It is approximated by c chi^2_nu
    (Satterthwaite) with c = tr A^2 / tr A and the effective dof nu = (tr A)^2 / tr A^2: the number of
    independent pieces of information the residuals carry.

    Parameters
    ----------
    chisqr : float
        chi^2 of the fit [-].
    J : numpy.ndarray
        (n, p) weighted Jacobian d r / d x at the optimum [-].
    R : numpy.ndarray, optional
        (n, n) correlation of the residuals [-]; None: independent.

    Returns
    -------
    dict
        ``chisqr``, ``n``, ``dof`` (n - p), ``redchi`` (chi^2 / dof), ``p_value`` (P(chi^2_dof >= chi^2)),
        ``redchi_range`` (the central :data:`CHI2_RANGE` range of chi^2_red under chi^2_dof), and with the
        correlation: ``effective_dof`` (nu), ``scale`` (c), ``p_value_correlated``,
        ``redchi_range_correlated`` (both equal to the independent ones when R is None or the identity),
        ``correlated`` (bool), ``improbable`` (``high``, ``low`` or None, from the correlated range) and
        ``statement`` (in words).
    """
    n, p = J.shape
    dof = n - p
    tail = (1.0 - CHI2_RANGE) / 2.0
    out: dict[str, Any] = {"chisqr": float(chisqr), "n": int(n), "dof": int(dof),
                           "redchi": float(chisqr / dof) if dof > 0 else math.nan}
    if dof <= 0 or not math.isfinite(chisqr):
        out.update(p_value=None, redchi_range=None, effective_dof=None, scale=None, p_value_correlated=None,
                   redchi_range_correlated=None, correlated=R is not None, improbable=None,
                   statement="chi^2 has no degrees of freedom left: its probability is undefined")
        return out
    out["p_value"] = float(stats.chi2.sf(chisqr, dof))
    out["redchi_range"] = [float(stats.chi2.ppf(tail, dof) / dof), float(stats.chi2.isf(tail, dof) / dof)]
    correlated = R is not None and not np.allclose(R, np.eye(n))
    if correlated:
        Q, _ = np.linalg.qr(J)
        PR = R - Q @ (Q.T @ R)                     # P R
        A = PR - (PR @ Q) @ Q.T                    # P R P
        tr, tr2 = float(np.trace(A)), float(np.sum(A * A))
        c, nu = tr2 / tr, tr * tr / tr2
    else:
        c, nu = 1.0, float(dof)
    out.update(effective_dof=float(nu), scale=float(c), correlated=bool(correlated),
               p_value_correlated=float(stats.chi2.sf(chisqr / c, nu)),
               redchi_range_correlated=[float(c * stats.chi2.ppf(tail, nu) / dof),
                                        float(c * stats.chi2.isf(tail, nu) / dof)])
    lo, hi = out["redchi_range_correlated"]
    red = out["redchi"]
    out["improbable"] = "high" if red > hi else "low" if red < lo else None
    pct = f"{100 * CHI2_RANGE:g} %"
    if correlated:
        words = (f"reduced chi-square {red:.3g} with {dof} dof ({n} residuals - {p} parameters). The features of "
                 f"a run are correlated, so chi^2 is distributed about as {c:.2g} chi^2 with {nu:.0f} effective "
                 f"dof (the independent information in the {n} residuals): its {pct} range is "
                 f"{lo:.2f}-{hi:.2f}, P(chi^2 this large) = {out['p_value_correlated']:.2g} (taken as independent: "
                 f"{out['redchi_range'][0]:.2f}-{out['redchi_range'][1]:.2f}, p = {out['p_value']:.2g})")
    else:
        words = (f"reduced chi-square {red:.3g} with {dof} dof ({n} residuals - {p} parameters, taken as "
                 f"independent): its {pct} range is {lo:.2f}-{hi:.2f}, P(chi^2 this large) = {out['p_value']:.2g}")
    out["statement"] = words
    return out


def _left_out_words(left_out: Sequence[Mapping[str, Any]], most: int = 8) -> str:
    """The left-out features in words, grouped by reason and channel: "lateral.frequency, lateral.amplitude
    of run 3 channel 1 (edge: no valid peak); ..." (at most ``most`` groups, then a count)."""
    groups: dict[tuple, list[str]] = {}
    for e in left_out:
        groups.setdefault((e["reason"], e["run"], e["channel"]), []).append(e["feature"])
    words = [f"{', '.join(feats)} of run {run} channel {chan} ({reason})"
             for (reason, run, chan), feats in groups.items()]
    more = len(words) - most
    return "; ".join(words[:most]) + (f"; and {more} more channels" if more > 0 else "")


def _residual_rows(problem: _Problem, final: PredictedChannels) -> list[dict]:
    """Per run: the first lateral channel's main residuals under the legacy keys (``frequency``,
    ``amplitude``, ``zeta``, ``predicted``), and ``channels``: every channel's per-feature residuals and
    predictions."""
    runs = problem.runs
    blocks = problem.residual_blocks(final)
    mask = problem.mask()
    names = problem.column_names()
    table = final.table
    rows = []
    for k in range(runs.size):
        cs = np.flatnonzero(table.run == k)
        row: dict[str, Any] = {"run": runs.ids[k] if k < len(runs.ids) else k,
                               "strut_outer_length": float(runs.strut_outer_length[k]),
                               "speed": float(runs.speed[k]), "stable": bool(final.stable[cs[0]]) if cs.size else None}
        lateral = [c for c in cs if table.role[c] == "lateral"]
        first = lateral[0] if lateral else None
        for j, feat in enumerate(FEATURES):
            row[feat] = float(blocks[first, j]) if first is not None and mask[first, j] else None
        if first is not None:
            row["predicted"] = {"frequency_hz": float(final.frequency_hz[first]),
                                "amplitude": float(final.amplitude[first]), "zeta": float(final.zeta[first])}
        chans = []
        for c in cs:
            res = {str(names[c, j]): float(blocks[c, j]) for j in range(6) if mask[c, j]}
            pred = {"frequency_hz": float(final.frequency_hz[c]), "amplitude": float(final.amplitude[c]),
                    "zeta": float(final.zeta[c])}
            if table.role[c] == "lateral":
                pred.update({"bending_frequency_hz": float(final.bending_frequency_hz[c]),
                             "bending_amplitude": float(final.bending_amplitude[c]),
                             "bending_zeta": float(final.bending_zeta[c])})
            chans.append({"channel": table.labels[c], "role": table.role[c], "position": float(table.position[c]),
                          "residuals": res, "predicted": pred})
        row["channels"] = chans
        rows.append(row)
    return rows


def _correlation_note(problem: _Problem) -> str:
    """How the standard errors treat the features: with their runs' correlation (sandwich), or independent."""
    R = problem.correlation_of()
    if R is None or np.allclose(R, np.eye(R.shape[0])):
        return ("every feature weighed by 1/u and taken as independent: the runs carry no feature correlation "
                "(stored before it was measured, or measured without uncertainties)")
    keep = problem.mask()
    runs = problem.runs.channel_table().run
    slot_run = np.repeat(runs, 6).reshape(keep.shape)[keep]
    off = np.abs(R - np.diag(np.diag(R))) > 0
    with_corr = len({int(slot_run[i]) for i, j in zip(*np.nonzero(off), strict=True)})
    return (f"each feature weighed by 1/u; the standard errors carry the features' correlation within each run "
            f"(sandwich estimator; jackknife correlation of {with_corr} of {problem.runs.size} runs, shrunk by "
            f"{CORRELATION_SHRINKAGE:g} towards independence; the other runs independent)")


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
    _, s, vt = np.linalg.svd(J, full_matrices=False)
    names = list(problem.names)
    # the SE along each direction v_i: 1/s_i, or with the features' correlation R the sandwich's
    # sqrt(v_i^T (J^T J)^-1 J^T R J (J^T J)^-1 v_i) = sqrt(u_i^T R u_i) / s_i (u_i the left singular vector)
    R = problem.correlation_of()
    if R is not None and np.all(s > 0):
        U = J @ vt.T / s
        dir_se = np.sqrt(np.maximum(np.einsum("ki,kl,li->i", U, R, U), 0.0)) / s
    else:
        dir_se = np.array([1.0 / si if si > 0 else math.inf for si in s])
    words = []
    for i in range(s.size):
        v = vt[i] * np.sign(vt[i][np.argmax(np.abs(vt[i]))])
        terms = [f"{n}^{c:+.2f}" if _is_positive(n) else f"{c:+.2f} {n}" for n, c in zip(names, v, strict=True)
                 if abs(c) >= 0.05]
        se = float(dir_se[i])
        combo = " * ".join(terms) if terms else "(none)"
        if se < 0.1:
            verdict = f"well determined (about {100 * se:.2g} % in this direction)"
        elif se < 1.0:
            verdict = f"weakly determined (about {100 * se:.0f} % in this direction)"
        else:
            verdict = "NOT determined by these features"
        words.append(f"{combo}: {verdict}")
    pinned, pin_words = _pinning(J, problem.labels(), names, problem)
    out = {"parameters": names, "singular_values": s.tolist(), "vectors": vt.tolist(),
           "direction_stderr": [float(v) if math.isfinite(v) else None for v in dir_se], "summary": words,
           "features": sorted(set(problem.labels()), key=FEATURE_NAMES.index), "pinned_by": pinned,
           "pinning": pin_words}
    return (out, J) if return_jacobian else out


#: A feature "pins" a coefficient if leaving it out raises the coefficient's standard error by this factor.
PIN_FACTOR = 1.25


def _stderrs(J: np.ndarray, R: np.ndarray | None = None) -> np.ndarray:
    """Linearised SEs sqrt(diag((J^T J)^-1)) [internal units], inf where the curvature is singular; with the
    residuals' correlation ``R``, of the sandwich (J^T J)^-1 J^T R J (J^T J)^-1."""
    p = J.shape[1]
    if J.shape[0] == 0:
        return np.full(p, np.inf)
    jtj = J.T @ J
    if R is not None and np.linalg.cond(jtj) <= 1e14:
        inv = np.linalg.inv(jtj)
        return np.sqrt(np.maximum(np.diag(inv @ (J.T @ R @ J) @ inv), 0.0))
    if np.linalg.cond(jtj) > 1e14:
        # per-parameter: a direction the data do not see makes every parameter in it undetermined
        w, V = np.linalg.eigh(jtj)
        big = w > w.max() * 1e-14
        inv = (V[:, big] / w[big]) @ V[:, big].T
        se = np.sqrt(np.maximum(np.diag(inv), 0.0))
        null = np.abs(V[:, ~big]).max(axis=1) if (~big).any() else np.zeros(p)
        return np.where(null > 1e-3, np.inf, se)
    return np.sqrt(np.maximum(np.diag(np.linalg.inv(jtj)), 0.0))


def _pinning(J: np.ndarray, labels: Sequence[str], names: Sequence[str], problem: _Problem | None = None
             ) -> tuple[dict, list[str]]:
    """Which feature pins which coefficient: for each feature kind, the SEs without its residuals (with the
    problem's feature correlation, sandwich SEs).

    Returns ``pinned_by`` {coefficient: [{feature, stderr_without}, ...]} (features whose removal raises the
    SE by >= :data:`PIN_FACTOR`, strongest first) and one sentence per coefficient.
    """
    labels = np.asarray(list(labels), dtype=object)
    kinds = [f for f in FEATURE_NAMES if f in set(labels)]
    R = problem.correlation_of() if problem is not None else None
    full = _stderrs(J, R)
    without = {k: _stderrs(J[labels != k], None if R is None else R[np.ix_(labels != k, labels != k)])
               for k in kinds}
    pinned: dict[str, list[dict]] = {}
    words: list[str] = []

    def pct(v: float) -> str:
        return "not determined" if not math.isfinite(v) or v >= 1.0 else f"{100 * v:.2g} %"

    for i, name in enumerate(names):
        rows = []
        for k in kinds:
            se = float(without[k][i])
            if not math.isfinite(full[i]) or se >= PIN_FACTOR * full[i]:
                rows.append({"feature": k, "stderr_without": se if math.isfinite(se) else None})
        rows.sort(key=lambda r: -(r["stderr_without"] if r["stderr_without"] is not None else math.inf))
        pinned[name] = rows
        unit = "relative" if _is_positive(name) else "absolute"
        if not math.isfinite(full[i]) or full[i] >= 1.0:
            words.append(f"{name}: NOT determined by the features used ({', '.join(kinds)})")
        elif not rows:
            words.append(f"{name}: SE {pct(full[i])} ({unit}), shared by several features (no single one is "
                         "indispensable)")
        else:
            parts = [f"{r['feature']} [{FEATURE_ROLE[r['feature']]}] (without it: "
                     f"{pct(r['stderr_without'] if r['stderr_without'] is not None else math.inf)})"
                     for r in rows[:3]]
            words.append(f"{name}: SE {pct(full[i])} ({unit}), pinned by " + "; ".join(parts))
    return pinned, words


def _warnings(out: lmfit.minimizer.MinimizerResult, est: Mapping[str, ParameterEstimate],
              corr: Mapping[str, Mapping[str, float]], ident: dict, fit_stats: Mapping[str, Any] | None = None
              ) -> list[str]:
    w: list[str] = []
    if not out.success:
        w.append(f"the optimiser did not report convergence: {out.message}")
    for name, e in est.items():
        span = math.log(e.upper / e.lower) if e.log else (e.upper - e.lower)
        pos = math.log(e.value / e.lower) if e.log else e.value - e.lower
        if span > 0 and (pos < 1e-3 * span or pos > (1 - 1e-3) * span):
            w.append(f"{name} = {e.value:.4g} is at its bound ({e.lower:.4g}, {e.upper:.4g}): the data push it out")
        if e.stderr is None:
            w.append(f"{name}: standard error unavailable (singular or ill-conditioned curvature)")
    seen = set()
    for a, row in corr.items():
        for b, c in row.items():
            if a != b and (b, a) not in seen and np.isfinite(c) and abs(c) > 0.95:
                w.append(f"{a} and {b} are strongly correlated ({c:+.3f}): the data determine a combination, "
                         "not each one")
            seen.add((a, b))
    if fit_stats is not None and fit_stats.get("improbable") == "high":
        w.append(f"improbably large chi-square, beyond its {100 * CHI2_RANGE:g} % range: {fit_stats['statement']}. "
                 "The model does not explain the data within their uncertainties (uncertainties too small, or a "
                 "model-form bias): the standard errors are too small by about sqrt(reduced chi-square)")
    elif fit_stats is not None and fit_stats.get("improbable") == "low":
        w.append(f"improbably small chi-square, beyond its {100 * CHI2_RANGE:g} % range: {fit_stats['statement']}. "
                 "The uncertainties look overestimated: the standard errors are conservative")
    for sentence, s in zip(ident["summary"], ident["singular_values"], strict=True):
        if s < 1.0:
            w.append(f"not identifiable: {sentence}")
    return w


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

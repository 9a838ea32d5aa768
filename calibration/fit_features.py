"""The features a calibration fits: their names and groups, the selection, the default vary set, and the measured
values with their uncertainties (BENCH.md sections 5.3, 9.2-9.3).

A channel contributes up to six features (module docstring of :mod:`calibration.fit`): the main f_d, A_d, zeta_d
of a lateral or torsion channel and the bending-peak f_b, A_b, zeta_b of a lateral one.
:class:`MeasuredChannels` holds them for every channel of the runs, :class:`MeasuredFeatures` for one lateral
channel per run. Everything here is re-exported by :mod:`calibration.fit`.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.errors import ShimmyError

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


_COLUMNS = ("frequency", "amplitude", "zeta")
#: The reason an unresolved peak (a tone: a limit cycle) has no zeta_d (BENCH.md 5.2 step 3).
_UNRESOLVED = "unresolved peak (a tone): no zeta_d"
#: Main features of a channel that has none (every value missing).
_NO_FEATURES = {"frequency_hz": None, "frequency_std": None, "amplitude": None, "amplitude_std": None,
                "zeta": None, "zeta_std": None, "resolved": False}


def _get(item: Any, key: str) -> Any:
    return item.get(key) if isinstance(item, Mapping) else getattr(item, key)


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
        """From ``items``, one per run: :class:`calibration.features.Features` objects (or dicts with the same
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
        :data:`calibration.features.FEATURE_SLOTS` order: the runs' jackknife correlations
        (:func:`calibration.features.feature_correlation`) on the diagonal blocks, NaN where unknown (other
        runs are independent); the calibration's standard errors carry it (sandwich). None: every feature
        independent.
    reasons : tuple of dict or None
        Per channel, why a feature cannot be read: ``{slot: reason}`` with the slots of
        :data:`calibration.features.FEATURE_SLOTS` (e.g. ``{"frequency": "edge: no valid peak"}``); only the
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
        """Why feature slot ``slot`` (0-5, :data:`calibration.features.FEATURE_SLOTS` order) of channel ``c``
        cannot be read, in words (the recorded reason, else one from the values)."""
        from calibration.features import FEATURE_SLOTS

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
        (:class:`calibration.features.Features` or dicts), optionally their ``bending`` features
        (:class:`calibration.features.BendingFeatures`, dicts, or None for none) and, optionally,
        ``correlations``: one per run in run order (:func:`calibration.features.feature_correlation`,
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
            if "edge" in flags:     # no valid peak (calibration.features.FLAGS): f_d, A_d are display values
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

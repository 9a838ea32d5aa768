"""Uncertainty band of a stability boundary: where a stability map's boundary lies under a calibration's spread.

For a calibration (fitted coefficients with covariance or posterior samples) and a map box (x, y), the
stability boundaries along x -- the critical speeds when x is the speed -- are found at every y of the grid,
for the point estimate and for parameter samples (:func:`calibration.predict.parameter_samples`), by linear
interpolation of the least damping ratio's sign changes along x on the grid of
:func:`calibration.maps.stability_map` (no Hopf continuation per sample: one batched modal grid each). The
band of each boundary is the samples' 2.5-97.5 % envelope and their mean +- 1 standard deviation, per y.

The calibrated coefficients enter the model as in :func:`calibration.bench.bench_parameters` (BENCH.md
section 4): ``c_theta`` as C_theta with C_sh = 0, ``q`` (a disturbance level) not at all, any other name as a
gear-file override.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.bench import calibrated_overrides
from calibration.fit import CalibrationResult
from calibration.gear import Gear
from calibration.maps import StabilityMap, stability_map
from calibration.parameters import canonical_parameter
from calibration.predict import parameter_samples

__all__ = ["BoundaryBand", "crossings_along_x", "boundary_band", "calibrated_overrides", "map_overrides",
           "sample_values"]


def map_overrides(theta: Mapping[str, Any], x: tuple[str, float, float], y: tuple[str, float, float]
                  ) -> dict[str, Any]:
    """:func:`calibrated_overrides` of ``theta`` without the map's axis parameters ``x`` and ``y``, each
    (name, lo [SI unit], hi [SI unit]): an axis wins."""
    axes = {canonical_parameter(x[0]), canonical_parameter(y[0])}
    return {k: v for k, v in calibrated_overrides(theta).items() if k not in axes}


def sample_values(cal: CalibrationResult, n: int, seed: int = 0) -> list[dict[str, float]]:
    """``n`` coefficient sets drawn from the calibration ``cal`` (posterior samples, else its linearised
    Gaussian in the fitted, partly logarithmic, coordinates; random ``seed``), each with the fixed values
    too [SI units]."""
    names = list(cal.parameters)
    X = parameter_samples(cal, n, seed)
    out = []
    for row in X:
        theta = dict(cal.fixed)
        for name, v in zip(names, row, strict=True):
            theta[name] = float(math.exp(v)) if cal.parameters[name].log else float(v)
        out.append(theta)
    return out


def crossings_along_x(x: np.ndarray, least_damping: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
    """The stability boundaries along x on each grid row.

    Parameters
    ----------
    x : numpy.ndarray
        (nx,) grid values along x [unit of x].
    least_damping : numpy.ndarray
        (ny, nx) least damping ratio [-] (negative: unstable).

    Returns
    -------
    list of (numpy.ndarray, numpy.ndarray)
        Per row: the x of every sign change of the least damping ratio, by linear interpolation between
        the grid nodes [unit of x], in increasing x, and their directions (+1 stable -> unstable with
        growing x, -1 the reverse).
    """
    z = np.asarray(least_damping, dtype=float)
    if z.shape[0] == 0:
        return []
    x = np.asarray(x)
    ok = np.isfinite(z)
    s = np.where(z >= 0.0, 1, -1)
    rows, flips = np.nonzero((s[:, :-1] != s[:, 1:]) & ok[:, :-1] & ok[:, 1:])  # all rows at once, row-major
    z0, z1 = z[rows, flips], z[rows, flips + 1]
    t = np.where(z0 != z1, z0 / np.where(z0 != z1, z0 - z1, 1.0), 0.5)
    pos = x[flips] + t * (x[flips + 1] - x[flips])
    dirs = np.where(z0 >= 0.0, 1, -1)
    cut = np.searchsorted(rows, np.arange(1, z.shape[0]))
    return list(zip(np.split(pos, cut), np.split(dirs, cut), strict=True))


@dataclass(frozen=True)
class BoundaryBand:
    """The stability boundaries along x, per y: point estimate and spread over parameter samples.

    Boundary ``k`` of row ``i`` is the k-th sign change along x of the least damping ratio at the calibrated
    values; for each parameter sample, the sign change of the same direction nearest to it (within a
    quarter of the x range) is its value under that sample.

    Attributes
    ----------
    x_name, y_name : str
        Canonical axis names (e.g. ``speed``, ``strut_outer_length``).
    y : numpy.ndarray
        (ny,) grid values along y [unit of y].
    estimate : numpy.ndarray
        (K, ny) boundary k at the calibrated values [unit of x] (NaN: row i has fewer than k + 1 boundaries).
    direction : numpy.ndarray
        (K, ny) +1 stable -> unstable with growing x, -1 the reverse, 0 none.
    lo, hi : numpy.ndarray
        (K, ny) 2.5 % and 97.5 % quantiles over the samples [unit of x].
    mean, std : numpy.ndarray
        (K, ny) their mean and standard deviation [unit of x].
    n : numpy.ndarray
        (K, ny) samples with a matching boundary [-].
    samples : int
        Parameter samples drawn [-].
    """

    x_name: str
    y_name: str
    y: np.ndarray
    estimate: np.ndarray
    direction: np.ndarray
    lo: np.ndarray
    hi: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    n: np.ndarray
    samples: int

    @property
    def count(self) -> int:
        """Number of boundaries K (the most on one row) [-]."""
        return int(self.estimate.shape[0])

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python JSON shape (NaN -> None)."""
        def clean(a: np.ndarray) -> list:
            v = np.asarray(a, dtype=float)
            out = v.tolist()
            for i in np.flatnonzero(~np.isfinite(v)):
                out[i] = None
            return out

        return {
            "along": self.x_name, "across": self.y_name, "y": clean(self.y), "samples": int(self.samples),
            "interval": "2.5-97.5 % of the samples (lo, hi); mean +- std",
            "method": "sign changes of the least damping ratio along x on the map grid, linearly interpolated, "
                      "at the calibrated values and for each parameter sample",
            "boundaries": [{"index": k, "estimate": clean(self.estimate[k]),
                            "direction": self.direction[k].astype(int).tolist(), "lo": clean(self.lo[k]),
                            "hi": clean(self.hi[k]), "mean": clean(self.mean[k]), "std": clean(self.std[k]),
                            "n": self.n[k].astype(int).tolist()} for k in range(self.count)],
        }


def boundary_band(gear: Gear, cal: CalibrationResult, x: tuple[str, float, float], y: tuple[str, float, float], *,
                  nx: int = 61, ny: int = 61, n_samples: int = 24, seed: int = 0,
                  estimate: StabilityMap | None = None, **conditions: Any) -> BoundaryBand:
    """Band of the stability boundaries along ``x`` at each ``y`` under the calibration's uncertainty.

    Parameters
    ----------
    gear : Gear
        The calibrated gear.
    cal : CalibrationResult
        The calibration (its variant, values and covariance / posterior samples).
    x, y : (name, lo, hi)
        Map axes [SI units] (:func:`calibration.hopf.canonical_parameter` names).
    nx, ny : int
        Grid nodes per axis.
    n_samples : int
        Parameter samples [-]; 0 gives the estimate only.
    seed : int
        Seed of the sampling (same inputs -> same band).
    estimate : StabilityMap, optional
        The map at the calibrated values on this grid (:func:`calibration.maps.stability_map` of the same box,
        ``nx`` x ``ny``, variant, conditions and :func:`map_overrides` of ``cal.values()``, with or without
        curves), used instead of computing it again; a map of another grid is ignored.
    **conditions
        Fixed conditions [SI units] (not the calibrated coefficients: they come from ``cal``).

    Returns
    -------
    BoundaryBand
    """
    m0 = estimate
    same_box = m0 is not None and m0.least_damping.shape == (ny, nx) and m0.variant == (cal.variant or gear.variant) \
        and m0.names == (canonical_parameter(x[0]), canonical_parameter(y[0])) \
        and (m0.x[0], m0.x[-1], m0.y[0], m0.y[-1]) == (float(x[1]), float(x[2]), float(y[1]), float(y[2]))
    if not same_box:
        m0 = stability_map(gear, x, y, nx=nx, ny=ny, curves=False, variant=cal.variant,
                           **conditions, **map_overrides(cal.values(), x, y))
    est = crossings_along_x(m0.x, m0.least_damping)
    K = max((len(p) for p, _ in est), default=0)
    E = np.full((K, ny), np.nan)
    D = np.zeros((K, ny), dtype=int)
    for i, (pos, dirs) in enumerate(est):
        E[:len(pos), i] = pos
        D[:len(pos), i] = dirs
    thetas = sample_values(cal, n_samples, seed) if n_samples > 0 and K else []
    S = np.full((len(thetas), K, ny), np.nan)
    tol = 0.25 * abs(float(x[2]) - float(x[1]))
    for s_idx, theta in enumerate(thetas):
        m = stability_map(gear, x, y, nx=nx, ny=ny, curves=False, variant=cal.variant,
                          **conditions, **map_overrides(theta, x, y))
        for i, (pos, dirs) in enumerate(crossings_along_x(m.x, m.least_damping)):
            for k in range(K):
                if not np.isfinite(E[k, i]):
                    continue
                same = pos[dirs == D[k, i]]
                if same.size:
                    v = same[np.argmin(np.abs(same - E[k, i]))]
                    if abs(v - E[k, i]) <= tol:
                        S[s_idx, k, i] = v
    finite = np.isfinite(S)
    n = finite.sum(axis=0) if thetas else np.zeros((K, ny), dtype=int)
    lo, hi, mean, std = (np.full((K, ny), np.nan) for _ in range(4))
    for k in range(K):
        for i in range(ny):
            v = S[finite[:, k, i], k, i] if thetas else np.empty(0)
            if v.size:
                lo[k, i], hi[k, i] = np.percentile(v, [2.5, 97.5])
                mean[k, i] = float(np.mean(v))
                std[k, i] = float(np.std(v, ddof=1)) if v.size > 1 else 0.0
    return BoundaryBand(m0.names[0], m0.names[1], m0.y, E, D, lo, hi, mean, std, n, len(thetas))

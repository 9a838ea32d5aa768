"""Stability maps over a grid of any two parameters, with the Hopf curves of the same box.

A map classifies straight rolling at every grid node (MODEL.md section 7, via
:meth:`calibration.stability.Modes.unstable_label`): 0 stable, 1 torsional shimmy, 2 lateral shimmy,
3 both (a mode is torsional when its torsional kinetic-energy fraction exceeds 0.5), records the
least-damped damping ratio, and carries the Hopf curves and double-Hopf points of
:func:`calibration.hopf.hopf_curves` for the same box. Everything serialises to JSON.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from calibration.gear import Gear
from calibration.hopf import HopfDiagram, HopfError, ParameterPlane, hopf_curves
from calibration.model import ModelParameters, model_parameters
from calibration.parameters import condition_kwargs, parameter_unit
from calibration.stability import modes

__all__ = ["CLASSES", "StabilityMap", "classify", "stability_map"]

#: Class codes of :attr:`StabilityMap.classification`.
CLASSES: dict[int, str] = {0: "stable", 1: "torsional shimmy", 2: "lateral shimmy", 3: "both"}


@dataclass(frozen=True, eq=False)
class StabilityMap:
    """Stability classification of straight rolling over a grid of two parameters.

    Attributes
    ----------
    names : tuple[str, str]
        Canonical x and y parameter names.
    x, y : numpy.ndarray
        Grid values (nx,), (ny,) [SI units of the parameters].
    classification : numpy.ndarray
        (ny, nx) int8: 0 stable, 1 torsional shimmy, 2 lateral shimmy, 3 both (:data:`CLASSES`).
    least_damping : numpy.ndarray
        (ny, nx) smallest damping ratio -Re(lambda)/|lambda| over the shimmy pairs [-] (< 0 unstable).
    least_damped_frequency_hz : numpy.ndarray
        (ny, nx) frequency of that pair [Hz].
    diagram : HopfDiagram or None
        Hopf curves and double-Hopf points of the box.
    gear, variant : str
    fixed : dict
        Fixed conditions and overrides [SI units].
    """

    names: tuple[str, str]
    x: np.ndarray
    y: np.ndarray
    classification: np.ndarray
    least_damping: np.ndarray
    least_damped_frequency_hz: np.ndarray
    diagram: HopfDiagram | None
    gear: str
    variant: str
    fixed: dict

    def fraction(self, cls: int = 0) -> float:
        """Share of the grid nodes in class ``cls`` (default stable) [-]."""
        return float(np.mean(self.classification == cls))

    def area(self, cls: int = 0) -> float:
        """Area of class ``cls`` [unit x times unit y], by the cell-centred (midpoint) rule on the grid."""
        wx = _cell_widths(self.x)
        wy = _cell_widths(self.y)
        return float(np.sum((self.classification == cls) * wy[:, None] * wx[None, :]))

    def to_dict(self) -> dict[str, Any]:
        """Plain-Python JSON shape (no NaN)."""
        out = {
            "gear": self.gear, "variant": self.variant,
            "x": {"name": self.names[0], "unit": parameter_unit(self.names[0]), "values": self.x.tolist()},
            "y": {"name": self.names[1], "unit": parameter_unit(self.names[1]), "values": self.y.tolist()},
            "fixed": {k: float(v) for k, v in self.fixed.items()},
            "classes": {str(k): v for k, v in CLASSES.items()},
            "classification": self.classification.tolist(),
            "least_damping_ratio": _nan_to_none(self.least_damping),
            "least_damped_frequency_hz": _nan_to_none(self.least_damped_frequency_hz),
            "fractions": {CLASSES[k]: self.fraction(k) for k in CLASSES},
        }
        if self.diagram is not None:
            d = self.diagram.to_dict()
            out["curves"] = d["curves"]
            out["double_hopf"] = d["double_hopf"]
            out["double_hopf_details"] = d["double_hopf_details"]
        else:
            out["curves"], out["double_hopf"], out["double_hopf_details"] = [], [], []
        return out


def _cell_widths(v: np.ndarray) -> np.ndarray:
    if len(v) == 1:
        return np.ones(1)
    edges = np.concatenate([[v[0]], 0.5 * (v[1:] + v[:-1]), [v[-1]]])
    return np.diff(edges)


def _nan_to_none(a: np.ndarray) -> list:
    """Nested lists of Python floats of the 2-D ``a``, None where not finite (one ``tolist``, then only the
    non-finite entries are visited)."""
    a = np.asarray(a, dtype=float)
    out = a.tolist()
    for i, j in zip(*np.nonzero(~np.isfinite(a)), strict=True):
        out[i][j] = None
    return out


def classify(gear: Gear, points: dict[str, Any], *, variant: str | None = None, **conditions: Any) -> np.ndarray:
    """Classification (0 stable, 1 torsional, 2 lateral, 3 both) at arbitrary points.

    Parameters
    ----------
    gear : Gear
    points : dict
        Parameter name -> array of values (broadcast together) [SI units], e.g.
        ``{"speed": [148, 200], "strut_outer_length": [1.6, 1.3]}``.
    variant : str, optional
    **conditions
        Fixed conditions and overrides [SI units].
    """
    kw = condition_kwargs(conditions)
    moving = condition_kwargs(points)
    clash = set(kw) & set(moving)
    if clash:
        raise HopfError(f"{', '.join(sorted(clash))}: given both as a point coordinate and as a fixed condition")
    kw.update(moving)
    return modes(model_parameters(gear, variant=variant, **kw)).unstable_label()


def stability_map(gear: Gear, x: tuple[str, float, float], y: tuple[str, float, float], *, nx: int = 201,
                  ny: int = 201, curves: bool = True, variant: str | None = None, max_step: float = 0.01,
                  scan: int | tuple[int, int] = 31, **conditions: Any) -> StabilityMap:
    """Stability map of a box of two parameters: classification, least damping, Hopf curves.

    Parameters
    ----------
    gear : Gear
        The gear.
    x, y : (name, lo, hi)
        The two parameters and their ranges [SI units] (see :func:`calibration.hopf.canonical_parameter`).
    nx, ny : int
        Grid nodes per axis (the classification is one batched :func:`calibration.stability.modes` call).
    curves : bool
        Also compute the Hopf curves and double-Hopf points (:func:`calibration.hopf.hopf_curves`).
    variant : str, optional
        Model variant; default the gear's.
    max_step : float
        Largest chord between consecutive curve points [-] (box units), as in
        :func:`calibration.hopf.hopf_curves`.
    scan : int or (int, int)
        Nodes per axis of the seeding scan of :func:`calibration.hopf.hopf_curves`.
    **conditions
        Fixed conditions and overrides [SI units].

    Returns
    -------
    StabilityMap
    """
    if nx < 2 or ny < 2:
        raise HopfError("nx, ny: expected at least 2 grid nodes per axis")
    plane = ParameterPlane(gear, [x, y], variant, conditions)
    sx = np.linspace(0.0, 1.0, nx)
    sy = np.linspace(0.0, 1.0, ny)
    SX, SY = np.meshgrid(sx, sy)
    rows = plane.rows(np.column_stack([SX.ravel(), SY.ravel()]), count=False)  # the plane's count: the curves'
    m = modes(ModelParameters(rows, (rows.shape[0],), plane.variant, gear.name))
    cls = m.unstable_label().reshape(ny, nx)
    zeta = np.where(np.isnan(m.damping_ratio), np.inf, m.damping_ratio)
    j = np.argmin(zeta, axis=-1)
    least = np.take_along_axis(m.damping_ratio, j[:, None], axis=-1)[:, 0].reshape(ny, nx)
    freq = np.take_along_axis(m.frequency_hz, j[:, None], axis=-1)[:, 0].reshape(ny, nx)
    diagram = None
    if curves:
        diagram = hopf_curves(gear, x, y, variant=variant, max_step=max_step, scan=scan, plane=plane, **conditions)
    xs = plane.to_physical(np.column_stack([sx, np.zeros(nx)]))[:, 0]
    ys = plane.to_physical(np.column_stack([np.zeros(ny), sy]))[:, 1]
    return StabilityMap(plane.names, xs, ys, cls, least, freq, diagram, gear.name, plane.variant, dict(plane.fixed))

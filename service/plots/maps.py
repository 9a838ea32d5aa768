"""Stability-map pictures: shaded stability classes, Hopf curves coloured by mode, double-Hopf points.

:func:`plot_stability_map` draws one :class:`calibration.maps.StabilityMap` (the four classes of
:data:`calibration.maps.CLASSES` as shaded regions, the Hopf curves coloured by the label of the critical
mode along them, double-Hopf points, optional marked points such as the paper's A-D);
:func:`plot_hopf_overlay` overlays the stable regions and Hopf curves of several maps of the same plane
(the paper's Figure 5: one map per strut length). Loads are drawn in kN, everything else in SI units.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.collections import LineCollection  # noqa: E402
from matplotlib.colors import BoundaryNorm, ListedColormap  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from calibration.hopf import HopfDiagram  # noqa: E402
from calibration.maps import CLASSES, StabilityMap  # noqa: E402
from calibration.parameters import parameter_unit  # noqa: E402

#: Fill colours of the four classes (stable, torsional, lateral, both).
CLASS_COLOURS = ("#e5f5e0", "#fdd9b5", "#c6dbef", "#dcd0ea")
#: Line colours of Hopf-curve segments by the critical mode's label.
LABEL_COLOURS = {"torsional": "#b2182b", "lateral": "#2166ac"}
_SYMBOLS = {"speed": ("V", "m/s", 1.0), "load": ("F_z", "kN", 1e-3), "strut_outer_length": ("L_1", "m", 1.0),
            "pressure": ("p", "-", 1.0)}


def axis_spec(name: str, values: np.ndarray | None = None) -> tuple[str, float]:
    """Axis label (with unit) and the factor from SI to the drawn unit for a canonical parameter name.

    Loads are drawn in kN, except when every value is below 10 kN (a bench gear), then in N.
    """
    if name in _SYMBOLS:
        sym, unit, factor = _SYMBOLS[name]
        if name == "load" and values is not None and np.nanmax(np.abs(values)) < 1e4:
            unit, factor = "N", 1.0
        words = {"speed": "speed", "load": "vertical load", "strut_outer_length": "strut outer-cylinder length",
                 "pressure": "tyre pressure ratio"}[name]
        return f"{words} ${sym}$ [{unit}]", factor
    return f"{name} [{parameter_unit(name)}]", 1.0


def _fixed_text(fixed: dict) -> str:
    parts = []
    for k, v in fixed.items():
        if k == "strut_outer_length":
            parts.append(f"$L_1$ = {float(v):g} m")
        elif k == "load":
            parts.append(f"$F_z$ = {float(v) / 1e3:g} kN" if float(v) >= 1e4 else f"$F_z$ = {float(v):g} N")
        elif k == "speed":
            parts.append(f"$V$ = {float(v):g} m/s")
        else:
            unit = parameter_unit(k)
            parts.append(f"{k} = {float(v):g}" + (f" {unit}" if unit not in ("-", "") else ""))
    return ", ".join(parts)


def _edges(v: np.ndarray) -> np.ndarray:
    mid = 0.5 * (v[1:] + v[:-1])
    return np.concatenate([[v[0] - (mid[0] - v[0])], mid, [v[-1] + (v[-1] - mid[-1])]])


def _draw_curves(ax: plt.Axes, diagram: HopfDiagram, fx: float, fy: float, *, colour: str | None = None,
                 lw: float = 2.0, zorder: int = 3) -> None:
    for curve in diagram.curves:
        P = curve.points * [fx, fy]
        frac = curve.torsional_fraction
        if curve.closed:
            P = np.vstack([P, P[:1]])
            frac = np.append(frac, frac[0])
        seg = np.stack([P[:-1], P[1:]], axis=1)
        if colour is None:
            tors = 0.5 * (frac[:-1] + frac[1:]) > 0.5
            cols = [LABEL_COLOURS["torsional"] if t else LABEL_COLOURS["lateral"] for t in tors]
        else:
            cols = [colour] * len(seg)
        ax.add_collection(LineCollection(seg, colors=cols, linewidths=lw, zorder=zorder, capstyle="round"))
    if diagram.double_hopf:
        D = np.array([d.point for d in diagram.double_hopf]) * [fx, fy]
        ax.plot(D[:, 0], D[:, 1], "o", ms=8, mfc="#ffd700", mec="k", mew=1.2, zorder=zorder + 2, ls="none")


def _label_runs(P: np.ndarray, frac: np.ndarray, closed: bool) -> list[tuple[np.ndarray, bool]]:
    """Split a curve into runs of constant label (torsional fraction above/below 0.5), each with the
    boundary point shared so that the runs join up."""
    if closed:
        P = np.vstack([P, P[:1]])
        frac = np.append(frac, frac[0])
    tors = 0.5 * (frac[:-1] + frac[1:]) > 0.5          # label per segment
    runs = []
    start = 0
    for k in range(1, len(tors) + 1):
        if k == len(tors) or tors[k] != tors[start]:
            runs.append((P[start:k + 1], bool(tors[start])))
            start = k
    return runs


def _save(fig: Figure, png: str | Path | None, svg: str | Path | None) -> None:
    for path in (png, svg):
        if path is not None:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            fig.savefig(path, dpi=150, bbox_inches="tight")


def plot_stability_map(smap: StabilityMap, *, points: Sequence[tuple[str, float, float, str]] = (),
                       title: str | None = None, png: str | Path | None = None, svg: str | Path | None = None,
                       figsize: tuple[float, float] = (8.0, 6.0)) -> Figure:
    """Draw a stability map: shaded classes, Hopf curves by mode label, double-Hopf points.

    Parameters
    ----------
    smap : StabilityMap
        From :func:`calibration.maps.stability_map`.
    points : sequence of (name, x, y, note)
        Points to mark [SI units], e.g. ``("A", 148, 1.6, "unstable")``.
    title : str, optional
        Default: gear, variant and the fixed conditions.
    png, svg : path, optional
        Files to write.
    figsize : (float, float)
        Figure size [inch].

    Returns
    -------
    matplotlib.figure.Figure
    """
    xl, fx = axis_spec(smap.names[0], smap.x)
    yl, fy = axis_spec(smap.names[1], smap.y)
    fig, ax = plt.subplots(figsize=figsize, layout="constrained")
    cmap = ListedColormap(CLASS_COLOURS)
    norm = BoundaryNorm([-0.5, 0.5, 1.5, 2.5, 3.5], cmap.N)
    ax.pcolormesh(_edges(smap.x) * fx, _edges(smap.y) * fy, smap.classification, cmap=cmap, norm=norm,
                  shading="flat", rasterized=True, zorder=1)
    handles: list = [Patch(facecolor=CLASS_COLOURS[k], edgecolor="0.5", label=CLASSES[k])
                     for k in CLASSES if np.any(smap.classification == k)]
    if smap.diagram is not None:
        _draw_curves(ax, smap.diagram, fx, fy)
        labels_present = set()
        for c in smap.diagram.curves:
            labels_present.update("torsional" if f > 0.5 else "lateral" for f in c.torsional_fraction)
        for lab in ("torsional", "lateral"):
            if lab in labels_present:
                handles.append(Line2D([], [], color=LABEL_COLOURS[lab], lw=2, label=f"Hopf curve, {lab} mode"))
        if smap.diagram.double_hopf:
            handles.append(Line2D([], [], marker="o", ms=8, mfc="#ffd700", mec="k", ls="none", label="double Hopf"))
    for name, px, py, note in points:
        ax.plot(px * fx, py * fy, marker="s", ms=7, mfc="k", mec="w", ls="none", zorder=6)
        ax.annotate(f"{name} [{px:g}, {py * fy:g}]\n{note}", (px * fx, py * fy), xytext=(6, 6),
                    textcoords="offset points", fontsize=8.5, zorder=7,
                    bbox={"boxstyle": "round,pad=0.2", "fc": "white", "ec": "0.6", "alpha": 0.85})
    ax.set_xlim(smap.x[0] * fx, smap.x[-1] * fx)
    ax.set_ylim(smap.y[0] * fy, smap.y[-1] * fy)
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    fixed = _fixed_text(smap.fixed)
    ax.set_title(title or f"{smap.gear} ({smap.variant} variant): stability of straight rolling"
                 + (f"\n{fixed}" if fixed else ""), fontsize=11)
    ax.legend(handles=handles, loc="best", fontsize=8.5, framealpha=0.9)
    _save(fig, png, svg)
    return fig


def plot_hopf_overlay(maps: Sequence[tuple[str, StabilityMap]], *, title: str | None = None,
                      png: str | Path | None = None, svg: str | Path | None = None,
                      figsize: tuple[float, float] = (11.0, 6.2)) -> Figure:
    """Overlay the stable regions and Hopf curves of several maps of the same plane (e.g. one per L1).

    Each map gets one colour: its stable region is filled lightly, its Hopf curves drawn in
    that colour (solid where the critical mode is torsional, dashed where lateral); double-Hopf points
    are marked. The legend gives each map's stable share of the box.

    Parameters
    ----------
    maps : sequence of (label, StabilityMap)
        Maps over the same box; the label names the map in the legend (e.g. ``"L1 = 1.688 m"``).
    title : str, optional
    png, svg : path, optional
    figsize : (float, float)
        [inch]

    Returns
    -------
    matplotlib.figure.Figure
    """
    first = maps[0][1]
    xl, fx = axis_spec(first.names[0], first.x)
    yl, fy = axis_spec(first.names[1], first.y)
    fig, ax = plt.subplots(figsize=figsize, layout="constrained")
    colours = plt.get_cmap("viridis")(np.linspace(0.0, 0.85, len(maps)))
    handles: list = []
    for (label, smap), col in zip(maps, colours, strict=True):
        stable = (smap.classification == 0).astype(float)
        X, Y = np.meshgrid(smap.x * fx, smap.y * fy)
        ax.contourf(X, Y, stable, levels=[0.5, 1.5], colors=[col], alpha=0.13, zorder=1)
        if smap.diagram is not None:
            for curve in smap.diagram.curves:
                for P, torsional in _label_runs(curve.points * [fx, fy], curve.torsional_fraction, curve.closed):
                    ax.plot(P[:, 0], P[:, 1], color=col, lw=2.0, ls="-" if torsional else (0, (3.5, 2)), zorder=3)
            if smap.diagram.double_hopf:
                D = np.array([d.point for d in smap.diagram.double_hopf]) * [fx, fy]
                ax.plot(D[:, 0], D[:, 1], "o", ms=7, mfc=col, mec="k", ls="none", zorder=5)
        handles.append(Line2D([], [], color=col, lw=2.5,
                              label=f"{label}: stable {100 * smap.fraction(0):.1f} % of box"))
    handles += [Line2D([], [], color="0.3", lw=2, label="Hopf curve, torsional mode"),
                Line2D([], [], color="0.3", lw=2, ls=(0, (4, 2)), label="Hopf curve, lateral mode"),
                Patch(facecolor="0.85", edgecolor="none", label="stable region (shaded in the map's colour)"),
                Line2D([], [], marker="o", ms=7, mfc="0.7", mec="k", ls="none", label="double Hopf")]
    ax.set_xlim(first.x[0] * fx, first.x[-1] * fx)
    ax.set_ylim(first.y[0] * fy, first.y[-1] * fy)
    ax.set_xlabel(xl)
    ax.set_ylabel(yl)
    common = {k: v for k, v in first.fixed.items() if all(m.fixed.get(k) == v for _, m in maps)}
    fixed = _fixed_text(common)
    ax.set_title(title or f"{first.gear} ({first.variant} variant): Hopf curves and stable regions"
                 + (f"\n{fixed}" if fixed else ""), fontsize=11)
    ax.legend(handles=handles, loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8.5, framealpha=0.9)
    _save(fig, png, svg)
    return fig

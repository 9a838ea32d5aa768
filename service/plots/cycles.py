"""Bifurcation diagram of limit cycles: amplitude against speed (or another parameter) for every branch.

:func:`plot_limit_cycles` draws a :class:`calibration.cycles.LimitCycleDiagram`: each branch's amplitude of one
output (theta [mrad], phi [mrad] or the vibrometer velocity [mm/s]) against the continuation parameter, stable
orbits solid and unstable ones dashed, Hopf points as open circles on the axis (straight rolling), folds of
cycles as filled diamonds, period-doubling and torus points as crosses, and the hysteresis interval shaded where the
branch has a hysteresis speed (a stable large cycle coexists with straight rolling there). With a calibration's
band (:func:`calibration.cycles.branch_band`) each branch's amplitude +- one standard deviation is shaded in its
colour (clipped at zero) where its orbits have one (not near the Hopf point or a fold, where the linearised band does
not hold).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from calibration.cycles import LimitCycleDiagram  # noqa: E402

#: Line colours by the label of the Hopf point's mode.
LABEL_COLOURS = {"torsional": "#b2182b", "lateral": "#2166ac"}
#: Drawn unit of each output: label, factor from SI.
OUTPUT_UNITS = {"theta": ("theta amplitude [mrad]", 1e3), "phi": ("phi amplitude [mrad]", 1e3),
                "velocity": ("vibrometer velocity amplitude [mm/s]", 1e3)}
_PARAM = {"speed": ("speed V [m/s]", 1.0), "load": ("load F_z [kN]", 1e-3),
          "strut_outer_length": ("strut length L1 [m]", 1.0), "C_theta": ("c_theta [N m s/rad]", 1.0)}


def _runs(flags: np.ndarray) -> list[tuple[int, int]]:
    """Index ranges [a, b] (inclusive, sharing their end points) over which the flag is ``flags[a]``."""
    out, start = [], 0
    for k in range(1, len(flags)):
        if flags[k] != flags[k - 1]:
            out.append((start, k))
            start = k
    out.append((start, len(flags) - 1))
    return out


def _band_pieces(x: np.ndarray, y: np.ndarray, sd: list[float | None]) -> list[np.ndarray]:
    """The polygons (k, 2) of y +- sd along (x, y), one per run of points with a standard deviation, clipped at 0."""
    out, run = [], []
    for k in range(len(x) + 1):
        if k < len(x) and sd[k] is not None:
            run.append(k)
            continue
        if len(run) >= 2:
            i = np.array(run)
            s = np.array([sd[j] for j in run])
            up, down = y[i] + s, np.maximum(y[i] - s, 0.0)
            out.append(np.column_stack([np.concatenate([x[i], x[i][::-1]]), np.concatenate([up, down[::-1]])]))
        run = []
    return out


def plot_limit_cycles(diagram: LimitCycleDiagram, output: str = "theta", *, title: str = "",
                      figsize: tuple[float, float] = (8.0, 5.0),
                      band: Sequence[dict[str, Any]] | None = None) -> Figure:
    """The bifurcation diagram of ``diagram`` for one ``output`` (``theta``, ``phi`` or ``velocity``).

    Parameters
    ----------
    diagram : LimitCycleDiagram
        The branches.
    output : str
        The amplitude drawn.
    title : str
        Figure title.
    figsize : (float, float)
        Figure size [in].
    band : list of dict, optional
        Per branch the standard deviations of its orbits (:func:`calibration.cycles.branch_band`); the amplitude
        +- one standard deviation is shaded.

    Returns
    -------
    matplotlib.figure.Figure
    """
    ylabel, fy = OUTPUT_UNITS.get(output, (f"{output} amplitude", 1.0))
    xlabel, fx = _PARAM.get(diagram.parameter, (diagram.parameter, 1.0))
    fig, ax = plt.subplots(figsize=figsize)
    shaded = [b.hysteresis for b in diagram.branches if b.hysteresis is not None and b.hysteresis_speed is not None]
    for lo, hi in shaded:
        ax.axvspan(lo * fx, hi * fx, color="#fee08b", alpha=0.5, lw=0)
    banded = False
    for i, b in enumerate(diagram.branches):
        colour = LABEL_COLOURS.get(b.hopf.label, "k")
        x = np.concatenate([[b.hopf.parameter], b.parameter]) * fx
        y = np.concatenate([[0.0], b.amplitude(output)]) * fy
        st = np.concatenate([[b.stable[0] if len(b.points) else False], b.stable])
        for a, c in _runs(st):
            ax.plot(x[a:c + 1], y[a:c + 1], color=colour, lw=1.8, ls="-" if st[a] else "--")
        ax.plot([b.hopf.parameter * fx], [0.0], "o", mfc="white", mec=colour, ms=8, zorder=5)
        if band is not None and i < len(band):
            sd = [None if q is None or q["amplitude_std"] is None else q["amplitude_std"].get(output)
                  for q in band[i]["points"]]
            for poly in _band_pieces(b.parameter * fx, b.amplitude(output) * fy, [None if v is None else v * fy
                                                                                  for v in sd]):
                ax.fill(poly[:, 0], poly[:, 1], color=colour, alpha=0.18, lw=0, zorder=1)
                banded = True
        for e in b.events:
            marker = {"fold": "D", "period_doubling": "X", "torus": "P"}.get(e.kind, "x")
            ax.plot([e.parameter * fx], [e.point.amplitudes[output] * fy], marker, color="k", ms=7, zorder=6)
    lo, hi = diagram.value_range
    ax.set_xlim(lo * fx, hi * fx)
    ax.set_ylim(bottom=0.0)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    ax.grid(alpha=0.3)
    handles = [Line2D([], [], color="0.3", ls="-", label="stable cycle"),
               Line2D([], [], color="0.3", ls="--", label="unstable cycle"),
               Line2D([], [], marker="o", mfc="white", mec="0.3", ls="", label="Hopf point"),
               Line2D([], [], marker="D", color="k", ls="", label="fold of cycles")]
    kinds = {e.kind for b in diagram.branches for e in b.events}
    marks = (("torus", "P", "torus (Neimark-Sacker)"), ("period_doubling", "X", "period doubling"))
    handles += [Line2D([], [], marker=m, color="k", ls="", label=text) for kind, m, text in marks if kind in kinds]
    if shaded:
        handles.append(Patch(color="#fee08b", alpha=0.5, lw=0, label="hysteresis interval"))
    if banded:
        handles.append(Patch(color="0.3", alpha=0.18, lw=0, label="amplitude +- 1 std (calibration)"))
    handles += [Line2D([], [], color=c, label=f"{k} mode") for k, c in LABEL_COLOURS.items()
                if any(b.hopf.label == k for b in diagram.branches)]
    ax.legend(handles=handles, loc="best", fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    return fig

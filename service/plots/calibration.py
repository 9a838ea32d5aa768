"""Calibration pictures: measured vs predicted bench features per run, and a stability map's uncertainty band.

:func:`plot_calibration_fit` draws, for one calibration, the measured dominant frequency f_d and amplitude A_d
of every run used (with their standard uncertainties as error bars) against the features the fitted model
predicts for the same condition, by speed and one colour per strut length, and the normalised residuals
(model minus measurement over the measurement's standard uncertainty) of every feature the fit used: the
main features of lateral spots, the bending peak (f_b, A_b, zeta_b, BENCH.md 9.3) and the torsion spots'
main features, one marker per feature.

:func:`plot_map_with_band` draws a stability map (:func:`service.plots.maps.plot_stability_map`) with the
uncertainty band of its stability boundaries (:class:`calibration.map_band.BoundaryBand`) shaded on top.
"""

from __future__ import annotations

import io
from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402
from matplotlib.lines import Line2D  # noqa: E402
from matplotlib.patches import Patch  # noqa: E402

from calibration.map_band import BoundaryBand  # noqa: E402
from calibration.maps import StabilityMap  # noqa: E402
from service.plots.maps import axis_spec, plot_stability_map  # noqa: E402

_FEATURES = (("frequency", "f_d"), ("amplitude", "A_d"), ("zeta", r"\zeta_d"))
#: Every feature a calibration may fit (``calibration.fit.FEATURE_NAMES``): symbol, marker, x offset.
_ALL_FEATURES = {
    "lateral.frequency": (r"f_d", "o", -0.32), "lateral.amplitude": (r"A_d", "s", -0.24),
    "lateral.zeta": (r"\zeta_d", "^", -0.16), "bending.frequency": (r"f_b", "P", -0.04),
    "bending.amplitude": (r"A_b", "X", 0.04), "bending.zeta": (r"\zeta_b", "*", 0.12),
    "torsion.frequency": (r"f_d^\theta", "D", 0.24), "torsion.amplitude": (r"A_d^\theta", "v", 0.32),
    "torsion.zeta": (r"\zeta_d^\theta", "<", 0.40),
}


def feature_residuals(run: Mapping[str, Any]) -> dict[str, list[float]]:
    """Normalised residuals [-] of one run by feature name (``lateral.frequency``, ``bending.zeta``, ...): from
    the run's ``channels`` (every channel's per-feature residuals) when given, else its legacy ``residuals``
    (``frequency``, ``amplitude``, ``zeta`` of the lateral spot)."""
    out: dict[str, list[float]] = {}
    chans = run.get("channels")
    if chans:
        for ch in chans:
            for name, value in (ch.get("residuals") or {}).items():
                if value is not None and name in _ALL_FEATURES:
                    out.setdefault(name, []).append(float(value))
        return out
    for feat, _ in _FEATURES:
        value = (run.get("residuals") or {}).get(feat)
        if value is not None:
            out[f"lateral.{feat}"] = [float(value)]
    return out


def figure_bytes(fig: Figure, fmt: str = "png", dpi: int = 120) -> bytes:
    """The figure as PNG or SVG bytes (and closed)."""
    buf = io.BytesIO()
    fig.savefig(buf, format=fmt, dpi=dpi, bbox_inches="tight")
    plt.close(fig)
    return buf.getvalue()


def plot_calibration_fit(runs: Sequence[Mapping[str, Any]], *, title: str,
                         parameters: Mapping[str, Mapping[str, Any]] | None = None,
                         figsize: tuple[float, float] = (13.0, 4.4)) -> Figure:
    """Measured vs predicted features of a calibration's runs.

    Parameters
    ----------
    runs : sequence of mapping
        One per run: ``run`` (id), ``strut_outer_length`` [m], ``speed`` [m/s], ``measured`` and
        ``predicted`` mappings with ``frequency_hz`` [Hz], ``amplitude`` [m/s] (and ``frequency_std``,
        ``amplitude_std`` in ``measured``), ``residuals`` (normalised ``frequency``, ``amplitude``, ``zeta``
        [-], None where not used) and optionally ``channels`` (the calibration result's per-channel rows with
        ``residuals`` by feature name, e.g. ``bending.zeta``), which then give the residual panel.
    title : str
        Figure title (calibration id, gear, fit statistics).
    parameters : mapping, optional
        Fitted values ``{name: {"value", "stderr"}}`` [SI units], listed under the title.
    figsize : (float, float)
        [inch]

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig, axes = plt.subplots(1, 3, figsize=figsize, layout="constrained")
    lengths = sorted({round(float(r["strut_outer_length"]), 6) for r in runs})
    colours = dict(zip(lengths, plt.get_cmap("viridis")(np.linspace(0.0, 0.8, max(len(lengths), 1))), strict=False))
    for ax, key, std_key, label, unit, scale in (
            (axes[0], "frequency_hz", "frequency_std", "dominant frequency $f_d$", "Hz", 1.0),
            (axes[1], "amplitude", "amplitude_std", "amplitude $A_d$", "mm/s", 1e3)):
        for L1 in lengths:
            sel = sorted((r for r in runs if round(float(r["strut_outer_length"]), 6) == L1), key=lambda r: r["speed"])
            v = np.array([r["speed"] for r in sel], dtype=float)
            meas = np.array([np.nan if r["measured"].get(key) is None else r["measured"][key] for r in sel], float)
            err = np.array([np.nan if r["measured"].get(std_key) is None else r["measured"][std_key] for r in sel],
                           float)
            pred = np.array([np.nan if (r.get("predicted") or {}).get(key) is None else r["predicted"][key]
                             for r in sel], float)
            col = colours[L1]
            ax.errorbar(v, meas * scale, yerr=err * scale, fmt="o", ms=5, color=col, capsize=3, lw=1.2, zorder=3)
            ax.plot(v, pred * scale, "--", color=col, lw=1.3, marker="x", ms=6, zorder=2)
        ax.set_xlabel("speed $V$ [m/s]")
        ax.set_ylabel(f"{label} [{unit}]")
        ax.grid(alpha=0.3)
    axes[1].set_yscale("log")
    handles = [Line2D([], [], color=colours[L1], marker="o", ls="none", label=f"$L_1$ = {L1:g} m") for L1 in lengths]
    handles += [Line2D([], [], color="0.3", marker="o", ls="none", label="measured ± 1 σ"),
                Line2D([], [], color="0.3", ls="--", marker="x", label="calibrated model")]
    axes[0].legend(handles=handles, fontsize=8, loc="best", framealpha=0.9)

    ax = axes[2]
    ids = [int(r["run"]) for r in runs]
    xpos = np.arange(len(runs))
    per_run = [feature_residuals(r) for r in runs]
    shown = [f for f in _ALL_FEATURES if any(f in pr for pr in per_run)]
    for feat in shown:
        sym, marker, offset = _ALL_FEATURES[feat]
        xs, ys, cols = [], [], []
        for i, (r, pr) in enumerate(zip(runs, per_run, strict=True)):
            for value in pr.get(feat, ()):
                xs.append(xpos[i] + offset * (1.0 if len(shown) > 3 else 0.6))
                ys.append(value)
                cols.append(colours[round(float(r["strut_outer_length"]), 6)])
        ax.scatter(xs, ys, marker=marker, c=cols, s=30, edgecolors="k", linewidths=0.5, zorder=3, label=f"${sym}$")
    ax.axhspan(-1, 1, color="0.85", zorder=0)
    ax.axhspan(-2, 2, color="0.93", zorder=0)
    ax.axhline(0, color="0.4", lw=0.8)
    ax.set_xticks(xpos, [str(i) for i in ids], fontsize=7, rotation=90 if len(ids) > 16 else 0)
    ax.set_xlabel("run id")
    ax.set_ylabel("(model − measured) / σ [-]")
    ax.legend(handles=[Line2D([], [], marker=_ALL_FEATURES[f][1], color="0.3", mfc="0.6", ls="none",
                              label=f"${_ALL_FEATURES[f][0]}$") for f in shown]
              + [Patch(color="0.85", label="±1"), Patch(color="0.93", label="±2")],
              fontsize=8, framealpha=0.9, **({"loc": "upper left", "bbox_to_anchor": (1.0, 1.0), "ncol": 1}
                                             if len(shown) > 3 else {"loc": "best", "ncol": 2}))
    ax.grid(alpha=0.3, axis="y")
    sub = ""
    if parameters:
        sub = "\n" + ", ".join(
            f"{k} = {p['value']:.4g}" + (f" ± {p['stderr']:.2g}" if p.get("stderr") is not None else "")
            for k, p in parameters.items())
    fig.suptitle(title + sub, fontsize=10.5)
    return fig


def _segments(estimate: np.ndarray, ok: np.ndarray, jump: float) -> list[slice]:
    """Runs of consecutive rows where the boundary exists and does not jump (boundary index k may change branch
    from one row to the next; a branch is drawn as one piece)."""
    out = []
    start = None
    for i in range(len(ok) + 1):
        cont = i < len(ok) and ok[i] and (start is None or abs(estimate[i] - estimate[i - 1]) <= jump)
        if start is not None and not cont:
            if i - start >= 2:
                out.append(slice(start, i))
            start = None
        if start is None and i < len(ok) and ok[i]:
            start = i
    return out


def plot_map_with_band(smap: StabilityMap, band: BoundaryBand | None, *, title: str | None = None,
                       figsize: tuple[float, float] = (8.0, 6.0)) -> Figure:
    """A stability map with the uncertainty band of its stability boundaries shaded.

    Parameters
    ----------
    smap : StabilityMap
        The map at the calibrated values.
    band : BoundaryBand or None
        From :func:`calibration.map_band.boundary_band` on the same axes; None draws the map alone.
    title : str, optional
        Default: gear, variant, fixed conditions.
    figsize : (float, float)
        [inch]

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig = plot_stability_map(smap, title=title, figsize=figsize)
    ax = fig.axes[0]
    _, fx = axis_spec(smap.names[0], smap.x)
    _, fy = axis_spec(smap.names[1], smap.y)
    legend = ax.get_legend()
    handles = list(legend.legend_handles) if legend is not None else []
    labels = [t.get_text() for t in legend.get_texts()] if legend is not None else []
    drew = False
    if band is not None and band.samples > 0:
        y = band.y * fy
        jump = 0.1 * abs(float(smap.x[-1] - smap.x[0])) * fx
        for k in range(band.count):
            lo, hi = band.lo[k] * fx, band.hi[k] * fx
            m, s = band.mean[k] * fx, band.std[k] * fx
            for seg in _segments(band.estimate[k] * fx, np.isfinite(lo) & np.isfinite(hi), jump):
                drew = True
                ax.fill_betweenx(y[seg], lo[seg], hi[seg], color="k", alpha=0.22, lw=0, zorder=4)
                ax.plot(m[seg] - s[seg], y[seg], color="k", lw=0.8, ls=":", zorder=4)
                ax.plot(m[seg] + s[seg], y[seg], color="k", lw=0.8, ls=":", zorder=4)
    if drew:
        handles += [Patch(facecolor="k", alpha=0.22, label="boundary, 2.5-97.5 % of samples"),
                    Line2D([], [], color="k", lw=0.8, ls=":", label="boundary, mean ± 1 σ")]
        labels += ["boundary, 2.5-97.5 % of samples", "boundary, mean ± 1 σ"]
        ax.legend(handles=handles, labels=labels, loc="upper right", fontsize=8.5, framealpha=0.9)
    elif band is not None and band.count == 0:
        ax.text(0.02, 0.02, "no stability boundary in this box", transform=ax.transAxes, fontsize=9,
                bbox={"boxstyle": "round,pad=0.3", "fc": "white", "ec": "0.6", "alpha": 0.9}, zorder=8)
    return fig

"""Time-history pictures: the four DOFs of one or more runs, optionally with their amplitude spectra.

theta and phi are drawn in mrad, Delta_L and Delta_R in mm (:data:`calibration.simulate.DOF_UNITS`). One
column per run, sharing the y-axis of each DOF across columns so amplitudes compare at a glance; the
optional bottom row shows the amplitude spectrum of every DOF (normalised to its own maximum, in dB)
with the peaks of :func:`calibration.simulate.spectra` marked.

``docs/img/timehistory-paper-fig8.png`` (the paper's Figure 8 condition) was made with::

    from calibration.gear import load_gear
    from calibration.simulate import simulate
    from service.plots.timehistory import plot_time_histories, save_figure
    g = load_gear("paper-nlg")
    runs = [simulate(g, 10.0, speed=50.0, load=50e3, strut_outer_length=L1) for L1 in (1.688, 1.388)]
    save_figure(plot_time_histories(runs, spectrum=True), "docs/img/timehistory-paper-fig8.png")
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

from calibration.simulate import DOF_UNITS, DOFS, TimeHistory, classify, convergence, spectra  # noqa: E402

_LABELS = {"theta": r"$\theta$ (torsion)", "phi": r"$\varphi$ (lateral bending)",
           "Delta_L": r"$\Delta_L$ (left tyre)", "Delta_R": r"$\Delta_R$ (right tyre)"}
_COLOURS = {"theta": "tab:blue", "phi": "tab:orange", "Delta_L": "tab:green", "Delta_R": "tab:red"}


def _condition_text(h: TimeHistory, with_l1: bool = True) -> str:
    c = h.condition
    parts = [f"V = {c['speed']:g} m/s", f"$F_z$ = {c['load'] / 1e3:g} kN"]
    if with_l1 and c.get("strut_outer_length") is not None:
        parts.append(f"$L_1$ = {c['strut_outer_length']:g} m")
    return ", ".join(parts)


def _column_text(h: TimeHistory) -> str:
    """Per-run subtitle: L1 and the outcome."""
    c = h.condition
    head = f"$L_1$ = {c['strut_outer_length']:g} m" if c.get("strut_outer_length") is not None else ""
    osc = classify(h)
    tail = osc.outcome
    if osc.outcome == "converging":
        conv = convergence(h)
        if conv.converged:
            tail += fr", $\theta$ envelope < 10 % after {conv.convergence_time:.1f} s"
        tail += fr", decay {conv.decay_rate:.3f} 1/s"
    elif osc.outcome == "limit-cycle":
        tail += fr": {osc.frequency_hz:.3f} Hz, $\theta$ amplitude {osc.dofs['theta'].amplitude * 1e3:.3g} mrad"
    return f"{head}: {tail}" if head else tail


def _clip_start(ax: plt.Axes, h: TimeHistory, y: np.ndarray, unit: str) -> None:
    """Scale the y-axis to the motion after the start-up transient when the initial value dwarfs it.

    The paper's start Delta = 10 mm relaxes within a few tyre time constants (V/sigma ~ 100-500 1/s), after
    which the oscillation is ~20x smaller; the initial value is then written on the panel instead.
    """
    t_skip = max(h.startup, 0.02 * h.duration)
    later = y[h.t >= h.t[0] + t_skip]
    if later.size == 0:
        return
    lo, hi = float(later.min()), float(later.max())
    if max(abs(lo), abs(hi)) == 0.0 or np.max(np.abs(y)) <= 1.5 * max(abs(lo), abs(hi)):
        return
    pad = 0.12 * (hi - lo if hi > lo else abs(hi))
    ax.set_ylim(lo - pad, hi + pad)
    ax.annotate(f"starts at {y[0]:.3g} {unit} (off scale); y-axis fitted to t > {t_skip:.2g} s",
                xy=(0.995, 0.96), xycoords="axes fraction", ha="right", va="top", fontsize=7.5, color="0.3")


def plot_time_histories(histories: TimeHistory | Sequence[TimeHistory], *, spectrum: bool = False,
                        title: str | None = None) -> Figure:
    """Figure of the four DOFs against time, one column per run.

    Parameters
    ----------
    histories : TimeHistory or sequence of TimeHistory
        Runs of the same gear and variant (e.g. several strut lengths).
    spectrum : bool
        Add a bottom row with the amplitude spectrum of each DOF (dB re its maximum) and the peaks.
    title : str, optional
        Figure title; default gear, variant and the condition shared by the runs.

    Returns
    -------
    matplotlib.figure.Figure
    """
    runs = [histories] if isinstance(histories, TimeHistory) else list(histories)
    if not runs:
        raise ValueError("plot_time_histories: no time history given")
    ncol = len(runs)
    nrow = len(DOFS) + (1 if spectrum else 0)
    heights = [1.0] * len(DOFS) + ([1.6] if spectrum else [])
    fig, axes = plt.subplots(nrow, ncol, figsize=(6.4 * ncol if ncol > 1 else 9.0, 1.45 * sum(heights) + 1.0),
                             squeeze=False, gridspec_kw={"height_ratios": heights}, sharey="row",
                             layout="constrained")
    specs = [spectra(h) for h in runs] if spectrum else []
    fpk = [p.frequency_hz for sp in specs for v in sp.peaks.values() for p in v]
    f_top = min(min(sp.frequency_hz[-1] for sp in specs), max(4.0 * max(fpk), 20.0)) if fpk else None
    for j, h in enumerate(runs):
        for i, name in enumerate(DOFS):
            ax = axes[i, j]
            factor, unit = DOF_UNITS[name]
            y = h[name] * factor
            ax.plot(h.t, y, color=_COLOURS[name], lw=0.6)
            ax.axhline(0.0, color="0.6", lw=0.5, zorder=0)
            _clip_start(ax, h, y, unit)
            ax.set_xlim(h.t[0], h.t[-1])
            ax.grid(True, lw=0.3, alpha=0.6)
            if j == 0:
                ax.set_ylabel(f"{_LABELS[name]}\n[{unit}]", fontsize=9)
            if i < len(DOFS) - 1:
                ax.tick_params(labelbottom=False)
            else:
                ax.set_xlabel("time t [s]")
            ax.tick_params(labelsize=8)
        axes[0, j].set_title(_column_text(h), fontsize=9.5)
        if spectrum:
            ax = axes[-1, j]
            sp = specs[j]
            for name in DOFS:
                a = sp.amplitude[name]
                top = a.max() if a.size and a.max() > 0 else 1.0
                db = 20.0 * np.log10(np.maximum(a / top, 1e-12))
                ax.plot(sp.frequency_hz, db, color=_COLOURS[name], lw=0.8, label=_LABELS[name].split(" (")[0])
                for p in sp.peaks[name]:
                    ax.plot(p.frequency_hz, 20.0 * np.log10(max(p.amplitude / top, 1e-12)), "v", ms=4,
                            color=_COLOURS[name])
            ax.set_xlim(0.0, f_top if f_top is not None else sp.frequency_hz[-1])
            ax.set_ylim(-100.0, 5.0)
            ax.set_xlabel("frequency f [Hz]")
            if j == 0:
                ax.set_ylabel("amplitude spectrum\n[dB re max]", fontsize=9)
            ax.grid(True, lw=0.3, alpha=0.6)
            ax.tick_params(labelsize=8)
            labels = ", ".join(f"{p.frequency_hz:.2f}" for p in sp.peaks["theta"])
            ax.set_title(fr"spectra (Blackman-Harris, whole record); $\theta$ peaks at {labels} Hz", fontsize=8.5)
            ax.legend(fontsize=7.5, ncol=4, loc="upper right")
    h0 = runs[0]
    if title is None:
        shared_l1 = len({h.condition.get("strut_outer_length") for h in runs}) == 1
        title = (f"{h0.gear} [variant {h0.variant}]: {_condition_text(h0, with_l1=shared_l1)}; "
                 fr"from $x_0$ = ({', '.join(f'{v:g}' for v in h0.x0)}), ETD2 h = {h0.step * 1e3:.3g} ms")
    fig.suptitle(title, fontsize=11)
    return fig


def save_figure(fig: Figure, path: str | Path, dpi: int = 130) -> Path:
    """Save as PNG or SVG by the suffix of ``path`` and close the figure."""
    p = Path(path)
    if p.suffix.lower() not in (".png", ".svg"):
        raise ValueError(f"{p}: expected a .png or .svg file name")
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=dpi)
    plt.close(fig)
    return p

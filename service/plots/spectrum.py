"""Picture of a run's spectrum: the reduced velocity PSD with the detected dominant peak marked.

:func:`spectrum_png` draws the PSD of the analysis band ([(m/s)^2/Hz] on a log axis against frequency
[Hz]), a marker and a vertical line at the dominant frequency f_d with its ±u band shaded, and states
f_d ± u [Hz], A_d ± u [m/s] (band-RMS velocity amplitude) and ζ_d in the legend; the title names the gear,
the run and its test condition (:func:`spectrum_title`, for a run or one of its channels). Pure matplotlib
``Figure`` objects (no pyplot state), so pictures can be drawn from several threads at once.
"""

from __future__ import annotations

import io
import math
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")

import numpy as np  # noqa: E402
from matplotlib.backends.backend_agg import FigureCanvasAgg  # noqa: E402
from matplotlib.figure import Figure  # noqa: E402

if TYPE_CHECKING:
    from service import tables


def spectrum_title(run: tables.Run, channel: tables.RunChannel | None = None) -> dict[str, str]:
    """The title parts of a spectrum picture (the ``gear``, ``run`` and ``condition`` arguments of
    :func:`spectrum_figure`): of the run -- its condition L1 [m], V [m/s], F_z [N], p_L/p_R [-] and its record
    (quantity, fs [Hz], duration [s]) -- or of its ``channel`` (number, role and position [m]; L1, V, the record
    number, quantity and fs)."""
    gear = run.gear.name if run.gear else ""
    who = f"run {run.id}" + (f" ({run.label})" if run.label else "")
    if channel is None:
        condition = (f"$L_1$ = {run.strut_outer_length:g} m, $V$ = {run.speed:g} m/s, $F_z$ = {run.load:g} N, "
                     f"$p_L$/$p_R$ = {run.p_L:g}/{run.p_R:g}, {run.quantity} record at {run.sampling_rate:g} Hz, "
                     f"{run.duration:.4g} s")
        return {"gear": gear, "run": who, "condition": condition}
    pos = "" if channel.position is None else f" at {channel.position:g} m"
    return {"gear": gear, "run": f"{who}, channel {channel.number}: {channel.role}{pos}",
            "condition": f"$L_1$ = {run.strut_outer_length:g} m, $V$ = {run.speed:g} m/s, "
                         f"record {channel.record_number}, {channel.quantity} at {run.sampling_rate:g} Hz"}


def _pm(value: float | None, std: float | None, fmt: str) -> str:
    if value is None or not math.isfinite(value):
        return "–"
    if std is None or not math.isfinite(std):
        return f"{value:{fmt}}"
    return f"{value:{fmt}} ± {std:{fmt}}"


def _pm_sci(value: float | None, std: float | None, digits: int = 3) -> str:
    """``(1.534 ± 0.081) × 10^-5`` with a common exponent (mathtext)."""
    if value is None or not math.isfinite(value):
        return "–"
    if value == 0:
        return "0"
    exp = math.floor(math.log10(abs(value)))
    scale = 10.0 ** exp
    body = f"{value / scale:.{digits}f}"
    if std is not None and math.isfinite(std):
        body = f"({body} ± {std / scale:.{digits}f})"
    return f"{body} × $10^{{{exp}}}$" if exp else body


def spectrum_figure(freq: np.ndarray, psd: np.ndarray, *, frequency_hz: float | None, frequency_std: float | None,
                    amplitude: float | None, amplitude_std: float | None, zeta: float | None = None,
                    zeta_std: float | None = None, flags: Sequence[str] = (), gear: str = "", run: str = "",
                    condition: str = "", bending: Mapping[str, Any] | None = None,
                    lines: Sequence[Mapping[str, Any]] = ()) -> Figure:
    """The PSD figure.

    Parameters
    ----------
    freq : numpy.ndarray
        Frequencies of the reduced PSD [Hz].
    psd : numpy.ndarray
        Velocity PSD [(m/s)^2/Hz].
    frequency_hz, frequency_std : float
        Dominant frequency f_d and its standard uncertainty [Hz].
    amplitude, amplitude_std : float
        Band-RMS velocity amplitude A_d and its standard uncertainty [m/s].
    zeta, zeta_std : float, optional
        Peak damping feature ζ_d [-] (None when unresolved).
    flags : sequence of str
        Quality flags, shown under the title when there are any.
    gear, run, condition : str
        Title parts: gear name, run id/label, test condition (e.g. ``L1 = 0.17 m, V = 10 m/s``).
    lines : sequence of mapping
        Lines taken out of the record before its features were read (``calibration.features.Line.to_dict``:
        frequency_hz [Hz], amplitude [m/s], source), marked by dotted lines.
    bending : mapping, optional
        Bending-peak features of a lateral channel (``calibration.features.BendingFeatures.to_dict``: f_b, A_b,
        ζ_b [Hz, m/s, -] with their std; BENCH.md 9.3): the peak is marked too and the frequency axis is
        logarithmic (0.1-525 Hz); unavailable ones are stated with their reason.
    """
    freq = np.asarray(freq, dtype=float)
    psd = np.asarray(psd, dtype=float)
    fig = Figure(figsize=(7.5, 4.5), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    ax = fig.add_subplot()
    positive = psd > 0
    ax.semilogy(freq[positive], psd[positive], color="#2166ac", lw=1.2, label="velocity PSD (Welch)")
    if frequency_hz is not None and math.isfinite(frequency_hz) and freq.size:
        if frequency_std is not None and math.isfinite(frequency_std) and frequency_std > 0:
            ax.axvspan(frequency_hz - frequency_std, frequency_hz + frequency_std, color="#b2182b", alpha=0.15, lw=0)
        ax.axvline(frequency_hz, color="#b2182b", lw=0.9, ls="--")
        near = positive & (np.abs(freq - frequency_hz) <= max(3 * (frequency_std or 0.0), 0.3))
        top = float(psd[near].max()) * 1.4 if near.any() else np.nan
        label = f"detected peak $f_d$ = {_pm(frequency_hz, frequency_std, '.3f')} Hz"
        ax.plot([frequency_hz], [top], "v", color="#b2182b", ms=8, label=label)
    ax.plot([], [], " ", label=f"$A_d$ = {_pm_sci(amplitude, amplitude_std)} m/s (band RMS)")
    if zeta is not None and math.isfinite(zeta):
        ax.plot([], [], " ", label=f"$\\zeta_d$ = {_pm(zeta, zeta_std, '.4f')}")
    else:
        ax.plot([], [], " ", label="$\\zeta_d$ unresolved")
    if bending is not None:
        fb, ub = bending.get("frequency_hz"), bending.get("frequency_std")
        if bending.get("available") and fb is not None and math.isfinite(fb):
            if ub is not None and math.isfinite(ub) and ub > 0:
                ax.axvspan(fb - ub, fb + ub, color="#1b7837", alpha=0.15, lw=0)
            ax.axvline(fb, color="#1b7837", lw=0.9, ls="--")
            near = positive & (np.abs(freq - fb) <= max(3 * (ub or 0.0), 2.0))
            top = float(psd[near].max()) * 1.4 if near.any() else np.nan
            ax.plot([fb], [top], "v", color="#1b7837", ms=8,
                    label=f"bending peak $f_b$ = {_pm(fb, ub, '.2f')} Hz")
            ax.plot([], [], " ", label=f"$A_b$ = {_pm_sci(bending.get('amplitude'), bending.get('amplitude_std'))} "
                                       f"m/s, $\\zeta_b$ = {_pm(bending.get('zeta'), bending.get('zeta_std'), '.4f')}")
        else:
            ax.plot([], [], " ", label=f"bending peak unavailable ({bending.get('reason') or 'no peak'})")
    shown = [ln for ln in lines if freq.size and freq.min() <= ln["frequency_hz"] <= freq.max()]
    for i, ln in enumerate(shown):
        ax.axvline(ln["frequency_hz"], color="#7d3c98", lw=0.8, ls=":",
                   label=f"lines taken out ({len(shown)}): " + ", ".join(x["source"] for x in shown[:6])
                   + (" ..." if len(shown) > 6 else "") if i == 0 else None)
    if bending is not None:
        if freq.size and float(freq.min()) > 0:
            ax.set_xscale("log")
    ax.set_xlabel("frequency $f$ [Hz]")
    ax.set_ylabel("velocity PSD [(m/s)$^2$/Hz]")
    if freq.size:
        ax.set_xlim(float(freq.min()), float(freq.max()))
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(loc="upper right", fontsize=9, framealpha=0.9)
    title = " — ".join(p for p in (gear, run) if p)
    ax.set_title(f"{title}\n{condition}" if condition else title, fontsize=10)
    if flags:
        ax.text(0.01, 0.02, "flags: " + ", ".join(flags), transform=ax.transAxes, fontsize=8, color="#7f0000")
    return fig


def spectrum_png(freq: np.ndarray, psd: np.ndarray, **kwargs: object) -> bytes:
    """PNG bytes of :func:`spectrum_figure` (same arguments)."""
    fig = spectrum_figure(freq, psd, **kwargs)  # type: ignore[arg-type]
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return buf.getvalue()

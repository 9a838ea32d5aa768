"""The bifurcation diagram's legend names every mark it draws, the shaded hysteresis interval included."""

from __future__ import annotations

from calibration.cycles import limit_cycles
from calibration.gear import load_gear
from service.plots.cycles import plot_limit_cycles


def _legend(fig) -> list[str]:
    return [t.get_text() for t in fig.axes[0].get_legend().get_texts()]


def test_the_legend_names_the_shaded_hysteresis_interval():
    gear = load_gear("paper-nlg")
    sub = limit_cycles(gear, (138.0, 144.0), max_points=30, stop_at_fold=True, strut_outer_length=1.545, load=200e3)
    assert sub.hysteresis_intervals
    fig = plot_limit_cycles(sub)
    assert fig.axes[0].patches and "hysteresis interval" in _legend(fig)
    assert {"stable cycle", "unstable cycle", "Hopf point", "fold of cycles"} <= set(_legend(fig))
    plain = limit_cycles(gear, (5.0, 8.0), max_points=5)
    assert not plain.hysteresis_intervals and "hysteresis interval" not in _legend(plot_limit_cycles(plain))

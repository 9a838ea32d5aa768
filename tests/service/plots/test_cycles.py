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


def test_the_band_is_shaded_and_a_fold_without_hysteresis_speed_is_not():
    """A calibration's band is drawn and named; the paper gear at 400 kN has a hysteresis interval but no hysteresis
    speed (the cycle past its fold is unstable): nothing is shaded as a hysteresis interval."""
    from calibration.bench import calibrated_overrides
    from calibration.cycles import branch_band
    from tests.calibration.test_cycles_limits import BENCH150, _calibration

    bench = load_gear("bench-uav")
    cal = _calibration({"k_lambda": (1.0, 0.03), "c_theta": (0.3, 0.05)})
    d = limit_cycles(bench, (5.0, 20.0), variant="paper", max_points=40, keep_orbits=True, **BENCH150,
                     **calibrated_overrides(cal.values()))
    band = branch_band(bench, cal, d, **BENCH150)
    fig = plot_limit_cycles(d, band=band)
    assert "amplitude +- 1 std (calibration)" in _legend(fig) and fig.axes[0].patches
    # the orbits within 2 std of the Hopf point have no band and are not shaded (the branch lies below it)
    ((what, at, sd), *_) = band[0]["exclusions"]
    assert what == "the Hopf point" and max(p.get_xy()[:, 0].max() for p in fig.axes[0].patches) < at - 2 * sd
    assert "amplitude +- 1 std (calibration)" not in _legend(plot_limit_cycles(d))
    paper = load_gear("paper-nlg")
    d400 = limit_cycles(paper, (4.0, 6.0), load=400e3, max_points=40)
    assert d400.hysteresis_intervals and d400.hysteresis_speed is None
    fig = plot_limit_cycles(d400)
    assert "hysteresis interval" not in _legend(fig) and not fig.axes[0].patches

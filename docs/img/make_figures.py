"""Regenerate the stability pictures of this folder (the paper's Figures 3, 5 and 6 planes).

Run from the project root: ``.venv/bin/python docs/img/make_figures.py`` (about 15 s).
Figures 3 and 6 are also what ``shimmylab map --png`` draws for the same boxes.
"""

from __future__ import annotations

from pathlib import Path

from calibration.gear import load_gear
from calibration.maps import classify, stability_map
from service.plots.maps import plot_hopf_overlay, plot_stability_map

HERE = Path(__file__).resolve().parent
VF = (("speed", 2.0, 200.0), ("load", 10e3, 600e3))
N = 301


def main() -> None:
    gear = load_gear("paper-nlg")
    fig3 = stability_map(gear, *VF, nx=N, ny=N, strut_outer_length=1.688)
    plot_stability_map(fig3, title="paper-nlg (paper variant): Hopf curves and stability in the $(V, F_z)$ plane\n"
                                   "$L_1$ = 1.688 m (cf. the paper's Figure 3)",
                       png=HERE / "fig3-hopf-V-Fz.png", svg=HERE / "fig3-hopf-V-Fz.svg")
    maps = [(f"$L_1$ = {L1:g} m", stability_map(gear, *VF, nx=N, ny=N, strut_outer_length=L1))
            for L1 in (1.688, 1.588, 1.488, 1.388)]
    plot_hopf_overlay(maps, title="paper-nlg (paper variant): Hopf curves and stable regions in the $(V, F_z)$ "
                                  "plane\nas the strut outer cylinder shortens (cf. the paper's Figure 5)",
                      png=HERE / "fig5-hopf-V-Fz-vs-L1.png", svg=HERE / "fig5-hopf-V-Fz-vs-L1.svg")
    fig6 = stability_map(gear, ("speed", 2.0, 250.0), ("strut_outer_length", 1.2, 1.8), nx=N, ny=N, load=160e3)
    pts = [("A", 148.0, 1.6), ("B", 148.0, 1.3), ("C", 100.0, 1.4), ("D", 200.0, 1.3)]
    cls = classify(gear, {"speed": [p[1] for p in pts], "strut_outer_length": [p[2] for p in pts]}, load=160e3)
    marked = [(n, v, length, "stable" if c == 0 else "unstable") for (n, v, length), c in zip(pts, cls, strict=True)]
    plot_stability_map(fig6, points=marked,
                       title="paper-nlg (paper variant): Hopf curves and stability in the $(V, L_1)$ plane\n"
                             "$F_z$ = 160 kN, points A-D of the paper's Figure 6",
                       png=HERE / "fig6-hopf-V-L1.png", svg=HERE / "fig6-hopf-V-L1.svg")


if __name__ == "__main__":
    main()

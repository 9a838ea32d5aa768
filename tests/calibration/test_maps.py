"""Stability maps: classification, the paper's area trend, consistency with the Hopf curves, JSON."""

from __future__ import annotations

import json

import numpy as np
import pytest

from calibration.hopf import _point_to_polyline, _segment_intersections
from calibration.maps import CLASSES, classify, stability_map
from calibration.model import model_parameters
from calibration.stability import modes

VF = (("speed", 2.0, 200.0), ("load", 10e3, 600e3))
L1S = (1.688, 1.588, 1.488, 1.388)


@pytest.fixture(scope="module")
def vf_maps(paper_gear):
    return {L1: stability_map(paper_gear, *VF, nx=121, ny=121, strut_outer_length=L1) for L1 in L1S}


def test_classification_is_modes_unstable_label(paper_gear, vf_maps):
    m = vf_maps[1.688]
    VV, FF = np.meshgrid(m.x, m.y)
    ref = modes(model_parameters(paper_gear, speed=VV, load=FF, strut_outer_length=1.688))
    np.testing.assert_array_equal(m.classification, ref.unstable_label())
    np.testing.assert_allclose(m.least_damping, np.nanmin(ref.damping_ratio, axis=-1))
    assert set(np.unique(m.classification)) <= set(CLASSES)
    assert np.all((m.least_damping < 0) == (m.classification > 0))


def test_stable_area_grows_as_the_strut_shortens(paper_gear, vf_maps):
    """MODEL.md section 8 (Figure 5): the stable area grows as L1 falls 1.688 -> 1.388 m -- on the 121 x 121
    map and on a finer 301 x 301 grid (no curves), so the trend is not a grid artefact."""
    coarse = [vf_maps[L1].area(0) for L1 in L1S]
    assert all(b > a for a, b in zip(coarse, coarse[1:], strict=False))
    fine = [stability_map(paper_gear, *VF, nx=301, ny=301, curves=False, strut_outer_length=L1).area(0)
            for L1 in L1S]
    assert all(b > a for a, b in zip(fine, fine[1:], strict=False))
    np.testing.assert_allclose(coarse, fine, rtol=0.03)


def test_every_change_of_stability_between_nodes_is_crossed_by_a_hopf_curve(vf_maps):
    """Neighbouring nodes with a different number of unstable pairs must have a Hopf curve between them
    (an odd number of crossings when the count differs by one)."""
    for L1 in (1.688, 1.388):
        m = vf_maps[L1]
        d = m.diagram
        # the number of unstable pairs, counted directly (the class cannot tell one torsional pair from two)
        VV, FF = np.meshgrid(m.x, m.y)
        n_unstable = np.sum(modes(model_parameters(_gear(), speed=VV, load=FF, strut_outer_length=L1)).pair.real
                            > 0, axis=-1)
        sx = (m.x - d.lo[0]) / (d.hi[0] - d.lo[0])
        sy = (m.y - d.lo[1]) / (d.hi[1] - d.lo[1])
        polys = [np.vstack([c._scaled, c._scaled[:1]]) if c.closed else c._scaled for c in d.curves]
        checked = 0
        for axis in (0, 1):
            a = n_unstable[:, :-1] if axis == 1 else n_unstable[:-1, :]
            b = n_unstable[:, 1:] if axis == 1 else n_unstable[1:, :]
            for iy, ix in zip(*np.nonzero(np.abs(a - b) == 1), strict=True):
                p0 = np.array([sx[ix], sy[iy]])
                p1 = np.array([sx[ix + 1], sy[iy]]) if axis == 1 else np.array([sx[ix], sy[iy + 1]])
                if crossings(np.array([p0, p1]), polys) % 2 == 1:
                    checked += 1
                    continue
                # else the curve passes within the chord error of the polyline (~1e-4) of a node
                near = min(_point_to_polyline(np.array([p0, p1]), c._scaled, c.closed)[0].min() for c in d.curves)
                assert near < 1e-3, (L1, p0, p1)
        assert checked > 100


def crossings(seg: np.ndarray, polys: list[np.ndarray]) -> int:
    """Number of distinct points where the segment meets the polylines (a shared vertex counts once)."""
    ts = [t for P in polys for _, _, t, _ in _segment_intersections(seg, P, False)]
    return len(np.unique(np.round(ts, 9)))


def _gear():
    from calibration.gear import load_gear

    return load_gear("paper-nlg")


def test_paper_points_in_the_V_L1_plane(paper_gear):
    """MODEL.md section 8 (Figure 6), F_z = 160 kN: A, B, C unstable, D stable -- on the map grid too."""
    m = stability_map(paper_gear, ("speed", 100.0, 200.0), ("l1", 1.3, 1.6), nx=3, ny=4, curves=False, load=160e3)
    # grid nodes: V = 100, 150, 200; L1 = 1.3, 1.4, 1.5, 1.6
    cls = classify(paper_gear, {"speed": [148.0, 148.0, 100.0, 200.0], "strut_outer_length": [1.6, 1.3, 1.4, 1.3]},
                   load=160e3)
    assert list(cls > 0) == [True, True, True, False]
    assert m.classification[1, 0] > 0                 # C [100, 1.4]
    assert m.classification[0, 2] == 0                # D [200, 1.3]


def test_map_json_and_area_units(paper_gear):
    m = stability_map(paper_gear, ("speed", 2.0, 200.0), ("C_sh", 0.0, 2000.0), nx=21, ny=11, load=160e3,
                      max_step=0.05)
    d = json.loads(json.dumps(m.to_dict(), allow_nan=False))
    assert d["x"]["name"] == "speed" and d["y"]["name"] == "C_sh" and d["y"]["unit"] == "N m s/rad"
    assert len(d["classification"]) == 11 and len(d["classification"][0]) == 21
    assert set(d) >= {"classification", "least_damping_ratio", "curves", "double_hopf", "classes", "fractions"}
    assert sum(d["fractions"].values()) == pytest.approx(1.0)
    assert m.area(0) + m.area(1) + m.area(2) + m.area(3) == pytest.approx(198.0 * 2000.0)
    for c in d["curves"]:
        assert isinstance(c["closed"], bool) and c["label"] in ("torsional", "lateral")
        assert all(len(p) == 2 for p in c["points"])

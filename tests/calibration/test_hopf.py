"""Hopf analysis: critical speeds, tracking, two-parameter continuation, double-Hopf points.

Truths used: the eigenvalues of the analytic Jacobian (numpy), the count of unstable eigenvalues along a
sweep, a dense-grid sign scan with bisection, and the paper's statements of MODEL.md section 8.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibration.hopf import (
    HopfError,
    ParameterPlane,
    _point_to_polyline,
    critical_speeds,
    critical_values,
    hopf_curves,
    hopf_points_grid,
    track_pairs,
)
from calibration.maps import classify
from calibration.model import model_parameters
from calibration.stability import modes

VF_BOX = (("speed", 2.0, 200.0), ("load", 10e3, 600e3))
VL_BOX = (("speed", 2.0, 250.0), ("strut_outer_length", 1.2, 1.8))
#: A near-crossing of the two shimmy frequencies: at V ~ 47.3 m/s the two pairs come within 0.005 1/s
#: (a 1:1 resonance point nearby in the (V, F_z, C_phi) space), with Hopf crossings 1 m/s apart.
NEAR_CROSSING = {"load": 171147.7, "C_phi": 2645.517}


@pytest.fixture(scope="module")
def vf_diagram(paper_gear):
    return hopf_curves(paper_gear, *VF_BOX, strut_outer_length=1.688)


@pytest.fixture(scope="module")
def vl_diagram(paper_gear):
    return hopf_curves(paper_gear, *VL_BOX, load=160e3)


def _nearest_eig(gear, rows_kw, omega):
    lam = modes(model_parameters(gear, **rows_kw)).eigenvalues
    k = np.argmin(np.abs(lam - 1j * np.asarray(omega)[..., None]), axis=-1)
    return np.take_along_axis(lam, k[..., None], axis=-1)[..., 0]


def _unstable_pairs(gear, V, **cond):
    m = modes(model_parameters(gear, speed=V, **cond))
    return np.sum(m.eigenvalues.real > 0, axis=-1) // 2


# ---------------------------------------------------------------------------------------------
# critical speeds


@pytest.mark.parametrize("cond", [{"load": 160e3, "strut_outer_length": 1.4},
                                  {"load": 100e3, "strut_outer_length": 1.688},
                                  NEAR_CROSSING])
def test_critical_speeds_are_roots_to_1e8(paper_gear, cond):
    found = critical_speeds(paper_gear, (1.0, 250.0), lyapunov=False, **cond)
    assert found
    for c in found:
        assert c.residual < 1e-9                       # |Re lambda| at the root [1/s]
        assert c.bracket[1] - c.bracket[0] <= 1e-8 + 1e-12
        assert c.bracket[0] <= c.speed <= c.bracket[1]
        # the crossing eigenvalue changes sign within +/- 1e-8 m/s, in the reported direction
        omega = 2 * np.pi * c.frequency_hz
        lo, hi = _nearest_eig(paper_gear, dict(speed=np.array([c.speed - 1e-8, c.speed + 1e-8]), **cond), omega)
        if c.direction == "destabilising":
            assert lo.real < 0 < hi.real
        else:
            assert hi.real < 0 < lo.real
        assert abs(hi.imag - omega) < 1e-6 * omega
        assert c.label == ("torsional" if c.torsional_fraction > 0.5 else "lateral")


@pytest.mark.parametrize("cond", [{"load": 160e3, "strut_outer_length": 1.4},
                                  {"load": 200e3, "strut_outer_length": 1.688},
                                  {"load": 50e3, "strut_outer_length": 1.688},
                                  NEAR_CROSSING])
def test_crossings_account_for_every_change_of_stability(paper_gear, cond):
    """The number of unstable pairs on a dense speed grid (no tracking involved) equals the count implied
    by the crossings: n(V) = n(V0) + (#destabilising - #stabilising below V)."""
    found = critical_speeds(paper_gear, (1.0, 250.0), lyapunov=False, **cond)
    V = np.linspace(1.0, 250.0, 24_901)
    roots = np.array([c.speed for c in found])
    if len(roots):
        V = V[np.min(np.abs(V[:, None] - roots[None, :]), axis=1) > 1e-6]
    n = _unstable_pairs(paper_gear, V, **cond)
    step = np.array([1 if c.direction == "destabilising" else -1 for c in found])
    predicted = n[0] + np.array([step[roots < v].sum() for v in V]) if len(roots) else np.full(len(V), n[0])
    np.testing.assert_array_equal(n, predicted)


def test_tracking_through_near_crossing(paper_gear):
    plane = ParameterPlane(paper_gear, [("speed", 1.0, 250.0)], None, NEAR_CROSSING)
    t0 = np.linspace(0.0, 1.0, 400)
    t, tracks = track_pairs(lambda tt: plane.pairs(tt[:, None]), t0)
    assert len(t) > len(t0)                           # the near-crossing forced refinement
    both = np.isfinite(tracks[:, 0]) & np.isfinite(tracks[:, 1])
    gap = np.abs(tracks[both, 0] - tracks[both, 1])
    assert gap.min() < 0.01                           # the two pairs nearly coincide (|lambda| ~ 74 1/s)
    # unambiguous matching everywhere: each track moves less between samples than the distance to the
    # other pair
    a, b = tracks[:-1], tracks[1:]
    ok = np.isfinite(a[:, 0]) & np.isfinite(a[:, 1]) & np.isfinite(b[:, 0]) & np.isfinite(b[:, 1])
    own = np.abs(b[ok][:, [0, 1]] - a[ok][:, [0, 1]])
    cross = np.abs(b[ok][:, [1, 0]] - a[ok][:, [0, 1]])
    assert np.all(own < cross)
    # two crossings of the near-crossing pairs, ~1 m/s apart, as the unstable count says
    found = [c for c in critical_speeds(paper_gear, (40.0, 55.0), lyapunov=False, **NEAR_CROSSING)]
    assert [c.direction for c in found] == ["stabilising", "destabilising"]
    assert 0.5 < found[1].speed - found[0].speed < 1.5


def test_tracking_follows_modes_where_frequency_sorting_swaps_them():
    """Synthetic family: lambda1 = (t - 0.5) + i(10 + 4(t - 0.55)), lambda2 = -0.3 + i(10 - 4(t - 0.55)).
    The frequencies cross at t = 0.55 while lambda1 is unstable; sorted by frequency, the low-frequency
    "pair" would jump from Re = +0.05 to -0.3 there (a spurious crossing). Only t = 0.5 is a Hopf point."""
    def pairs_at(t):
        l1 = (t - 0.5) + 1j * (10 + 4 * (t - 0.55))
        l2 = -0.3 + 1j * (10 - 4 * (t - 0.55))
        P = np.stack([l1, l2, np.full_like(l1, np.nan)], axis=1)
        order = np.argsort(P.imag[:, :2], axis=1)            # by frequency, as modes() reports them
        P[:, :2] = np.take_along_axis(P[:, :2], order, axis=1)
        return P

    t, tracks = track_pairs(pairs_at, np.linspace(0.0, 1.0, 101))
    re = tracks[:, :2].real
    sign_changes = [int(np.sum((re[:-1, j] < 0) != (re[1:, j] < 0))) for j in range(2)]
    assert sorted(sign_changes) == [0, 1]
    j = int(np.argmax(sign_changes))
    k = np.flatnonzero((re[:-1, j] < 0) != (re[1:, j] < 0))[0]
    assert t[k] <= 0.5 <= t[k + 1]
    assert np.max(np.abs(np.diff(tracks[:, :2], axis=0))) < 0.1        # continuous tracks
    naive = pairs_at(t)[:, 0].real
    assert np.sum((naive[:-1] < 0) != (naive[1:] < 0)) == 2   # what sorting alone would report


def test_critical_values_other_parameter(paper_gear):
    """Critical loads at V = 50 m/s, L1 = 1.688 m (MODEL.md section 8: 50 kN stable; 70, 100, 200 kN unstable)."""
    found = critical_values(paper_gear, "load", (10e3, 600e3), speed=50.0, strut_outer_length=1.688,
                            lyapunov=False)
    first = found[0]
    assert first.direction == "destabilising" and 50e3 < first.value < 70e3
    # between the first crossing and 200 kN the straight rolling never regains stability
    n = _unstable_pairs(paper_gear, 50.0, load=np.linspace(first.value + 1.0, 200e3, 500), strut_outer_length=1.688)
    assert np.all(n >= 1)
    assert list(classify(paper_gear, {"load": [50e3, 70e3, 100e3, 200e3]}, speed=50.0,
                         strut_outer_length=1.688) > 0) == [False, True, True, True]


# ---------------------------------------------------------------------------------------------
# two-parameter Hopf curves


def test_paper_V_Fz_plane_closed_torsional_and_open_lateral(vf_diagram):
    """MODEL.md section 8 (Figure 3): a closed torsional and an open lateral Hopf curve meeting at
    double-Hopf points."""
    closed = [c for c in vf_diagram.curves if c.closed]
    open_ = [c for c in vf_diagram.curves if not c.closed]
    assert len(closed) == 1 and closed[0].label == "torsional"
    assert len(open_) >= 1 and any(c.label == "lateral" for c in open_)
    lateral = next(c for c in open_ if c.label == "lateral")
    assert lateral.ends == ("boundary", "boundary")
    assert len(vf_diagram.double_hopf) >= 2
    ic = vf_diagram.curves.index(closed[0])
    il = vf_diagram.curves.index(lateral)
    plane = ParameterPlane_from(vf_diagram)
    for d in vf_diagram.double_hopf:
        assert set(d.curves) == {ic, il}
        s = plane.to_scaled(d.point)[None, :]
        for c in (closed[0], lateral):
            dist, _ = _point_to_polyline(s, c._scaled, c.closed)
            assert dist[0] < 1e-3


def ParameterPlane_from(diagram):  # noqa: N802 -- a small helper named for what it returns
    from calibration.gear import load_gear

    return ParameterPlane(load_gear(diagram.gear), list(zip(diagram.names, diagram.lo, diagram.hi, strict=True)),
                          diagram.variant, diagram.fixed)


@pytest.mark.parametrize("which", ["vf", "vl"])
def test_every_curve_point_satisfies_the_hopf_condition(which, vf_diagram, vl_diagram, paper_gear):
    diagram = vf_diagram if which == "vf" else vl_diagram
    plane = ParameterPlane_from(diagram)
    assert diagram.curves
    for c in diagram.curves:
        m = modes(plane.params(c._scaled))
        lam = m.eigenvalues
        k = np.argmin(np.abs(lam - 1j * c.omega[:, None]), axis=1)
        z = lam[np.arange(len(lam)), k]
        assert np.max(np.abs(z.real) / np.abs(z)) < 1e-10
        assert np.max(np.abs(z.imag - c.omega) / c.omega) < 1e-10
        # the label along the curve is the modes() label of that pair
        j = np.argmin(np.nan_to_num(np.abs(m.pair - z[:, None]), nan=np.inf), axis=1)
        frac = m.torsional_fraction[np.arange(len(j)), j]
        np.testing.assert_allclose(c.torsional_fraction, frac, atol=1e-6)
        # resolution: consecutive points at most max_step apart (box units)
        P = np.vstack([c._scaled, c._scaled[:1]]) if c.closed else c._scaled
        assert np.max(np.linalg.norm(np.diff(P, axis=0), axis=1)) <= diagram.stats["max_step"] * (1 + 1e-9)
        # open curves end on the box boundary
        if not c.closed and c.ends == ("boundary", "boundary"):
            for end in (c._scaled[0], c._scaled[-1]):
                assert np.min(np.minimum(np.abs(end), np.abs(end - 1.0))) < 1e-12


def test_continuation_and_dense_grid_bisection_find_the_same_curves(paper_gear, vf_diagram):
    n = 121
    grid = hopf_points_grid(paper_gear, *VF_BOX, n=n, strut_outer_length=1.688)
    assert len(grid.points) > 100
    spacing = 1.0 / (n - 1)
    d_best = np.full(len(grid.points), np.inf)
    om_err = np.full(len(grid.points), np.inf)
    for c in vf_diagram.curves:
        d, k = _point_to_polyline(grid.scaled, c._scaled, c.closed)
        om = c.omega[np.minimum(k, len(c.omega) - 1)]
        better = d < d_best
        d_best[better] = d[better]
        om_err[better] = np.abs(om[better] - grid.omega[better]) / grid.omega[better]
    assert np.max(d_best) < 1e-3          # every dense-scan crossing lies on a continued curve ...
    assert np.max(om_err) < 0.02          # ... of the same mode
    for c in vf_diagram.curves:          # and every continued point is near a dense-scan crossing
        d = np.min(np.linalg.norm(c._scaled[:, None, :] - grid.scaled[None, :, :], axis=2), axis=1)
        assert np.max(d) < np.sqrt(2) * spacing


def test_double_hopf_points_to_1e6_relative(paper_gear, vf_diagram):
    """At each double-Hopf point both pairs are on the imaginary axis; a one-parameter sweep in V at
    the point's load finds both crossings at the point's speed (independent of the 2-D solver)."""
    for d in vf_diagram.double_hopf:
        V, F = d.point
        lam = modes(model_parameters(paper_gear, speed=V, load=F, strut_outer_length=1.688)).eigenvalues
        for om in d.omega:
            z = lam[np.argmin(np.abs(lam - 1j * om))]
            assert abs(z.real) / abs(z) < 1e-10
        found = critical_values(paper_gear, "speed", (V - 1.0, V + 1.0), load=F, strut_outer_length=1.688,
                                lyapunov=False, samples=64)
        speeds = sorted(c.value for c in found if abs(c.value - V) < 1e-3)
        assert len(speeds) == 2
        assert max(abs(s - V) for s in speeds) < 1e-6 * V
        freqs = sorted(2 * np.pi * c.frequency_hz for c in found if abs(c.value - V) < 1e-3)
        np.testing.assert_allclose(freqs, d.omega, rtol=1e-6)


def test_paper_V_L1_plane_points(vl_diagram, paper_gear):
    """MODEL.md section 8 (Figure 6): A [148, 1.6], B [148, 1.3], C [100, 1.4] unstable, D [200, 1.3] stable;
    and the Hopf curves of the plane separate D from the other three (every segment from D to A, B or C
    crosses a Hopf curve)."""
    pts = {"A": (148.0, 1.6), "B": (148.0, 1.3), "C": (100.0, 1.4), "D": (200.0, 1.3)}
    cls = classify(paper_gear, {"speed": [p[0] for p in pts.values()], "l1": [p[1] for p in pts.values()]},
                   load=160e3)
    assert dict(zip(pts, (int(c) for c in cls), strict=True))["D"] == 0
    assert all(int(c) > 0 for c, name in zip(cls, pts, strict=True) if name != "D")
    plane = ParameterPlane_from(vl_diagram)
    from calibration.hopf import _segment_intersections

    polys = [np.vstack([c._scaled, c._scaled[:1]]) if c.closed else c._scaled for c in vl_diagram.curves]
    d = plane.to_scaled(np.array(pts["D"]))
    for name in "ABC":
        seg = np.array([d, plane.to_scaled(np.array(pts[name]))])
        ts = [t for P in polys for _, _, t, _ in _segment_intersections(seg, P, False)]
        assert len(np.unique(np.round(ts, 9))) % 2 == 1     # an odd number of Hopf crossings from D


def test_small_closed_curve_inside_one_scan_cell_is_found(paper_gear):
    """With C_sh = 1070 N m s/rad the closed curve shrinks to about 0.012 x 0.026 of the box: inside one
    cell of a 31 x 31 scan, so no scan edge sees a sign change; the extremum search still finds it."""
    kw = dict(strut_outer_length=1.688, C_sh=1070.0, scan=31)
    without = hopf_curves(paper_gear, *VF_BOX, islands=False, **kw)
    with_ = hopf_curves(paper_gear, *VF_BOX, islands=True, **kw)
    small = [c for c in with_.curves if c.closed]
    assert len(small) == 1 and not any(c.closed for c in without.curves)
    extent = np.ptp(small[0]._scaled, axis=0)
    assert np.all(extent < 1.0 / 30)
    plane = ParameterPlane_from(with_)
    lam = modes(plane.params(small[0]._scaled)).eigenvalues
    z = lam[np.arange(len(lam)), np.argmin(np.abs(lam - 1j * small[0].omega[:, None]), axis=1)]
    assert np.max(np.abs(z.real) / np.abs(z)) < 1e-10


@pytest.mark.parametrize("axes,cond", [
    ((("speed", 2.0, 200.0), ("C_sh", 0.0, 2000.0)), {"load": 160e3, "strut_outer_length": 1.688}),
    ((("speed", 2.0, 200.0), ("pressure", 0.6, 1.4)), {"load": 160e3, "strut_outer_length": 1.5}),
])
def test_other_planes(paper_gear, axes, cond):
    diagram = hopf_curves(paper_gear, *axes, max_step=0.02, **cond)
    assert diagram.curves
    plane = ParameterPlane_from(diagram)
    for c in diagram.curves:
        lam = modes(plane.params(c._scaled)).eigenvalues
        z = lam[np.arange(len(lam)), np.argmin(np.abs(lam - 1j * c.omega[:, None]), axis=1)]
        assert np.max(np.abs(z.real) / np.abs(z)) < 1e-10


def test_bad_requests(paper_gear):
    with pytest.raises(HopfError):
        hopf_curves(paper_gear, ("speed", 2, 200), ("speed", 1, 3))
    with pytest.raises(HopfError):
        hopf_curves(paper_gear, ("nonsense", 2, 200), ("load", 1e4, 6e5))
    with pytest.raises(HopfError):
        hopf_curves(paper_gear, ("speed", 200, 2), ("load", 1e4, 6e5))
    with pytest.raises(HopfError):
        hopf_curves(paper_gear, ("speed", 2, 200), ("g", -1, 1))
    with pytest.raises(HopfError):
        hopf_curves(paper_gear, ("speed", 2, 200), ("load", 1e4, 6e5), load=1e5)
    with pytest.raises(ValueError):
        critical_speeds(paper_gear, (-1.0, 10.0))


def test_compiled_and_python_correctors_agree(paper_gear, monkeypatch, vf_diagram):
    import calibration.hopf.defining as defining

    monkeypatch.setattr(defining, "_COMPILED_CORRECTOR", False)
    slow = hopf_curves(paper_gear, *VF_BOX, strut_outer_length=1.688)
    assert [(c.closed, len(c.points)) for c in slow.curves] == [(c.closed, len(c.points)) for c in vf_diagram.curves]
    for a, b in zip(slow.curves, vf_diagram.curves, strict=True):
        np.testing.assert_allclose(a._scaled, b._scaled, atol=1e-9)
        np.testing.assert_allclose(a.omega, b.omega, rtol=1e-10)


def test_critical_strut_lengths_account_for_stability(paper_gear):
    """A sweep in L1 (a parameter that changes K_phi, K_theta: the general path) at V = 148 m/s, 160 kN."""
    found = critical_values(paper_gear, "l1", (1.2, 1.8), speed=148.0, load=160e3, lyapunov=False)
    assert found and all(c.residual < 1e-9 for c in found)
    L = np.linspace(1.2, 1.8, 3001)
    roots = np.array([c.value for c in found])
    L = L[np.min(np.abs(L[:, None] - roots[None, :]), axis=1) > 1e-7]
    m = modes(model_parameters(paper_gear, speed=148.0, load=160e3, strut_outer_length=L))
    n = np.sum(m.eigenvalues.real > 0, axis=-1) // 2
    step = np.array([1 if c.direction == "destabilising" else -1 for c in found])
    np.testing.assert_array_equal(n, n[0] + np.array([step[roots < v].sum() for v in L]))
    assert n[np.argmin(np.abs(L - 1.6))] > 0 and n[np.argmin(np.abs(L - 1.3))] > 0   # points A and B

"""Hopf bifurcations of straight rolling: critical speeds, two-parameter Hopf curves, double-Hopf points.

A shimmy mode goes unstable where a complex pair of the linearisation at straight rolling (MODEL.md
section 7) crosses the imaginary axis, lambda = +/- i omega: a Hopf bifurcation of the nonlinear model.
This module finds those points

* along one parameter (:func:`critical_values`, :func:`critical_speeds`): every crossing in a range,
  as a root of Re lambda of the *tracked* pair (consecutive samples matched by minimal eigenvalue
  distance, refined where the matching is ambiguous) to 1e-10 of the parameter, with Brent's method and
  the analytic eigenvalue derivative d lambda/dp = w^H (dA/dp) v / (w^H v) [Kuznetsov 2004, Sec. 10.2]
  for the direction (destabilising / stabilising);
* in a plane of two parameters (:func:`hopf_curves`): every Hopf curve in a box, by pseudo-arclength
  continuation of the Hopf defining system, seeded from a coarse scan, with double-Hopf points;
* :func:`hopf_points_grid`: the dense-grid-plus-bisection reference of the same curves (used by the
  tests and the benchmark).

Defining system (continuation)
------------------------------
Unknowns ``y = (s1, s2, omega)``: the two parameters scaled to the box, ``s = (p - lo)/(hi - lo)``,
so that V [m/s], F_z [N] and L1 [m] are comparable, and the Hopf frequency omega [rad/s]. With
``M = A(p) - i omega I`` (A the 6 x 6 analytic Jacobian of :func:`calibration.model.jacobian`) the
complex bordered system [Govaerts 2000, Sec. 4; MatCont's minimally augmented Hopf system]

    [ M    b ] [v]   [0]
    [ c^H  0 ] [g] = [1]

defines a scalar g(s, omega) that vanishes exactly when i omega is an eigenvalue of A; b and c are
the left and right null vectors at the previous point. ``Re g = Im g = 0`` are two real equations in
three unknowns: a curve. Derivatives are exact in g: dg/dz = -w^H (dM/dz) v with w from the adjoint
bordered system, so dg/domega = i w^H v and dg/ds_k = -w^H (dA/ds_k) v (dA/ds_k by a central
difference of the analytic Jacobian, step 1e-6 of the box).

Why this rather than Re lambda(s1, s2) = 0 of a tracked pair: (i) omega is an unknown, so two Hopf
curves of *different* pairs are disjoint in (s1, s2, omega) space -- a double-Hopf point, where the
curves cross in the plane, is a regular point of both and the corrector cannot jump to the other
curve; (ii) no eigen-decomposition and no pair matching per corrector iteration (a 7 x 7 complex
solve, batched over every branch being continued), so near-crossings of the two shimmy frequencies
do not matter; (iii) g is smooth, with a regular Jacobian wherever the pair is simple and crosses
transversally. The arclength constraint is taken in the parameter plane, ``t_p . (s - s_pred) = 0``
with the unit plane tangent t_p; this is regular because a Hopf curve's projection onto the plane is
regular wherever dg/domega != 0 (omega > 0), and it makes the step size a length in the box.

Predictor and corrector: a second-order predictor ``y + h t + h^2/2 k`` (t the tangent, the cross
product of the two rows of the real Jacobian of (Re g, Im g); k its change per unit length over the
last step), then Newton on (Re g, Im g, arclength). A point is accepted when |lambda - i omega|,
estimated as |g|/|dg/domega|, is below ``G_TOL max(omega, 1)`` (1e-11 relative) after a Newton step;
Newton is batched over all branches (compiled, one lane after the other, when both axes set model
columns directly -- speed, load, C_sh, pressures, ...; numpy-batched otherwise, e.g. for L1, which
changes K_phi and K_theta through Eqs. 19-20).

Step-size control: a step is accepted when Newton converges in at most 6 iterations, the new point
lies within 2.5 steps of the old, the tangent turned by less than ``max_angle`` and omega changed by
less than 10 %; else the step is halved. Steps grow by 1.5 after easy steps, up to
``max_step cos(max_angle)``, so that the chord between consecutive points -- the resolution of the
curves -- stays below ``max_step`` (box units). A branch ends when it reaches the box boundary (its end
point is solved *on* the boundary, with the arclength equation replaced by ``s_k = 0`` or ``1``) or when
the two branches grown from a seed meet (the curve is closed: their tips approach each other, are
slowed down so as not to pass, and join when less than ``max_step`` apart).

Seeding: a ``scan x scan`` grid of the box; every grid edge where the real part of a pair (matched
between the two nodes by minimal distance) changes sign gives a Hopf point (corrected on the edge);
pairs whose real part has a discrete local extremum near zero are refined by a local optimisation, so
that closed curves smaller than a grid cell are found too. Continuation proceeds from uncovered seeds
until every seed lies on a computed curve.

Modules
-------
``plane`` the parameter box (:class:`ParameterPlane`: scaled coordinates -> parameter rows, Jacobians, pairs);
``sweep`` one-parameter sweeps (:func:`track_pairs`, :func:`critical_values`, :func:`critical_speeds`,
:class:`Crossing`); ``defining`` the bordered defining system and its compiled Newton kernels; ``curves`` the
two-parameter results (:class:`HopfCurve`, :class:`DoubleHopf`, :class:`HopfDiagram`), seeds, continuation
(:func:`hopf_curves`) and double-Hopf points; ``grid`` the dense-grid reference (:func:`hopf_points_grid`,
:class:`GridHopfPoints`). Every public name is re-exported here: import it from ``calibration.hopf``.

References
----------
Kuznetsov, Y. A. (2004). Elements of Applied Bifurcation Theory, 3rd ed., Springer (Sec. 10.2.2,
Hopf continuation; Sec. 8.6, double Hopf).
Govaerts, W. (2000). Numerical Methods for Bifurcations of Dynamical Equilibria, SIAM.
Dhooge, A., Govaerts, W., Kuznetsov, Y. A. (2003). MATCONT, ACM TOMS 29(2):141-164.
"""

from __future__ import annotations

from calibration.hopf.curves import (  # noqa: F401 -- the private two are imported by the tests
    DoubleHopf,
    HopfCurve,
    HopfDiagram,
    _point_to_polyline,
    _segment_intersections,
    hopf_curves,
)
from calibration.hopf.defining import G_TOL  # noqa: F401 -- the points' tolerance, a public constant
from calibration.hopf.grid import GridHopfPoints, hopf_points_grid
from calibration.hopf.plane import HopfError, ParameterPlane
from calibration.hopf.sweep import Crossing, critical_speeds, critical_values, track_pairs
from calibration.parameters import canonical_parameter, condition_kwargs, parameter_unit

__all__ = [
    "Crossing", "DoubleHopf", "GridHopfPoints", "HopfCurve", "HopfDiagram", "HopfError",
    "ParameterPlane", "canonical_parameter", "condition_kwargs", "critical_speeds", "critical_values", "hopf_curves",
    "hopf_points_grid", "parameter_unit", "track_pairs",
]

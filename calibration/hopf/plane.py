"""The parameter box of the Hopf analysis: scaled coordinates -> model parameter rows, analytic Jacobians at
straight rolling and their oscillatory eigenvalue pairs (MODEL.md section 7).

Scaled coordinates ``s = (p - lo)/(hi - lo)`` in [0, 1] per axis make V [m/s], F_z [N] and L1 [m] comparable
(the box of :func:`calibration.hopf.hopf_curves`, the range of :func:`calibration.hopf.critical_values`).
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Iterator, Mapping, Sequence
from typing import Any

import numpy as np

from calibration.gear import Gear
from calibration.model import IDX, ModelParameters, check_finite, jacobian, model_parameters
from calibration.parameters import PLANE_CONDITIONS, ParameterError, canonical_parameter
from calibration.parameters import model_kwargs as _model_kwargs

_ITH, _IPH = IDX["I_theta"], IDX["I_phi"]
#: A bad request to the Hopf analysis (unknown parameter, empty box, ...).
HopfError = ParameterError


class ParameterPlane:
    """Two (or one) parameters of the model over a box, everything else fixed.

    Scaled coordinates ``s = (p - lo)/(hi - lo)`` in [0, 1] per axis. Rows of the parameter matrix
    are built by :func:`calibration.model.model_parameters`; when a parameter sets exactly one model
    column (speed -> V, load -> F_z, C_sh, p_L, ...), which is checked numerically, rows are built by
    copying a base row and setting that column (no re-validation per corrector step).

    Parameters
    ----------
    gear : Gear
        The gear.
    axes : sequence of (name, lo, hi)
        Parameter names (see :func:`canonical_parameter`) and box bounds [SI units].
    variant : str, optional
        Model variant; default the gear's.
    conditions : mapping, optional
        Fixed conditions and overrides: ``speed``, ``load``, ``strut_outer_length``, ``pressure`` or any
        gear-file key/switch [SI units].

    Attributes
    ----------
    names : tuple[str, ...]
        Canonical parameter names.
    lo, hi : numpy.ndarray
        Box bounds [SI units].
    n_rows : int
        Number of parameter rows evaluated so far (Jacobians and eigenvalue problems), for benchmarks.
    """

    def __init__(self, gear: Gear, axes: Sequence[tuple[str, float, float]], variant: str | None = None,
                 conditions: Mapping[str, Any] | None = None) -> None:
        self.gear = gear
        self.variant = variant or gear.variant
        self.names = tuple(canonical_parameter(a[0]) for a in axes)
        if len(set(self.names)) != len(self.names):
            raise HopfError(f"the parameters must differ, got {', '.join(self.names)}")
        self.lo = np.array([float(a[1]) for a in axes])
        self.hi = np.array([float(a[2]) for a in axes])
        for name, lo, hi in zip(self.names, self.lo, self.hi, strict=True):
            if not (math.isfinite(lo) and math.isfinite(hi) and hi > lo):
                raise HopfError(f"{name}: expected a range lo:hi with lo < hi, got {lo:g}:{hi:g}")
        fixed: dict[str, Any] = {}
        for key, value in (conditions or {}).items():
            if value is None:
                continue
            canon = canonical_parameter(key)
            if canon in self.names:
                raise HopfError(f"{key} is a plane parameter; it cannot also be fixed")
            fixed.update(_model_kwargs(canon, value) if canon not in PLANE_CONDITIONS else {canon: value})
        if "pressure" in self.names and ({"p_L", "p_R"} & set(fixed)):
            raise HopfError("pressure sets p_L and p_R; do not fix them as well")
        self.fixed = fixed
        self.n_rows = 0
        # validate the box: every corner and the centre (ranges are intervals, the model checks are bounds), and
        # the model's evaluation there (a ConditionError naming the condition where it is not finite)
        # and, in the same model evaluation, the probes of _detect_direct
        n = len(self.names)
        corners = np.array([*itertools.product(*[(0.0, 1.0)] * n), [0.5] * n])
        probes = self._probes()
        built = self._build_slow(np.concatenate([corners, *probes]))
        rows = built[:len(corners)]
        check_finite(rows, jacobian(ModelParameters(rows, (rows.shape[0],), self.variant, gear.name)))
        self._direct = self._detect_direct(rows[-1], np.split(built[len(corners):], n))

    # physical <-> scaled
    def to_physical(self, s: np.ndarray) -> np.ndarray:
        """Scaled coordinates ``s`` (..., n) [-] -> parameter values [SI units]."""
        return self.lo + np.asarray(s) * (self.hi - self.lo)

    def to_scaled(self, p: np.ndarray) -> np.ndarray:
        """Parameter values ``p`` (..., n) [SI units] -> scaled coordinates [-]."""
        return (np.asarray(p) - self.lo) / (self.hi - self.lo)

    def _kwargs(self, p: np.ndarray) -> dict[str, Any]:
        kw = dict(self.fixed)
        for j, name in enumerate(self.names):
            kw.update(_model_kwargs(name, p[:, j]))
        return kw

    def _build_slow(self, s: np.ndarray) -> np.ndarray:
        p = self.to_physical(np.atleast_2d(s))
        return model_parameters(self.gear, variant=self.variant, **self._kwargs(p)).values

    def _probes(self) -> list[np.ndarray]:
        """Per axis j, two scaled points (0.2 and 0.9 along j, the centre along the others) [-]."""
        mid = np.full((1, len(self.names)), 0.5)
        out = []
        for j in range(len(self.names)):
            probe = np.repeat(mid, 2, axis=0)
            probe[:, j] = (0.2, 0.9)
            out.append(probe)
        return out

    def _detect_direct(self, base: np.ndarray, probe_rows: list[np.ndarray]) -> list[list[int]] | None:
        """The model columns each axis sets directly (its value and nothing else), or None when an axis also
        moves derived columns; ``base`` is the row at the box centre and ``probe_rows`` the rows at
        :meth:`_probes`."""
        cols: list[list[int]] = []
        for j, probe in enumerate(self._probes()):
            rows = probe_rows[j]
            changed = np.flatnonzero(np.any(rows != base, axis=0))
            values = self.to_physical(probe)[:, j]
            if len(changed) == 0 or not all(np.array_equal(rows[:, c], values) for c in changed):
                return None
            cols.append([int(c) for c in changed])
        self._base = base
        return cols

    def rows(self, s: np.ndarray, count: bool = True) -> np.ndarray:
        """Parameter matrix ``(n, NP)`` at scaled points ``s`` of shape (n, len(names)) [-].

        ``count`` adds the rows to :attr:`n_rows`.
        """
        s = np.atleast_2d(np.asarray(s, dtype=float))
        if count:
            self.n_rows += s.shape[0]
        if self._direct is None:
            return self._build_slow(s)
        p = self.to_physical(s)
        values = np.repeat(self._base[None, :], s.shape[0], axis=0)
        for j, cols in enumerate(self._direct):
            for c in cols:
                values[:, c] = p[:, j]
        return values

    @property
    def direct_columns(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """(base row, column indices (n_axes, 2), number of columns per axis) when every axis sets model
        columns directly (the compiled corrector's fast path), else None."""
        if self._direct is None:
            return None
        cols = np.full((len(self._direct), 2), -1, dtype=np.int64)
        for j, c in enumerate(self._direct):
            cols[j, :len(c)] = c
        return self._base, cols, np.array([len(c) for c in self._direct], dtype=np.int64)

    def params(self, s: np.ndarray) -> ModelParameters:
        """:class:`ModelParameters` at scaled points ``s`` (n, len(names)) [-]."""
        values = self.rows(s)
        return ModelParameters(values, (values.shape[0],), self.variant, self.gear.name)

    def jacobians(self, s: np.ndarray) -> np.ndarray:
        """Analytic Jacobians (n, 6, 6) [1/s] at straight rolling at scaled points ``s`` [-]; a
        :class:`ConditionError` names a point where one is not finite."""
        params = self.params(s)
        J = jacobian(params)
        check_finite(params.values, J)
        return J

    def pairs(self, s: np.ndarray) -> np.ndarray:
        """Oscillatory eigenvalues [1/s] (Im > 0 members, by frequency, NaN-padded) (n, 3) at scaled points
        ``s`` [-]."""
        return _pairs_of(np.linalg.eigvals(self.jacobians(s)))

    def grid_pairs(self, nx: int, ny: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The pairs (:meth:`pairs`) on the ``nx`` by ``ny`` grid of the box: the grid's scaled coordinates
        ``sx`` (nx,) and ``sy`` (ny,) [-] and the pairs (ny, nx, 3) [1/s]."""
        sx = np.linspace(0.0, 1.0, nx)
        sy = np.linspace(0.0, 1.0, ny)
        SX, SY = np.meshgrid(sx, sy)
        return sx, sy, self.pairs(np.column_stack([SX.ravel(), SY.ravel()])).reshape(ny, nx, 3)


def sign_change_edges(P: np.ndarray) -> Iterator[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray,
                                                       np.ndarray, np.ndarray]]:
    """The grid edges on which a matched pair's real part changes sign: the edges along x (axis 1 of the
    grid), then those along y (axis 0).

    ``P`` holds the pairs (ny, nx, 3) [1/s] of :meth:`ParameterPlane.grid_pairs`; those at an edge's two ends
    are matched by nearest eigenvalue. Yields per axis ``(axis, A, Bm, e_idx, j_idx, iy, ix)``: the pairs at
    the edges' first ends A (E, 3), the matched pairs at their second ends Bm (E, 3), the sign changes as edge
    indices ``e_idx`` and pair indices ``j_idx``, and the grid node (``iy``, ``ix``) of each change's first end.
    """
    ny, nx, _ = P.shape
    for axis in (1, 0):
        a = P[:, :-1] if axis == 1 else P[:-1, :]
        b = P[:, 1:] if axis == 1 else P[1:, :]
        A = a.reshape(-1, 3)
        B = b.reshape(-1, 3)
        dist = np.abs(A[:, :, None] - B[:, None, :])
        dist = np.where(np.isnan(dist), np.inf, dist)
        k = np.argmin(dist, axis=2)
        Bm = np.take_along_axis(B, k, axis=1)
        hit = np.isfinite(A.real) & np.isfinite(Bm.real) & ((A.real < 0) != (Bm.real < 0))
        e_idx, j_idx = np.nonzero(hit)
        iy, ix = np.unravel_index(e_idx, (ny, nx - 1) if axis == 1 else (ny - 1, nx))
        yield axis, A, Bm, e_idx, j_idx, iy, ix


def _pairs_of(eig: np.ndarray) -> np.ndarray:
    """(n, 6) eigenvalues -> (n, 3) Im > 0 members sorted by frequency, NaN-padded."""
    eig = np.asarray(eig)
    im = eig.imag
    pos = im > 1e-9 * (np.abs(eig) + 1e-300)
    key = np.where(pos, im, np.inf)
    order = np.argsort(key, axis=-1)[..., :3]
    out = np.take_along_axis(eig, order, axis=-1).astype(complex)
    ok = np.take_along_axis(pos, order, axis=-1)
    out[~ok] = np.nan
    return out


def _torsional_fraction(v: np.ndarray, rows: np.ndarray) -> np.ndarray:
    """Torsional kinetic-energy fraction |v_theta|^2 I_theta / (... + |v_phi|^2 I_phi) (MODEL.md section 7)."""
    et = np.abs(v[..., 0]) ** 2 * rows[..., _ITH]
    ep = np.abs(v[..., 2]) ** 2 * rows[..., _IPH]
    return et / (et + ep)

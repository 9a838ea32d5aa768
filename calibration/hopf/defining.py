"""The Hopf defining system, batched over lanes: the bordered system and its Newton corrector.

With M = A(p) - i omega I, the complex bordered system [Govaerts 2000, Sec. 4]

    [ M    b ] [v]   [0]
    [ c^H  0 ] [g] = [1]

defines g(s, omega), zero exactly where i omega is an eigenvalue of A; dg/dz = -w^H (dM/dz) v from the adjoint
system. The compiled kernels (numba) solve it lane after lane when both axes set model columns directly; the
numpy path covers every other plane (see the package docstring of :mod:`calibration.hopf`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from calibration.hopf.plane import ParameterPlane
from calibration.model import ModelParameters, jacobian, jacobian_point

_FD_STEP = 1e-6          # central-difference step of dA/ds, box units
#: Hopf-condition tolerance of every computed point: |lambda - i omega| < G_TOL max(omega, 1) [1/s],
#: with |lambda - i omega| estimated as |g|/|dg/domega| from the bordered system (:func:`_eig_distance`).
G_TOL = 1e-11
#: Use the compiled corrector where the plane allows it (tests switch it off to compare both paths).
_COMPILED_CORRECTOR = True
_EYE6 = np.eye(6)


@dataclass
class _Eval:
    """The bordered Hopf system at K points (lanes)."""

    g: np.ndarray          # (K,) complex
    dg: np.ndarray         # (K, 3) complex: d/ds1, d/ds2, d/domega
    v: np.ndarray          # (K, 6) right null vector (approx.)
    w: np.ndarray          # (K, 6) left null vector (approx.)
    rows: np.ndarray       # (K, NP) parameter rows


@njit(cache=True)
def _solve_small(M: np.ndarray, r: np.ndarray) -> np.ndarray:
    """Solve M x = r for a small dense complex matrix by Gaussian elimination with partial pivoting."""
    n = M.shape[0]
    a = M.copy()
    x = r.copy()
    for col in range(n):
        piv = col
        best = abs(a[col, col])
        for i in range(col + 1, n):
            if abs(a[i, col]) > best:
                best = abs(a[i, col])
                piv = i
        if piv != col:
            for j in range(n):
                tmp = a[col, j]
                a[col, j] = a[piv, j]
                a[piv, j] = tmp
            tmp = x[col]
            x[col] = x[piv]
            x[piv] = tmp
        d = a[col, col]
        for i in range(col + 1, n):
            f = a[i, col] / d
            if f != 0:
                for j in range(col, n):
                    a[i, j] -= f * a[col, j]
                x[i] -= f * x[col]
    for i in range(n - 1, -1, -1):
        acc = x[i]
        for j in range(i + 1, n):
            acc -= a[i, j] * x[j]
        x[i] = acc / a[i, i]
    return x


@njit(cache=True)
def _bordered_solve(A: np.ndarray, omega: float, b: np.ndarray, c: np.ndarray, Bd: np.ndarray, BdH: np.ndarray,
                    rhs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Solve the bordered Hopf system [[A - i omega I, b], [c^H, 0]] x = e_7 and its adjoint (workspaces Bd, BdH)."""
    for i in range(6):
        for j in range(6):
            Bd[i, j] = A[i, j]
        Bd[i, i] -= 1j * omega
        Bd[i, 6] = b[i]
        Bd[6, i] = np.conj(c[i])
    Bd[6, 6] = 0.0
    for i in range(7):
        for j in range(7):
            BdH[i, j] = np.conj(Bd[j, i])
    return _solve_small(Bd, rhs), _solve_small(BdH, rhs)


@njit(cache=True)
def _bordered_kernel(A_all: np.ndarray, omega: np.ndarray, b: np.ndarray, c: np.ndarray,
                     h: float):  # noqa: ANN202
    """Bordered Hopf system for K lanes; A_all (5K, 6, 6) = A at s, s +/- h e1, s +/- h e2 (blocks of K)."""
    K = omega.shape[0]
    g = np.empty(K, dtype=np.complex128)
    dg = np.empty((K, 3), dtype=np.complex128)
    V = np.empty((K, 6), dtype=np.complex128)
    W = np.empty((K, 6), dtype=np.complex128)
    Bd = np.zeros((7, 7), dtype=np.complex128)
    BdH = np.zeros((7, 7), dtype=np.complex128)
    rhs = np.zeros(7, dtype=np.complex128)
    rhs[6] = 1.0
    for k in range(K):
        x, xh = _bordered_solve(A_all[k], omega[k], b[k], c[k], Bd, BdH, rhs)
        g[k] = x[6]
        wv = 0.0 + 0.0j
        for i in range(6):
            V[k, i] = x[i]
            W[k, i] = xh[i]
            wv += np.conj(xh[i]) * x[i]
        for m in range(2):
            acc = 0.0 + 0.0j
            p = A_all[(1 + 2 * m) * K + k]
            q = A_all[(2 + 2 * m) * K + k]
            for i in range(6):
                row = 0.0 + 0.0j
                for j in range(6):
                    row += (p[i, j] - q[i, j]) * x[j]
                acc += np.conj(xh[i]) * row
            dg[k, m] = -acc / (2.0 * h)
        dg[k, 2] = 1j * wv
    return g, dg, V, W


@njit(cache=True)
def _newton_direct_kernel(base: np.ndarray, cols: np.ndarray, ncols: np.ndarray, plo: np.ndarray,
                          pspan: np.ndarray, Y0: np.ndarray, N: np.ndarray, C: np.ndarray, B: np.ndarray,
                          Cv: np.ndarray, max_iter: int, tol: float, gtol: float, clip_lo: float, clip_hi: float,
                          h: float):  # noqa: ANN202
    """Compiled :func:`_newton` for planes whose axes set model columns directly (speed, load, C_sh, ...).

    Same iteration, same convergence test and outputs as the batched Python path, one lane after the
    other, with :func:`calibration.model.jacobian_point` for the five Jacobians of each evaluation.
    """
    K = Y0.shape[0]
    Y = Y0.copy()
    conv = np.zeros(K, dtype=np.bool_)
    iters = np.zeros(K, dtype=np.int64)
    G = np.empty(K, dtype=np.complex128)
    DG = np.empty((K, 3), dtype=np.complex128)
    V = np.empty((K, 6), dtype=np.complex128)
    W = np.empty((K, 6), dtype=np.complex128)
    row = np.empty(base.shape[0])
    A5 = np.empty((5, 6, 6))
    Bd = np.zeros((7, 7), dtype=np.complex128)
    BdH = np.zeros((7, 7), dtype=np.complex128)
    rhs = np.zeros(7, dtype=np.complex128)
    rhs[6] = 1.0
    J = np.empty((3, 3))
    F = np.empty(3)
    n_eval = 0
    for k in range(K):
        y = Y[k].copy()
        last = np.inf
        for it in range(max_iter + 1):
            for m in range(5):
                s0 = y[0] + (h if m == 1 else (-h if m == 2 else 0.0))
                s1 = y[1] + (h if m == 3 else (-h if m == 4 else 0.0))
                row[:] = base
                for a in range(2):
                    val = plo[a] + (s0 if a == 0 else s1) * pspan[a]
                    for q in range(ncols[a]):
                        row[cols[a, q]] = val
                jacobian_point(row, A5[m])
            n_eval += 1
            x, xh = _bordered_solve(A5[0], y[2], B[k], Cv[k], Bd, BdH, rhs)
            g = x[6]
            wv = 0.0 + 0.0j
            for i in range(6):
                V[k, i] = x[i]
                W[k, i] = xh[i]
                wv += np.conj(xh[i]) * x[i]
            G[k] = g
            for mm in range(2):
                acc = 0.0 + 0.0j
                for i in range(6):
                    r_ = 0.0 + 0.0j
                    for j in range(6):
                        r_ += (A5[1 + 2 * mm, i, j] - A5[2 + 2 * mm, i, j]) * x[j]
                    acc += np.conj(xh[i]) * r_
                DG[k, mm] = -acc / (2.0 * h)
            DG[k, 2] = 1j * wv
            scale = max(abs(y[2]), 1.0)
            dist = abs(g) / max(abs(DG[k, 2]), 1e-300)
            if last < tol and dist < gtol * scale:
                conv[k] = True
                break
            if it == max_iter:
                break
            for j in range(3):
                J[0, j] = DG[k, j].real
                J[1, j] = DG[k, j].imag
                J[2, j] = N[k, j]
            F[0] = -g.real
            F[1] = -g.imag
            F[2] = -(N[k, 0] * y[0] + N[k, 1] * y[1] + N[k, 2] * y[2] - C[k])
            dy = _solve_small(J, F)
            if not (np.isfinite(dy[0]) and np.isfinite(dy[1]) and np.isfinite(dy[2])):
                break
            for j in range(3):
                y[j] += dy[j]
            for j in range(2):
                y[j] = min(max(y[j], clip_lo), clip_hi)
            last = max(abs(dy[0]), abs(dy[1])) + abs(dy[2]) / scale
            iters[k] += 1
        Y[k] = y
    return Y, conv, G, DG, V, W, iters, n_eval


def _hopf_eval(plane: ParameterPlane, y: np.ndarray, b: np.ndarray, c: np.ndarray) -> _Eval:
    """Evaluate g, its derivatives and the null vectors at y = (s1, s2, omega) (K, 3)."""
    K = y.shape[0]
    h = _FD_STEP
    S = np.empty((5 * K, 2))
    S.reshape(5, K, 2)[:] = y[None, :, :2]
    S[K:2 * K, 0] += h
    S[2 * K:3 * K, 0] -= h
    S[3 * K:4 * K, 1] += h
    S[4 * K:, 1] -= h
    values = plane.rows(S)
    A_all = jacobian(ModelParameters(values, (5 * K,), plane.variant, plane.gear.name))
    g, dg, v, w = _bordered_kernel(A_all, np.ascontiguousarray(y[:, 2]), np.ascontiguousarray(b),
                                   np.ascontiguousarray(c), h)
    return _Eval(g, dg, v, w, values[:K])


def _newton(plane: ParameterPlane, y0: np.ndarray, n: np.ndarray, cval: np.ndarray, b: np.ndarray,
            c: np.ndarray, max_iter: int = 6, tol: float = 1e-3, gtol: float = G_TOL,
            lo: float = -0.05, hi: float = 1.05) -> tuple[np.ndarray, np.ndarray, _Eval, np.ndarray]:
    """Newton on Re g = Im g = 0, n . y = cval, for K lanes at once.

    A lane has converged at an iterate when the step that produced it was below ``tol`` (so that,
    Newton being quadratic, the iterate is exact to ~tol^2) and |g| < gtol max(omega, 1) there; the
    evaluation at the converged point (derivatives, null vectors) is returned for the tangent.
    Returns (y, converged, evaluation at y, iterations). Iterates are clipped to [lo, hi] in the
    plane (the evaluation box around the requested box).
    """
    direct = plane.direct_columns if len(plane.names) == 2 and _COMPILED_CORRECTOR else None
    if direct is not None:
        base, cols, ncols = direct
        Y, conv, G, DG, V, W, iters, n_eval = _newton_direct_kernel(
            base, cols, ncols, plane.lo, plane.hi - plane.lo, np.ascontiguousarray(y0, dtype=float),
            np.ascontiguousarray(n, dtype=float), np.ascontiguousarray(cval, dtype=float),
            np.ascontiguousarray(b, dtype=complex), np.ascontiguousarray(c, dtype=complex), max_iter, tol, gtol,
            lo, hi, _FD_STEP)
        plane.n_rows += 5 * int(n_eval)
        return Y, conv, _Eval(G, DG, V, W, plane.rows(Y[:, :2], count=False)), iters
    y = y0.copy()
    K = y.shape[0]
    done = np.zeros(K, dtype=bool)
    conv = np.zeros(K, dtype=bool)
    iters = np.zeros(K, dtype=int)
    last_step = np.full(K, np.inf)
    ev_final = None
    for it in range(max_iter + 1):
        ev = _hopf_eval(plane, y, b, c)
        if ev_final is None:
            ev_final = ev
        else:
            for name in ("g", "dg", "v", "w", "rows"):
                getattr(ev_final, name)[~done] = getattr(ev, name)[~done]
        scale = np.maximum(np.abs(y[:, 2]), 1.0)
        small = (last_step < tol) & (_eig_distance(ev) < gtol * scale)
        newly = ~done & small
        conv |= newly
        done |= newly
        if it == max_iter or np.all(done):
            break
        J = np.empty((K, 3, 3))
        J[:, 0] = ev.dg.real
        J[:, 1] = ev.dg.imag
        J[:, 2] = n
        F = np.stack([ev.g.real, ev.g.imag, np.einsum("kj,kj->k", n, y) - cval], axis=1)
        try:
            dy = np.linalg.solve(J, -F[:, :, None])[:, :, 0]
        except np.linalg.LinAlgError:
            dy = np.zeros_like(y)
            for k in range(K):
                try:
                    dy[k] = np.linalg.solve(J[k], -F[k])
                except np.linalg.LinAlgError:
                    dy[k] = np.nan
        bad = ~np.all(np.isfinite(dy), axis=1)
        done |= bad & ~done
        act = ~done
        y[act] += dy[act]
        y[act, :2] = np.clip(y[act, :2], lo, hi)
        step = np.max(np.abs(dy[:, :2]), axis=1) + np.abs(dy[:, 2]) / scale
        last_step = np.where(act, step, last_step)
        iters[act] += 1
    return y, conv, ev_final, iters


def _eig_distance(ev: _Eval) -> np.ndarray:
    """|lambda - i omega| estimated from the bordered system: |g| / |dg/domega| = |g| / |w^H v| [1/s].

    (For unit bordering vectors g ~ (lambda - i omega) w^H v, and w^H v can be small for the mixed
    units of the state, so |g| alone would understate the distance.)
    """
    return np.abs(ev.g) / np.maximum(np.abs(ev.dg[:, 2]), 1e-300)


def _tangent(ev: _Eval) -> np.ndarray:
    """Unit-plane tangents (K, 3) of the solution curve: cross product of the two real Jacobian rows."""
    a, b = ev.dg.real, ev.dg.imag
    t = np.empty_like(a)
    t[:, 0] = a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1]
    t[:, 1] = a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2]
    t[:, 2] = a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]
    nrm = np.sqrt(t[:, 0] ** 2 + t[:, 1] ** 2)[:, None]
    return t / np.where(nrm > 0, nrm, 1.0)


def _unit(x: np.ndarray) -> np.ndarray:
    return x / np.sqrt(np.sum(x.real ** 2 + x.imag ** 2, axis=-1, keepdims=True))

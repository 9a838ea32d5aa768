"""Modal stability at straight rolling: eigenvalues, shimmy modes and their labels (MODEL.md section 7).

:func:`modes` evaluates the analytic Jacobian for every condition, takes all six eigenvalues with one
batched LAPACK call, and characterises each oscillatory pair (frequency, damping ratio, torsional
kinetic-energy fraction, label) in a compiled kernel. The mode shape of a pair is obtained exactly
from the structure of the Jacobian (the tyre rows are eliminated, leaving a 2 x 2 singular system
in (v_theta, v_phi)), so no eigenvector decomposition is needed.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from calibration.model import IDX, ModelParameters, finite_jacobian

#: Label codes of :attr:`Modes.label`.
LATERAL, TORSIONAL, NO_MODE = 0, 1, -1
LABELS = {LATERAL: "lateral", TORSIONAL: "torsional"}
#: At most three complex pairs in a 6-dimensional system.
MAX_PAIRS = 3
_ITH, _IPH = IDX["I_theta"], IDX["I_phi"]


@njit(cache=True)
def _pair_shape(A: np.ndarray, lam: complex) -> tuple[complex, complex]:
    """(v_theta, v_phi) of the eigenvector of ``A`` for eigenvalue ``lam``.

    Uses the structure of :func:`calibration.model.jacobian_point`: rows 0 and 2 are kinematic, the
    tyre rows 4-5 are decoupled from each other. Eliminating v_4, v_5 = (A_i0 + A_i1 lam) v_theta +
    (A_i2 + A_i3 lam) v_phi over (lam - A_ii) leaves M(lam) (v_theta, v_phi) = 0 from rows 1 and 3.
    """
    m11 = A[1, 0] + A[1, 1] * lam - lam * lam
    m12 = A[1, 2] + A[1, 3] * lam
    m21 = A[3, 0] + A[3, 1] * lam
    m22 = A[3, 2] + A[3, 3] * lam - lam * lam
    for i in (4, 5):
        den = lam - A[i, i]
        t = (A[i, 0] + A[i, 1] * lam) / den
        f = (A[i, 2] + A[i, 3] * lam) / den
        m11 += A[1, i] * t
        m12 += A[1, i] * f
        m21 += A[3, i] * t
        m22 += A[3, i] * f
    if abs(m11) + abs(m12) >= abs(m21) + abs(m22):
        return -m12, m11
    return m22, -m21


@njit(cache=True)
def _lt(a: float, b: float) -> bool:
    """NumPy's (and numba's) sort order of floats: NaN last."""
    return a < b or (np.isnan(b) and not np.isnan(a))


@njit(cache=True)
def _modes_kernel(J: np.ndarray, lam: np.ndarray, inertia: np.ndarray):  # noqa: ANN202
    # The orderings are insertion sorts with NaN last: the order numba's ``np.argsort`` gives arrays this short
    # (it switches to an insertion sort below 15 elements), without its per-row allocations.
    n = J.shape[0]
    eig = np.empty((n, 6), dtype=np.complex128)
    freq = np.full((n, MAX_PAIRS), np.nan)
    zeta = np.full((n, MAX_PAIRS), np.nan)
    frac = np.full((n, MAX_PAIRS), np.nan)
    pair = np.full((n, MAX_PAIRS), np.nan + 0j)
    label = np.full((n, MAX_PAIRS), NO_MODE, dtype=np.int8)
    max_re = np.empty(n)
    order = np.empty(6, dtype=np.int64)
    ims = np.empty(MAX_PAIRS)
    sel = np.empty(MAX_PAIRS, dtype=np.complex128)
    idx = np.empty(MAX_PAIRS, dtype=np.int64)
    for k in range(n):
        row = lam[k]
        # all eigenvalues by real part, largest first (the order of argsort(-row.real))
        for i in range(6):
            v = -row[i].real
            j = i
            while j > 0 and _lt(v, -row[order[j - 1]].real):
                order[j] = order[j - 1]
                j -= 1
            order[j] = i
        for i in range(6):
            eig[k, i] = row[order[i]]
        max_re[k] = eig[k, 0].real
        # oscillatory pairs: the member with Im > 0, sorted by frequency
        m = 0
        for i in range(6):
            z = row[i]
            if z.imag > 1e-9 * (abs(z) + 1e-300) and m < MAX_PAIRS:
                sel[m] = z
                ims[m] = z.imag
                m += 1
        for i in range(m):
            v = ims[i]
            j = i
            while j > 0 and _lt(v, ims[idx[j - 1]]):
                idx[j] = idx[j - 1]
                j -= 1
            idx[j] = i
        for jj in range(m):
            z = sel[idx[jj]]
            a, b = _pair_shape(J[k], z)
            et = (a.real * a.real + a.imag * a.imag) * inertia[k, 0]
            ep = (b.real * b.real + b.imag * b.imag) * inertia[k, 1]
            tf = et / (et + ep)
            pair[k, jj] = z
            freq[k, jj] = z.imag / (2.0 * math.pi)
            zeta[k, jj] = -z.real / abs(z)
            frac[k, jj] = tf
            label[k, jj] = TORSIONAL if tf > 0.5 else LATERAL
    return eig, pair, freq, zeta, frac, label, max_re


@dataclass(frozen=True)
class Modes:
    """Modal characterisation for an array of conditions (shape ``S``).

    Attributes
    ----------
    eigenvalues : numpy.ndarray
        ``S + (6,)`` complex, all eigenvalues [1/s], sorted by real part, largest first.
    pair : numpy.ndarray
        ``S + (3,)`` complex, the Im > 0 member of each oscillatory pair [1/s], by frequency;
        NaN where a condition has fewer pairs.
    frequency_hz : numpy.ndarray
        ``S + (3,)`` damped frequency Im(lambda)/(2 pi) [Hz].
    damping_ratio : numpy.ndarray
        ``S + (3,)`` -Re(lambda)/|lambda| [-].
    torsional_fraction : numpy.ndarray
        ``S + (3,)`` |v_theta|^2 I_theta / (|v_theta|^2 I_theta + |v_phi|^2 I_phi) [-].
    label : numpy.ndarray
        ``S + (3,)`` int8: 1 torsional (fraction > 0.5), 0 lateral, -1 no pair.
    max_real : numpy.ndarray
        ``S`` largest real part [1/s].
    """

    eigenvalues: np.ndarray
    pair: np.ndarray
    frequency_hz: np.ndarray
    damping_ratio: np.ndarray
    torsional_fraction: np.ndarray
    label: np.ndarray
    max_real: np.ndarray

    @property
    def stable(self) -> np.ndarray:
        """``S`` bool: every eigenvalue has negative real part (asymptotic stability of straight rolling)."""
        return self.max_real < 0.0

    def unstable_label(self) -> np.ndarray:
        """``S`` int8 classification: 0 stable, 1 torsional shimmy, 2 lateral shimmy, 3 both.

        A mode is unstable when its pair has Re > 0.
        """
        unstable = self.pair.real > 0.0
        tor = np.any(unstable & (self.label == TORSIONAL), axis=-1)
        lat = np.any(unstable & (self.label == LATERAL), axis=-1)
        return (tor.astype(np.int8) + 2 * lat.astype(np.int8)).astype(np.int8)

    def point(self, index: tuple[int, ...] | int = ()) -> dict:
        """The modes of the condition at ``index`` (into the condition shape ``S``) as plain Python (the CLI's
        and API's JSON shape)."""
        sl = index if isinstance(index, tuple) else (index,)
        eig = self.eigenvalues[sl]
        out_modes = []
        for j in range(MAX_PAIRS):
            if self.label[sl][j] == NO_MODE:
                continue
            z = self.pair[sl][j]
            out_modes.append({
                "eigenvalue": [float(z.real), float(z.imag)],
                "frequency_hz": float(self.frequency_hz[sl][j]),
                "damping_ratio": float(self.damping_ratio[sl][j]),
                "torsional_fraction": float(self.torsional_fraction[sl][j]),
                "label": LABELS[int(self.label[sl][j])],
            })
        return {
            "stable": bool(self.stable[sl]),
            "eigenvalues": [[float(z.real), float(z.imag)] for z in eig],
            "modes": out_modes,
        }


def modes(params: ModelParameters) -> Modes:
    """Eigenvalues and shimmy modes of the linearisation at straight rolling (MODEL.md section 7).

    Parameters
    ----------
    params : ModelParameters
        Conditions, from :func:`calibration.model.model_parameters`.

    Returns
    -------
    Modes
        Arrays of shape ``params.shape (+ trailing)``.

    Raises
    ------
    ConditionError
        When the Jacobian of a condition is not finite (:func:`calibration.model.check_finite`).
    """
    J = finite_jacobian(params).reshape(-1, 6, 6)
    lam = np.linalg.eigvals(J)
    inertia = np.ascontiguousarray(params.values[:, [_ITH, _IPH]])
    eig, pair, freq, zeta, frac, label, max_re = _modes_kernel(J, lam, inertia)
    s = params.shape
    return Modes(eig.reshape(*s, 6), pair.reshape(*s, MAX_PAIRS), freq.reshape(*s, MAX_PAIRS),
                 zeta.reshape(*s, MAX_PAIRS), frac.reshape(*s, MAX_PAIRS), label.reshape(*s, MAX_PAIRS),
                 max_re.reshape(s))

"""Tyre relations of the paper, Eqs. (5), (7), (8), (11)-(18), per wheel.

Compiled (numba) scalar functions, used inside the model kernels of :mod:`calibration.model`;
they can be called from Python with floats as well. The pressure ``p`` is the tyre pressure divided
by the rated pressure [-].
"""

from __future__ import annotations

import math

from numba import njit


@njit(cache=True)
def vertical_stiffness(p: float, k_v: float) -> float:
    """Tyre vertical stiffness k_vi = (0.813 p - 0.024) k_v [N/m], Eq. (14).

    Parameters
    ----------
    p : float
        Pressure ratio [-].
    k_v : float
        Nominal vertical stiffness [N/m].
    """
    return (0.813 * p - 0.024) * k_v


@njit(cache=True)
def contact_half_length(F_zi: float, k_vi: float, R: float) -> float:
    """Contact-patch half length h_i = R sqrt(1 - (1 - F_zi/(k_vi R))^2) [m], Eq. (11).

    Parameters
    ----------
    F_zi : float
        Vertical load on the wheel [N].
    k_vi : float
        Tyre vertical stiffness [N/m].
    R : float
        Wheel radius [m].

    The root's argument is clipped at 0 (a wheel lifted off, or a deflection beyond R).
    """
    r = 1.0 - F_zi / (k_vi * R)
    arg = 1.0 - r * r
    return R * math.sqrt(arg) if arg > 0.0 else 0.0


@njit(cache=True)
def relaxation_length(p: float, F_zi: float, k_vi: float, R: float, w: float, sig_sqrt: float) -> float:
    """Relaxation length sigma_i = (2.8 - 0.8 p)(1 - 2.25 F_zi/(k_vi R)) w [m], Eq. (12).

    With ``sig_sqrt = 1`` the square-root reading (1 - 2.25 sqrt(F_zi/(k_vi R))) is used
    (MODEL.md section 4).

    Parameters
    ----------
    p : float
        Pressure ratio [-].
    F_zi : float
        Vertical load on the wheel [N].
    k_vi : float
        Tyre vertical stiffness [N/m].
    R, w : float
        Wheel radius and tyre width [m].
    sig_sqrt : float
        Switch, 0 or 1.
    """
    ratio = F_zi / (k_vi * R)
    if sig_sqrt != 0.0:
        ratio = math.sqrt(ratio) if ratio > 0.0 else 0.0
    return (2.8 - 0.8 * p) * (1.0 - 2.25 * ratio) * w


@njit(cache=True)
def aligning_coefficient(p: float) -> float:
    """C_Meta = 2.0539 - 1.0823 p, Eq. (13) (used as a number in SI units, MODEL.md section 2)."""
    return 2.0539 - 1.0823 * p


@njit(cache=True)
def torsional_damping_coefficient(p: float) -> float:
    """C_t = 0.1432 p + 0.1067 [-], Eq. (15)."""
    return 0.1432 * p + 0.1067


@njit(cache=True)
def lateral_damping_coefficient(p: float) -> float:
    """C_l = -0.1909 p + 0.3609 [-], Eq. (17)."""
    return -0.1909 * p + 0.3609


@njit(cache=True)
def aligning_moment(C_M: float, F_zi: float, eta: float, eta_m: float) -> float:
    """Aligning moment M_keta = C_Meta F_zi (eta_m/pi) sin(pi eta/eta_m) for |eta| <= eta_m, else 0 [N m], Eq. (5).

    Parameters
    ----------
    C_M : float
        Aligning-moment coefficient, Eq. (13) [m].
    F_zi : float
        Vertical load [N].
    eta, eta_m : float
        Slip angle and limit slip angle [rad].
    """
    if abs(eta) > eta_m:
        return 0.0
    return C_M * F_zi * (eta_m / math.pi) * math.sin(math.pi * eta / eta_m)


@njit(cache=True)
def lateral_force(k_lambda: float, delta_i: float, sigma_i: float, F_zi: float) -> float:
    """Lateral tyre force F_n = k_lambda u cos(0.95 u) F_zi, u = atan(7 tan eta) [N], Eqs. (7)-(8).

    With eta = atan(Delta/sigma), tan(eta) = Delta/sigma.

    Parameters
    ----------
    k_lambda : float
        Lateral force coefficient [-].
    delta_i, sigma_i : float
        Tyre lateral deformation and relaxation length [m].
    F_zi : float
        Vertical load [N].
    """
    u = math.atan(7.0 * delta_i / sigma_i)
    return k_lambda * u * math.cos(0.95 * u) * F_zi

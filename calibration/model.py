"""The 4-DOF dual-wheel shimmy model of MODEL.md: parameters, right-hand side, equilibrium, Jacobian.

State ``x = [theta, theta_dot, phi, phi_dot, Delta_L, Delta_R]`` [rad, rad/s, rad, rad/s, m, m]
(MODEL.md section 1). Everything is vectorised over *conditions*: :func:`model_parameters` broadcasts
any number of array-valued conditions (speed, load, strut length, pressures, any gear key or switch)
into a ``(N, NP)`` parameter matrix; the compiled kernels loop over its rows.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

import numpy as np
from numba import njit, prange

from calibration import tyre
from calibration.errors import ConditionError, GearFileError
from calibration.gear import (
    SCHEMA,
    SWITCH_VALUES,
    SWITCHES,
    Gear,
    bending_inertia,
    contact_height,
    lateral_stiffness,
    torsional_stiffness,
)

#: Column layout of the parameter matrix. V [m/s], F_z [N] (total gear load), K_theta [N m/rad],
#: K_phi [N/m used as N m/rad], then the gear keys and switches of MODEL.md sections 4-5.
PARAMS: tuple[str, ...] = (
    "V", "F_z", "K_theta", "K_phi", "e", "delta", "H", "R", "D", "I_theta", "I_phi", "I_w",
    "C_theta", "C_phi", "C_sh", "k_v", "w", "eta_m", "p_L", "p_R",
    "c_sh", "g", "s_H", "s_L", "caster", "k_lambda", "sig_sqrt",
)
IDX: dict[str, int] = {name: i for i, name in enumerate(PARAMS)}
NP = len(PARAMS)
STATE: tuple[str, ...] = ("theta", "theta_dot", "phi", "phi_dot", "Delta_L", "Delta_R")
#: Column of each state in x: ``STATE_INDEX["phi_dot"] == 3`` (MODEL.md section 1).
STATE_INDEX: dict[str, int] = {name: i for i, name in enumerate(STATE)}
#: Input vector B of the rim disturbance w(t) (BENCH.md section 2): the same lateral slip velocity enters both tyre
#: equations, x' = f(x) + B w(t) with B = e_Delta_L + e_Delta_R [-]. Read-only.
DISTURBANCE_INPUT: np.ndarray = np.zeros(len(STATE))
DISTURBANCE_INPUT[[STATE_INDEX["Delta_L"], STATE_INDEX["Delta_R"]]] = 1.0
DISTURBANCE_INPUT.setflags(write=False)

(_V, _FZ, _KTH, _KPH, _E, _DELTA, _H, _R, _D, _ITH, _IPH, _IW, _CTH, _CPH, _CSH, _KV, _W, _ETAM,
 _PL, _PR, _SW_CSH, _SW_G, _SW_SH, _SW_SL, _SW_CASTER, _KLAM, _SW_SQRT) = range(NP)

@dataclass(frozen=True)
class ModelParameters:
    """Resolved model parameters for an array of conditions.

    Attributes
    ----------
    values : numpy.ndarray
        ``(N, NP)`` C-contiguous matrix, columns :data:`PARAMS`, SI units.
    shape : tuple[int, ...]
        Broadcast shape of the conditions (``N = prod(shape)``); results are reshaped to it.
    variant : str
        Variant the switches came from (before overrides).
    gear : str
        Gear name.
    """

    values: np.ndarray
    shape: tuple[int, ...]
    variant: str
    gear: str

    def __getitem__(self, name: str) -> np.ndarray:
        """Column ``name`` reshaped to :attr:`shape`."""
        return self.values[:, IDX[name]].reshape(self.shape)

    @property
    def size(self) -> int:
        """Number of conditions N."""
        return self.values.shape[0]


def model_parameters(gear: Gear, *, speed: Any = None, load: Any = None, strut_outer_length: Any = None,
                     variant: str | None = None, **overrides: Any) -> ModelParameters:
    """Build the parameter matrix of ``gear`` for (arrays of) conditions.

    Parameters
    ----------
    gear : Gear
        The gear description.
    speed : array_like, optional
        Rolling speed V [m/s], > 0 (the tread damping goes as 1/V). Default: the gear's nominal speed.
    load : array_like, optional
        Total vertical load on the gear F_z [N] (F_z/2 per wheel). Default: the gear's nominal load.
    strut_outer_length : array_like, optional
        Outer-cylinder length L1 [m]; sets K_phi and K_theta by Eqs. (19)-(20), and H and I_phi where
        the gear file makes them follow L1 (``dH_dL1``, ``m_low``, ``m_tube``). Default: the gear's L1.
    variant : str, optional
        ``paper``, ``printed`` or ``physical``; default the gear's.
    **overrides : array_like
        Any gear-file key (``p_L``, ``C_sh``, ``E``, ...), any switch (``k_lambda``, ``g``, ...) or
        ``K_theta``/``K_phi`` directly [SI units]. Arrays broadcast with the conditions.

    Returns
    -------
    ModelParameters
    """
    given: dict[str, Any] = {}
    for name, value in (("V", speed), ("F_z", load), ("L1", strut_outer_length)):
        if value is not None:
            given[name] = value
    for key, value in overrides.items():
        if key in ("speed", "load", "L1", "strut_outer_length", "V", "F_z"):
            raise GearFileError(key, f"give {key!r} as the speed=/load=/strut_outer_length= condition")
        if key not in SCHEMA and key not in SWITCHES and key not in ("K_theta", "K_phi"):
            raise GearFileError(key, f"unknown parameter {key!r}; expected a gear-file key, a switch "
                                     f"or K_theta/K_phi")
        given[key] = value
    arrays = {k: np.asarray(v, dtype=float) for k, v in given.items()}
    _validate(arrays)
    shape = np.broadcast_shapes(*(a.shape for a in arrays.values())) if arrays else ()
    n = math.prod(shape)
    values = np.repeat(_base_row(gear, variant)[None, :], n, axis=0)
    for key, a in arrays.items():
        j = IDX.get(key)
        if j is not None:
            values[:, j] = np.broadcast_to(a, shape).reshape(n)
    if not _DERIVED_INPUTS.isdisjoint(arrays):
        p = gear.params

        def col(name: str) -> Any:
            a = arrays.get(name)
            if a is None:
                return p[name]
            return float(a) if a.ndim == 0 else np.broadcast_to(a, shape).reshape(n)

        if np.any(col("d2") >= col("d1")):
            raise GearFileError("d2", "d2 must be smaller than d1 (inner diameter of a hollow cylinder)")
        k_phi, k_theta, H, I_phi = _derived(col, p["L1"])
        if np.any(I_phi <= 0):
            raise GearFileError("I_phi", "the bending inertia I_phi + m_low H^2 + m_tube L1^2/3 must be > 0")
        values[:, _H] = H
        values[:, _IPH] = I_phi
        if "K_phi" not in arrays:
            values[:, _KPH] = k_phi
        if "K_theta" not in arrays:
            values[:, _KTH] = k_theta
    return ModelParameters(values, tuple(shape), variant or gear.variant, gear.name)


#: Inputs of the quantities derived from the strut length: K_phi, K_theta (Eqs. 19-20), H(L1), I_phi(L1).
_DERIVED_INPUTS = frozenset({"L1", "d1", "d2", "d3", "d4", "L2", "L3", "E", "G", "H", "dH_dL1", "I_phi",
                             "m_low", "m_tube"})


def _derived(col: Any, L1_nominal: float) -> tuple[Any, Any, Any, Any]:
    """(K_phi, K_theta, H, I_phi) from a column getter ``col(name)`` (scalars or arrays), Eqs. (19)-(20)."""
    L1 = col("L1")
    k_phi = lateral_stiffness(L1, col("d1"), col("d2"), col("d3"), col("L2"), col("E"))
    k_theta = torsional_stiffness(L1, col("d1"), col("d2"), col("d4"), col("L3"), col("G"))
    H = contact_height(col("H"), col("dH_dL1"), L1_nominal, L1)
    I_phi = bending_inertia(col("I_phi"), col("m_low"), col("m_tube"), H, L1)
    return k_phi, k_theta, H, I_phi


def _base_row(gear: Gear, variant: str | None) -> np.ndarray:
    """The parameter row of the gear's nominal condition (cached on the gear)."""
    key = ("row", variant or gear.variant)
    row = gear.cache.get(key)
    if row is None:
        p = gear.params
        switches = gear.switch_values(variant)
        row = np.empty(NP)
        for j, name in enumerate(PARAMS):
            if name == "V":
                row[j] = p["speed"]
            elif name == "F_z":
                row[j] = p["load"]
            elif name in SWITCHES:
                row[j] = switches[name]
            elif name in p:
                row[j] = p[name]
        k_phi, k_theta, H, I_phi = _derived(lambda k: p[k], p["L1"])
        row[_KPH], row[_KTH], row[_H], row[_IPH] = k_phi, k_theta, H, I_phi
        row.setflags(write=False)
        gear.cache[key] = row
    return row


def _validate(arrays: Mapping[str, np.ndarray]) -> None:
    for key, a in arrays.items():
        if not np.all(np.isfinite(a)):
            raise ConditionError(f"{key}: expected finite values")
    if "V" in arrays and np.any(arrays["V"] <= 0):
        raise ConditionError("speed must be > 0 m/s (the tread damping of Eqs. 16 and 18 goes as 1/V)")
    if "F_z" in arrays and np.any(arrays["F_z"] <= 0):
        raise ConditionError("load must be > 0 N (total vertical load on the gear)")
    if "L1" in arrays and np.any(arrays["L1"] <= 0):
        raise ConditionError("strut_outer_length must be > 0 m")
    for key, a in arrays.items():
        if key in ("V", "F_z", "L1"):
            continue
        if key in SCHEMA:
            spec = SCHEMA[key]
            lo_bad = a < spec.lo if spec.lo_inclusive else a <= spec.lo
            if np.any(lo_bad) or np.any(a >= spec.hi):
                raise GearFileError(key, f"{key} = {a.min():g}..{a.max():g} is not physical: {spec.meaning} "
                                         f"must lie in ({spec.lo:g}, {spec.hi:g}) {spec.unit}")
            mag = np.abs(a[a != 0.0])
            if spec.scale is not None and (np.any(mag < spec.scale[0]) or np.any(mag > spec.scale[1])):
                raise GearFileError(key, f"{key} = {a.min():g}..{a.max():g} is outside the plausible range "
                                         f"{spec.scale[0]:g}..{spec.scale[1]:g} {spec.unit} of the {spec.meaning}")
        elif key in SWITCH_VALUES:
            if not np.all(np.isin(a, SWITCH_VALUES[key])):
                raise GearFileError(key, f"switch {key}: expected one of "
                                         f"{', '.join(f'{v:g}' for v in SWITCH_VALUES[key])}")
        elif key in ("k_lambda", "K_theta", "K_phi") and np.any(a <= 0):
            raise GearFileError(key, f"{key} must be > 0")


# ---------------------------------------------------------------------------------------------
# Compiled kernels. One parameter row ``q`` (length NP) and one state ``x`` (length 6).

@njit(cache=True)
def effective_caster(e: float, delta: float, R: float) -> float:
    """Effective caster e_eff = e cos(delta) + (R + e sin(delta)) tan(delta) [m], Eq. (9)."""
    return e * math.cos(delta) + (R + e * math.sin(delta)) * math.tan(delta)


@njit(cache=True)
def _geometry(q: np.ndarray) -> tuple[float, float, float, float, float, float, float]:
    """The geometry of one parameter row: V [m/s], cos and sin of the rake angle delta [-], R, D, H [m] and the
    effective caster e_eff [m], Eq. (9)."""
    delta = q[_DELTA]
    R = q[_R]
    return q[_V], math.cos(delta), math.sin(delta), R, q[_D], q[_H], effective_caster(q[_E], delta, R)


@njit(cache=True)
def rhs_point(x: np.ndarray, q: np.ndarray, out: np.ndarray) -> None:
    """Nonlinear right-hand side dx/dt of MODEL.md section 3 (Eqs. 1-18), into ``out``.

    Parameters
    ----------
    x : numpy.ndarray
        State (6,) [rad, rad/s, rad, rad/s, m, m].
    q : numpy.ndarray
        One parameter row (NP,), columns :data:`PARAMS`.
    out : numpy.ndarray
        (6,) output [rad/s, rad/s^2, rad/s, rad/s^2, m/s, m/s].
    """
    th, thd, ph, phd, dl, dr = x[0], x[1], x[2], x[3], x[4], x[5]
    V, cd, sd, R, D, H, e_eff = _geometry(q)
    psi = th * cd                       # wheel yaw
    gam = th * sd                       # axle roll from torsion
    pL = q[_PL]
    pR = q[_PR]
    kv0 = tyre.vertical_stiffness(0.5 * (pL + pR), q[_KV])
    s = math.sin(gam + ph)
    half = 0.5 * q[_FZ]
    FzL = half - 0.5 * kv0 * D * s      # Eq. (6)
    FzR = half + 0.5 * kv0 * D * s
    kvL = tyre.vertical_stiffness(pL, q[_KV])
    kvR = tyre.vertical_stiffness(pR, q[_KV])
    hL = tyre.contact_half_length(FzL, kvL, R)
    hR = tyre.contact_half_length(FzR, kvR, R)
    sigL = tyre.relaxation_length(pL, FzL, kvL, R, q[_W], q[_SW_SQRT])
    sigR = tyre.relaxation_length(pR, FzR, kvR, R, q[_W], q[_SW_SQRT])
    cmL = tyre.aligning_coefficient(pL)
    cmR = tyre.aligning_coefficient(pR)
    etaL = math.atan(dl / sigL)         # Eq. (8)
    etaR = math.atan(dr / sigR)
    MkL = tyre.aligning_moment(cmL, FzL, etaL, q[_ETAM])
    MkR = tyre.aligning_moment(cmR, FzR, etaR, q[_ETAM])
    klam = q[_KLAM]
    Fn = tyre.lateral_force(klam, dl, sigL, FzL) + tyre.lateral_force(klam, dr, sigR, FzR)
    MDth = (tyre.torsional_damping_coefficient(pL) * cmL * (0.5 * hL) ** 2 * FzL
            + tyre.torsional_damping_coefficient(pR) * cmR * (0.5 * hR) ** 2 * FzR) * thd / V   # Eq. (16)
    MDph = (tyre.lateral_damping_coefficient(pL) * hL * hL * FzL
            + tyre.lateral_damping_coefficient(pR) * hR * hR * FzR) * klam * phd / V          # Eq. (18)
    spsi = math.sin(psi)
    cpsi = math.cos(psi)
    sph = math.sin(ph)
    aL = e_eff * spsi + 0.5 * D * cpsi + H * sph
    aR = e_eff * spsi - 0.5 * D * cpsi + q[_SW_SH] * H * sph
    vert = FzL * aL + FzR * aR
    gyro = q[_SW_G] * 2.0 * q[_IW] * V / R
    c_tor = q[_CTH] + q[_SW_CSH] * q[_CSH]
    m_tor = (c_tor * thd + q[_KTH] * th + MkL + MkR + q[_SW_CASTER] * e_eff * cd * Fn
             - sd * vert + MDth + gyro * phd)                                                  # Eq. (1)
    m_ben = (q[_CPH] * phd + q[_KPH] * ph + H * cpsi * cd * Fn + MDph - vert - gyro * thd)     # Eqs. (2), (10)
    out[0] = thd
    out[1] = -m_tor / q[_ITH]
    out[2] = phd
    out[3] = -m_ben / q[_IPH]
    common = V * spsi + H * math.cos(ph) * phd
    side = q[_SW_SL] * 0.5 * D * spsi * cd * thd
    out[4] = -(V / sigL) * dl + common + (e_eff - hL) * cpsi * cd * thd + side             # Eq. (3)
    out[5] = -(V / sigR) * dr + common + (e_eff - hR) * cpsi * cd * thd - side             # Eq. (4)


@njit(cache=True)
def jacobian_point(q: np.ndarray, A: np.ndarray) -> None:
    """Analytic Jacobian of :func:`rhs_point` at straight rolling x = 0 (MODEL.md section 7), into ``A``.

    Per-wheel tyre quantities are taken at F0 = F_z/2 with each wheel's own pressure, so that
    p_L != p_R is exact.

    Parameters
    ----------
    q : numpy.ndarray
        One parameter row (NP,).
    A : numpy.ndarray
        (6, 6) output [1/s and mixed SI units of dx/dt per x].
    """
    V, cd, sd, R, D, H, e_eff = _geometry(q)
    F0 = 0.5 * q[_FZ]
    kv0 = tyre.vertical_stiffness(0.5 * (q[_PL] + q[_PR]), q[_KV])
    klam = q[_KLAM]
    b_th = q[_FZ] * e_eff * cd - kv0 * 0.5 * D * D * sd
    b_ph = F0 * (1.0 + q[_SW_SH]) * H - kv0 * 0.5 * D * D
    gyro = q[_SW_G] * 2.0 * q[_IW] * V / R
    c_tor = q[_CTH] + q[_SW_CSH] * q[_CSH]
    ith = q[_ITH]
    iph = q[_IPH]
    for i in range(6):
        for j in range(6):
            A[i, j] = 0.0
    kappa = 0.0
    dlat = 0.0
    for wheel in range(2):
        pw = q[_PL] if wheel == 0 else q[_PR]
        kvw = tyre.vertical_stiffness(pw, q[_KV])
        h0 = tyre.contact_half_length(F0, kvw, R)
        sig0 = tyre.relaxation_length(pw, F0, kvw, R, q[_W], q[_SW_SQRT])
        cm = tyre.aligning_coefficient(pw)
        k_m = cm * F0 / sig0
        k_f = 7.0 * klam * F0 / sig0
        kappa += tyre.torsional_damping_coefficient(pw) * cm * (0.5 * h0) ** 2 * F0
        dlat += tyre.lateral_damping_coefficient(pw) * klam * h0 * h0 * F0
        col = 4 + wheel
        A[1, col] = -(k_m + q[_SW_CASTER] * e_eff * cd * k_f) / ith
        A[3, col] = -H * cd * k_f / iph
        A[col, 0] = V * cd
        A[col, 1] = (e_eff - h0) * cd
        A[col, 3] = H
        A[col, col] = -V / sig0
    A[0, 1] = 1.0
    A[1, 0] = -(q[_KTH] - sd * b_th) / ith
    A[1, 1] = -(c_tor + kappa / V) / ith
    A[1, 2] = sd * b_ph / ith
    A[1, 3] = -gyro / ith
    A[2, 3] = 1.0
    A[3, 0] = b_th / iph
    A[3, 1] = gyro / iph
    A[3, 2] = -(q[_KPH] - b_ph) / iph
    A[3, 3] = -(q[_CPH] + dlat / V) / iph


@njit(cache=True, parallel=False)
def _jacobian_kernel(P: np.ndarray) -> np.ndarray:
    n = P.shape[0]
    out = np.empty((n, 6, 6))
    for k in prange(n):
        jacobian_point(P[k], out[k])
    return out


@njit(cache=True)
def _rhs_kernel(X: np.ndarray, P: np.ndarray) -> np.ndarray:
    n = P.shape[0]
    out = np.empty((n, 6))
    for k in range(n):
        rhs_point(X[k], P[k], out[k])
    return out


def rhs(x: Any, params: ModelParameters) -> np.ndarray:
    """Nonlinear right-hand side dx/dt for every condition (MODEL.md section 3).

    Parameters
    ----------
    x : array_like
        State(s), shape ``(6,)`` (same for all conditions) or ``params.shape + (6,)``.
    params : ModelParameters

    Returns
    -------
    numpy.ndarray
        ``params.shape + (6,)``.
    """
    X = np.ascontiguousarray(np.broadcast_to(np.asarray(x, dtype=float), (*params.shape, 6)).reshape(-1, 6))
    return _rhs_kernel(X, params.values).reshape(*params.shape, 6)


def jacobian(params: ModelParameters) -> np.ndarray:
    """Analytic Jacobian at straight rolling for every condition (MODEL.md section 7).

    Returns
    -------
    numpy.ndarray
        ``params.shape + (6, 6)``.
    """
    return _jacobian_kernel(params.values).reshape(*params.shape, 6, 6)


#: Columns of the parameter matrix named in the message of a non-finite model evaluation, with their units.
_CONDITION_COLUMNS: tuple[tuple[str, str, str], ...] = (
    ("speed", "V", "m/s"), ("load", "F_z", "N"), ("p_L", "p_L", "-"), ("p_R", "p_R", "-"),
    ("K_theta", "K_theta", "N m/rad"), ("K_phi", "K_phi", "N m/rad"), ("I_theta", "I_theta", "kg m^2"),
    ("I_phi", "I_phi", "kg m^2"), ("H", "H", "m"),
)


def check_finite(values: np.ndarray, J: np.ndarray) -> None:
    """Raise when a Jacobian of the parameter rows ``values`` (N, NP) holds a non-finite number.

    Parameters
    ----------
    values : numpy.ndarray
        ``(N, NP)`` parameter rows [SI units, columns :data:`PARAMS`].
    J : numpy.ndarray
        Their Jacobians ``(N, 6, 6)`` [1/s, 1/s^2].

    Raises
    ------
    ConditionError
        Naming the first such condition (speed, load, pressures and the derived stiffnesses and inertias): the
        model overflows there, far outside any physical condition.
    """
    bad = ~np.isfinite(J.reshape(J.shape[0], -1)).all(axis=1)
    if not bad.any():
        return
    row = values[int(np.argmax(bad))]
    where = ", ".join(f"{name} = {row[IDX[col]]:.6g} {unit}".replace(" -", "") for name, col, unit in
                      _CONDITION_COLUMNS)
    raise ConditionError(f"the model is not finite at {where} ({int(bad.sum())} of {len(bad)} conditions "
                         "evaluated): the condition lies outside the model's numerical domain")


def finite_jacobian(params: ModelParameters) -> np.ndarray:
    """:func:`jacobian`, checked by :func:`check_finite` (a :class:`ConditionError` naming the condition where
    the model is not finite).

    Returns
    -------
    numpy.ndarray
        ``params.shape + (6, 6)``.
    """
    J = _jacobian_kernel(params.values)
    check_finite(params.values, J)
    return J.reshape(*params.shape, 6, 6)


def jacobian_fd(params: ModelParameters, x: Any = None, rel_step: float = 1e-6) -> np.ndarray:
    """Central finite-difference Jacobian [1/s] of :func:`rhs` for ``params`` at state(s) ``x``
    [rad, rad/s, rad, rad/s, m, m] (default straight rolling).

    The step of state component j is ``rel_step * scale_j`` (``rel_step`` [-]) with scales 1 rad, 1 rad/s,
    1 rad, 1 rad/s and the relaxation length's order 0.1 m for the tyres.
    """
    x0 = np.zeros((*params.shape, 6)) if x is None else np.broadcast_to(np.asarray(x, float), (*params.shape, 6))
    scales = np.array([1.0, 1.0, 1.0, 1.0, 0.1, 0.1]) * rel_step
    J = np.empty((*params.shape, 6, 6))
    for j in range(6):
        dx = np.zeros(6)
        dx[j] = scales[j]
        J[..., :, j] = (rhs(x0 + dx, params) - rhs(x0 - dx, params)) / (2.0 * scales[j])
    return J


def equilibrium(params: ModelParameters, x0: Any = None, tol: float = 1e-12, max_iter: int = 50) -> np.ndarray:
    """Equilibrium f(x) = 0 of the nonlinear model near ``x0`` (default straight rolling), by Newton.

    Vectorised over conditions, with the finite-difference Jacobian of the nonlinear right-hand side
    at each iterate. Straight rolling is an exact equilibrium for any tyre pressures (MODEL.md
    section 1); this solve checks it numerically (e.g. for p_L != p_R) and converges from a nearby
    start ``x0`` [rad, rad/s, rad, rad/s, m, m]: at most ``max_iter`` Newton steps, until the residual
    is below ``tol`` [SI units of dx/dt].

    Returns
    -------
    numpy.ndarray
        ``params.shape + (6,)`` equilibrium states.

    Raises
    ------
    ConditionError
        If Newton does not converge for some condition.
    """
    x = np.zeros((*params.shape, 6)) if x0 is None else np.array(np.broadcast_to(x0, (*params.shape, 6)), float)
    for _ in range(max_iter):
        f = rhs(x, params)
        scale = np.array([1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
        if np.all(np.abs(f) <= tol * scale):
            return x
        J = jacobian_fd(params, x)
        x = x - np.linalg.solve(J, f[..., None])[..., 0]
    raise ConditionError("equilibrium: Newton did not converge")

"""Nonlinear time histories of the shimmy model: ETD2 integrator, limit cycles, spectra, convergence.

The integrator is the exponential second-order scheme of BENCH.md section 7 step 3 (Cox and Matthews
2002, "ETD2" multistep): with A the analytic Jacobian at straight rolling (MODEL.md section 7, an exact
equilibrium) and g = f(x) - A x the nonlinear remainder of the right-hand side f of MODEL.md section 3,

    x_{k+1} = x_k + Gamma f(x_k) + (Gamma_2 / h) (g_k - g_{k-1}) + xi_k,     g_{-1} = g_0,
    Gamma = int_0^h e^{A s} ds,     Gamma_2 = int_0^h e^{A (h - s)} s ds,

both from one augmented matrix exponential. It is exact for the linear part (so the stiff tyre
eigenvalues -V/sigma and the fast bending mode of the bench gear cost nothing in stability) and second
order in h for the nonlinear remainder. xi_k is the exactly discretised process noise of the flywheel
disturbance (Van Loan; used by :mod:`calibration.synth`); it is zero for deterministic time histories.

On top of the integrator this module provides

- :func:`simulate` -> :class:`TimeHistory` (noise-free, from an initial state; the paper's
  Delta_L = Delta_R = 0.01 m by default, section 3 of the paper, Figures 7-8);
- :func:`classify` -> :class:`Oscillation`: converging / diverging / limit cycle after a transient, with the
  amplitude and frequency of every DOF on a limit cycle;
- :func:`spectra` -> :class:`Spectra`: the amplitude spectrum of every DOF and its peaks (the paper's
  Figure 9 analysis);
- :func:`convergence` -> :class:`Convergence`: envelope decay rate and convergence time (the paper's
  section 3.2, Figure 8).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import scipy.linalg
import scipy.signal
from numba import njit

from calibration._numbers import finite_or_none
from calibration.errors import ConditionError
from calibration.gear import Gear, load_gear
from calibration.model import IDX, STATE, ModelParameters, jacobian_point, model_parameters, rhs_point

#: The paper's initial state for the time histories of its Figures 7-8: theta = phi = 0, both tyres
#: deflected laterally by 0.01 m [rad, rad/s, rad, rad/s, m, m].
DEFAULT_X0: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 0.01, 0.01)
#: Upper bound of the automatic step [s]; see :func:`default_step`.
MAX_STEP = 5.0e-4
#: Product of the automatic step and the largest eigenvalue modulus of A [-]; see :func:`default_step`.
STEP_FRACTION = 0.4
#: A state component beyond this magnitude stops the integration (a diverging run) [rad, rad/s, m].
DEFAULT_BOUND = 1.0e3
#: Display units of the four DOFs: factor from SI, unit label.
DOF_UNITS: dict[str, tuple[float, str]] = {
    "theta": (1e3, "mrad"), "theta_dot": (1e3, "mrad/s"), "phi": (1e3, "mrad"), "phi_dot": (1e3, "mrad/s"),
    "Delta_L": (1e3, "mm"), "Delta_R": (1e3, "mm"),
}
#: The four degrees of freedom of the model (positions of the state), MODEL.md section 1.
DOFS: tuple[str, ...] = ("theta", "phi", "Delta_L", "Delta_R")
_DOF_INDEX = {name: STATE.index(name) for name in DOFS}


# ---------------------------------------------------------------------------------------------
# Discretisation

@dataclass(frozen=True)
class ETD2Coefficients:
    """Matrices of one ETD2 step of length h (BENCH.md section 7 step 3).

    Attributes
    ----------
    step : float
        h [s].
    A : numpy.ndarray
        (6, 6) linear part (analytic Jacobian at straight rolling) [1/s and mixed].
    expA : numpy.ndarray
        (6, 6) e^{A h} [-].
    gamma : numpy.ndarray
        (6, 6) Gamma = int_0^h e^{A s} ds [s].
    gamma2_over_h : numpy.ndarray
        (6, 6) Gamma_2 / h, Gamma_2 = int_0^h e^{A (h - s)} s ds [s].
    """

    step: float
    A: np.ndarray
    expA: np.ndarray
    gamma: np.ndarray
    gamma2_over_h: np.ndarray


def etd2_coefficients(A: np.ndarray, step: float) -> ETD2Coefficients:
    """Gamma and Gamma_2 of the ETD2 step from one augmented matrix exponential (BENCH.md section 7).

    With M = [[A, I, 0], [0, 0, I], [0, 0, 0]] (18 x 18), the first block row of e^{M h} is
    [e^{A h}, int_0^h e^{A (h-s)} ds, int_0^h e^{A (h-s)} s ds] = [e^{A h}, Gamma, Gamma_2].

    Parameters
    ----------
    A : numpy.ndarray
        (6, 6) linear part [1/s and mixed].
    step : float
        h [s], > 0.

    Returns
    -------
    ETD2Coefficients
    """
    if not step > 0:
        raise ConditionError(f"step = {step!r}: expected a time step > 0 s")
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    M = np.zeros((3 * n, 3 * n))
    M[:n, :n] = A
    M[:n, n:2 * n] = np.eye(n)
    M[n:2 * n, 2 * n:] = np.eye(n)
    E = scipy.linalg.expm(M * step)
    return ETD2Coefficients(float(step), A.copy(), E[:n, :n].copy(), E[:n, n:2 * n].copy(),
                            E[:n, 2 * n:] / step)


def process_noise_covariance(A: np.ndarray, noise_input: np.ndarray, intensity: float, step: float) -> np.ndarray:
    """Covariance Q_d of the exactly discretised process noise over one step (Van Loan 1978).

    Q_d = int_0^h e^{A s} B W B^T e^{A^T s} ds, from e^{C h} with C = [[-A, B W B^T], [0, A^T]]:
    Q_d = F22^T F12 (BENCH.md section 7 step 3).

    Parameters
    ----------
    A : numpy.ndarray
        (6, 6) linear part [1/s and mixed].
    noise_input : numpy.ndarray
        (6,) input vector B of the white noise [-]; BENCH.md section 2: (0, 0, 0, 0, 1, 1).
    intensity : float
        Two-sided intensity W of the white noise, E[w(t) w(t+tau)] = W delta(tau) [(m/s)^2 s];
        BENCH.md section 2: W = S_w / 2 = q V / 2.
    step : float
        h [s].

    Returns
    -------
    numpy.ndarray
        (6, 6) symmetric Q_d [state units squared].
    """
    A = np.asarray(A, dtype=float)
    n = A.shape[0]
    b = np.asarray(noise_input, dtype=float).reshape(n, 1)
    C = np.zeros((2 * n, 2 * n))
    C[:n, :n] = -A
    C[:n, n:] = intensity * (b @ b.T)
    C[n:, n:] = A.T
    F = scipy.linalg.expm(C * step)
    Q = F[n:, n:].T @ F[:n, n:]
    return 0.5 * (Q + Q.T)


def psd_factor(S: np.ndarray) -> np.ndarray:
    """A factor L with L L^T = S of a symmetric positive semi-definite matrix ``S`` [any unit^2], by ``eigh``.

    Eigenvalues below zero (round-off of a rank-deficient covariance) are set to zero, so the factor
    exists where a Cholesky factorisation would fail (Q_d of a single noise input is nearly singular).
    """
    w, U = np.linalg.eigh(0.5 * (S + S.T))
    return U * np.sqrt(np.clip(w, 0.0, None))


def default_step(A: np.ndarray) -> float:
    """Automatic ETD2 step h = min(MAX_STEP, STEP_FRACTION / max |lambda(A)|) [s] for the Jacobian ``A`` [1/s].

    ETD2 is exact for the linear part, so the step is set by how fast the nonlinear remainder g(x(t))
    varies along the solution: the time scale of the state itself, i.e. the fastest eigenvalue of A
    (an oscillation frequency or a tyre's -V/sigma); h |lambda|max <= 0.4 keeps the linear extrapolation
    of g over a step accurate, and 0.5 ms caps it. The error is second order in h and largest on strongly
    nonlinear limit cycles. Measured against DOP853 (rtol 1e-11), paper gear, V = 50 m/s, F_z = 100 kN,
    L1 = 1.688 m (a limit cycle with theta = 137 mrad, tyre slip 6 deg): amplitude error -5.4e-3 / -1.3e-3 /
    -3.1e-4 / -7.6e-5 and frequency error 5e-4 / 6e-5 / 7e-6 / 9e-7 Hz at h = 2 / 1 / 0.5 / 0.25 ms; on the
    stable Figure-8 runs the pointwise error is ~1e-6 of the amplitude at 1 ms. For the paper gear the
    default is 0.5 ms (200 m/s: 0.4/487 = 0.82 ms, capped); for the bench gear 0.22-0.36 ms (its
    180-294 Hz bending mode), close to the generator's 0.2 ms of BENCH.md section 7. The accuracy of the
    default is checked in ``tests/calibration/test_simulate.py``.
    """
    lam = np.linalg.eigvals(np.asarray(A, dtype=float))
    fastest = float(np.max(np.abs(lam)))
    return MAX_STEP if fastest == 0.0 else min(MAX_STEP, STEP_FRACTION / fastest)


# ---------------------------------------------------------------------------------------------
# Compiled kernel

@njit(cache=True)
def _remainder(x: np.ndarray, q: np.ndarray, A: np.ndarray, f: np.ndarray, g: np.ndarray) -> None:
    """f = f(x) (MODEL.md section 3) and g = f - A x, into ``f`` and ``g``."""
    rhs_point(x, q, f)
    for i in range(6):
        s = f[i]
        for j in range(6):
            s -= A[i, j] * x[j]
        g[i] = s


@njit(cache=True, nogil=True)   # releases the GIL: independent simulations run on threads in parallel
def _etd2_kernel(x: np.ndarray, g_prev: np.ndarray, q: np.ndarray, A: np.ndarray, gam: np.ndarray,
                 gam2h: np.ndarray, xi: np.ndarray, noisy: bool, C: np.ndarray, out: np.ndarray,
                 decimate: int, phase: int, n_steps: int, bound: float) -> tuple[int, int]:
    """Advance the state ``x`` by ``n_steps`` ETD2 steps in place (BENCH.md section 7 step 3).

    Before each step k (global index ``phase + k``) whose index is a multiple of ``decimate``, the
    observation ``C @ x_k`` is stored in the next row of ``out``. ``g_prev`` holds g_{k-1} and is
    updated. With ``noisy``, row k of ``xi`` is added to step k. Stops early, after the step that
    produced it, at a non-finite state or a component beyond ``bound``.

    Returns
    -------
    (steps done, rows of ``out`` written)
    """
    f = np.empty(6)
    g = np.empty(6)
    xn = np.empty(6)
    m = C.shape[0]
    row = 0
    for k in range(n_steps):
        if (phase + k) % decimate == 0:
            for r in range(m):
                s = 0.0
                for j in range(6):
                    s += C[r, j] * x[j]
                out[row, r] = s
            row += 1
        _remainder(x, q, A, f, g)
        for i in range(6):
            s = x[i]
            for j in range(6):
                s += gam[i, j] * f[j] + gam2h[i, j] * (g[j] - g_prev[j])
            if noisy:
                s += xi[k, i]
            xn[i] = s
        bad = False
        for i in range(6):
            g_prev[i] = g[i]
            x[i] = xn[i]
            if not (abs(xn[i]) <= bound):
                bad = True
        if bad:
            return k + 1, row
    return n_steps, row


class ETD2Integrator:
    """ETD2 integration of the nonlinear model for one parameter row (BENCH.md section 7 step 3).

    Holds the state, g_{k-1} and the step matrices, so a long (stochastic) record can be produced in
    chunks with the state carried over.

    Parameters
    ----------
    q : numpy.ndarray
        One parameter row (NP,), columns :data:`calibration.model.PARAMS`.
    x0 : array_like
        Initial state (6,) [rad, rad/s, rad, rad/s, m, m].
    step : float
        h [s].
    """

    def __init__(self, q: np.ndarray, x0: Any, step: float) -> None:
        self.q = np.ascontiguousarray(q, dtype=float)
        A = np.empty((6, 6))
        jacobian_point(self.q, A)
        self.coefficients = etd2_coefficients(A, step)
        self.A = np.ascontiguousarray(A)
        self._gam = np.ascontiguousarray(self.coefficients.gamma)
        self._gam2h = np.ascontiguousarray(self.coefficients.gamma2_over_h)
        self.x = np.array(x0, dtype=float).reshape(6)
        f = np.empty(6)
        self.g_prev = np.empty(6)
        _remainder(self.x, self.q, self.A, f, self.g_prev)     # g_{-1} = g_0
        self.k = 0
        self.stopped = False
        self._no_noise = np.zeros((1, 6))

    @property
    def step(self) -> float:
        """h [s]."""
        return self.coefficients.step

    def advance(self, n_steps: int, C: np.ndarray, decimate: int = 1, noise: np.ndarray | None = None,
                bound: float = DEFAULT_BOUND) -> np.ndarray:
        """Take ``n_steps`` steps; return the observations ``C @ x_k`` before every ``decimate``-th step.

        Parameters
        ----------
        n_steps : int
            Number of steps.
        C : numpy.ndarray
            (m, 6) observation matrix [observation unit per state unit].
        decimate : int
            Store every ``decimate``-th state (by the global step index).
        noise : numpy.ndarray, optional
            (n_steps, 6) process-noise increments xi_k [state units].
        bound : float
            Stop at a non-finite state or a component beyond this magnitude [rad, rad/s, m];
            :attr:`stopped` is set.

        Returns
        -------
        numpy.ndarray
            (rows, m) observations; fewer rows if the integration stopped.
        """
        C = np.ascontiguousarray(np.atleast_2d(C), dtype=float)
        n_out = (self.k + n_steps - 1) // decimate - (self.k - 1) // decimate if n_steps > 0 else 0
        out = np.empty((n_out, C.shape[0]))
        if n_steps <= 0 or self.stopped:
            return out[:0]
        if noise is None:
            xi, noisy = self._no_noise, False
        else:
            xi = np.ascontiguousarray(noise, dtype=float)
            if xi.shape != (n_steps, 6):
                raise ValueError(f"noise: expected shape ({n_steps}, 6), got {xi.shape}")
            noisy = True
        done, rows = _etd2_kernel(self.x, self.g_prev, self.q, self.A, self._gam, self._gam2h, xi, noisy,
                                  C, out, int(decimate), int(self.k), int(n_steps), float(bound))
        self.k += done
        if done < n_steps:
            self.stopped = True
        return out[:rows]


# ---------------------------------------------------------------------------------------------
# Time histories

@dataclass(frozen=True)
class TimeHistory:
    """A noise-free nonlinear time history of the model (MODEL.md section 3).

    Attributes
    ----------
    t : numpy.ndarray
        (n,) times [s], starting at 0.
    x : numpy.ndarray
        (n, 6) states [rad, rad/s, rad, rad/s, m, m], columns :data:`calibration.model.STATE`.
    step : float
        ETD2 step h [s] (the output interval is ``step * decimate``).
    params : numpy.ndarray
        (NP,) the parameter row, columns :data:`calibration.model.PARAMS`.
    gear : str
        Gear name.
    variant : str
        Model variant.
    condition : dict
        ``speed`` [m/s], ``load`` [N], ``strut_outer_length`` [m] (None when simulated from a
        parameter matrix, which does not record L1).
    x0 : tuple
        Initial state.
    completed : bool
        False if the run stopped early because a state component left ``bound`` (a divergence).
    startup : float
        Initial interval integrated with refined steps [s] (see :func:`simulate`).
    """

    t: np.ndarray
    x: np.ndarray
    step: float
    params: np.ndarray
    gear: str
    variant: str
    condition: dict = field(default_factory=dict)
    x0: tuple = DEFAULT_X0
    completed: bool = True
    startup: float = 0.0

    def __getitem__(self, name: str) -> np.ndarray:
        """State column ``name`` (one of :data:`calibration.model.STATE`) in SI units."""
        if name not in STATE:
            raise KeyError(f"unknown state {name!r}; expected one of {', '.join(STATE)}")
        return self.x[:, STATE.index(name)]

    @property
    def duration(self) -> float:
        """Simulated time t[-1] - t[0] [s]."""
        return float(self.t[-1] - self.t[0]) if self.t.size else 0.0

    @property
    def output_step(self) -> float:
        """Interval between stored samples [s]."""
        return float(self.t[1] - self.t[0]) if self.t.size > 1 else self.step

    def window(self, t_start: float | None = None, t_end: float | None = None) -> TimeHistory:
        """The samples with t_start <= t <= t_end [s] (times kept as they are)."""
        lo = -math.inf if t_start is None else t_start
        hi = math.inf if t_end is None else t_end
        m = (self.t >= lo) & (self.t <= hi)
        return TimeHistory(self.t[m], self.x[m], self.step, self.params, self.gear, self.variant,
                           dict(self.condition), self.x0, self.completed, self.startup)

    def columns(self, display: bool = False) -> dict[str, np.ndarray]:
        """``{"t": ..., "theta": ..., ...}``; with ``display`` the DOFs in :data:`DOF_UNITS` (mrad, mm)."""
        out = {"t": self.t}
        for j, name in enumerate(STATE):
            out[name] = self.x[:, j] * (DOF_UNITS[name][0] if display else 1.0)
        return out


def _resolve(gear: Gear | str | ModelParameters, speed: Any, load: Any, strut_outer_length: Any,
             variant: str | None, overrides: dict[str, Any]) -> tuple[np.ndarray, str, str, dict]:
    if isinstance(gear, ModelParameters):
        if gear.size != 1:
            raise ConditionError(f"simulate: expected parameters of one condition, got {gear.size}")
        if any(v is not None for v in (speed, load, strut_outer_length, variant)) or overrides:
            raise ConditionError("simulate: give conditions either in the ModelParameters or as arguments")
        q = gear.values[0].copy()
        cond = {"speed": float(q[IDX["V"]]), "load": float(q[IDX["F_z"]]), "strut_outer_length": None}
        return q, gear.gear, gear.variant, cond
    g = load_gear(gear) if isinstance(gear, str) else gear
    p = model_parameters(g, speed=speed, load=load, strut_outer_length=strut_outer_length, variant=variant,
                         **overrides)
    if p.size != 1:
        raise ConditionError(f"simulate: expected one condition, got {p.size}")
    q = p.values[0].copy()
    L1 = g.params["L1"] if strut_outer_length is None else float(strut_outer_length)
    cond = {"speed": float(q[IDX["V"]]), "load": float(q[IDX["F_z"]]), "strut_outer_length": L1}
    return q, p.gear, p.variant, cond


def startup_time(A: np.ndarray, step: float) -> float:
    """Initial interval integrated with refined steps by :func:`simulate` [s].

    ``A`` is the Jacobian (6, 6) at the start [1/s], ``step`` the ETD2 step h [s].

    An initial state off the slow manifold (the paper's Delta_L = Delta_R = 0.01 m) excites the
    non-oscillatory tyre eigenvalues -V/sigma (|lambda| h up to ~0.5 at 1 ms and 200 m/s). While they
    decay, the nonlinear remainder g changes on their time scale and the linear extrapolation of g in
    ETD2 is least accurate; this start-up error dominates the global error (measured: 2e-3 of the
    amplitude at 200 m/s with h = 1 ms, 1e-5 with the refined start). The start-up interval is five
    time constants of the slowest such fast mode: 5 / min |Re lambda| over the eigenvalues with
    |Re lambda| >= |Im lambda| and |lambda| h >= 0.05 (0 if there are none).
    """
    lam = np.linalg.eigvals(np.asarray(A, dtype=float))
    fast = lam[(np.abs(lam.real) >= np.abs(lam.imag)) & (np.abs(lam) * step >= 0.05) & (lam.real < 0)]
    return 0.0 if fast.size == 0 else float(5.0 / np.min(np.abs(fast.real)))


def simulate(gear: Gear | str | ModelParameters, duration: float, x0: Any = DEFAULT_X0,
             step: float | None = None, *, speed: Any = None, load: Any = None, strut_outer_length: Any = None,
             variant: str | None = None, decimate: int = 1, startup_refine: int = 16,
             bound: float = DEFAULT_BOUND, **overrides: Any) -> TimeHistory:
    """Noise-free nonlinear time history by ETD2 (BENCH.md section 7 step 3 with xi = 0).

    Parameters
    ----------
    gear : Gear, str or ModelParameters
        A gear (or bundled gear name / path) with the conditions below, or the parameters of one
        condition.
    duration : float
        Simulated time T [s], > 0.
    x0 : array_like
        Initial state (6,) [rad, rad/s, rad, rad/s, m, m]; default the paper's theta = phi = 0,
        Delta_L = Delta_R = 0.01 m (Figures 7-8).
    step : float, optional
        ETD2 step h [s]; default the largest step <= :func:`default_step` that divides ``duration``
        (0.5 ms for the paper gear). A given step is used as is, with round(T / h) steps.
    speed, load, strut_outer_length : float, optional
        V [m/s], F_z [N], L1 [m]; default the gear's.
    variant : str, optional
        Model variant (MODEL.md section 4); default the gear's.
    decimate : int
        Keep every ``decimate``-th step in the output (output interval ``decimate * step``).
    startup_refine : int
        The first :func:`startup_time` seconds are integrated with step h / startup_refine
        (1 disables it).
    bound : float
        Stop when a state component exceeds this magnitude [rad, rad/s, m] or is not finite
        (``completed = False``).
    **overrides
        Gear keys and switches, as for :func:`calibration.model.model_parameters`.

    Returns
    -------
    TimeHistory
        Samples at t = 0, decimate h, ..., up to T.
    """
    if not (isinstance(duration, int | float | np.floating) and duration > 0 and math.isfinite(duration)):
        raise ConditionError(f"duration = {duration!r}: expected a simulated time > 0 s")
    if int(decimate) < 1 or int(startup_refine) < 1:
        raise ConditionError("decimate and startup_refine must be integers >= 1")
    decimate = int(decimate)
    x_init = np.array(x0, dtype=float).reshape(-1)
    if x_init.shape != (6,) or not np.all(np.isfinite(x_init)):
        raise ConditionError(f"x0 = {x0!r}: expected 6 finite numbers (theta, theta_dot, phi, phi_dot, "
                             f"Delta_L, Delta_R) [rad, rad/s, rad, rad/s, m, m]")
    q, gear_name, variant_name, cond = _resolve(gear, speed, load, strut_outer_length, variant, overrides)
    A = np.empty((6, 6))
    jacobian_point(q, A)
    if step is None:
        n_steps = int(math.ceil(duration / default_step(A) - 1e-9))    # the largest h <= default that divides T
        h = duration / n_steps
    else:
        h = float(step)
        if not (h > 0 and math.isfinite(h)):
            raise ConditionError(f"step = {step!r}: expected a time step > 0 s")
        n_steps = int(round(duration / h))
    if n_steps < 1:
        raise ConditionError(f"duration = {duration} s is shorter than one step of {h} s")
    eye = np.eye(6)
    rows = []
    sub = int(startup_refine)
    m_start = 0
    if sub > 1:
        m_start = min(n_steps, int(math.ceil(startup_time(A, h) / h)))
    integ: ETD2Integrator
    if m_start > 0:
        fine = ETD2Integrator(q, x_init, h / sub)
        # coarse index k <-> fine index k * sub; keep coarse k with k % decimate == 0, plus x_{m-1}
        obs = fine.advance(m_start * sub, eye, decimate=sub, bound=bound)
        rows.append(obs[np.arange(obs.shape[0]) % decimate == 0])
        if fine.stopped:
            integ = fine
        else:
            integ = ETD2Integrator(q, fine.x, h)
            f = np.empty(6)
            _remainder(np.ascontiguousarray(obs[-1]), integ.q, integ.A, f, integ.g_prev)   # g_{m-1}
            integ.k = m_start
    else:
        integ = ETD2Integrator(q, x_init, h)
    if not integ.stopped:
        rows.append(integ.advance(n_steps - m_start, eye, decimate=decimate, bound=bound))
        if not integ.stopped and n_steps % decimate == 0:
            rows.append(integ.x.reshape(1, 6).copy())          # the final state x_N at t = T
    X = np.vstack(rows)
    t = np.arange(X.shape[0]) * (h * decimate)
    return TimeHistory(t, X, h, q, gear_name, variant_name, cond, tuple(float(v) for v in x_init),
                       not integ.stopped, m_start * h)


# ---------------------------------------------------------------------------------------------
# Oscillation analysis

def _refined_extrema(t: np.ndarray, s: np.ndarray, idx: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Times and values of sampled extrema ``idx`` of ``s``, refined by a 3-point parabola."""
    if idx.size == 0:
        return np.empty(0), np.empty(0)
    i = np.clip(idx, 1, s.size - 2)
    ym, y0, yp = s[i - 1], s[i], s[i + 1]
    den = ym - 2.0 * y0 + yp
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.where(den != 0.0, 0.5 * (ym - yp) / den, 0.0)
    d = np.clip(d, -0.5, 0.5)
    dt = t[1] - t[0]
    return t[i] + d * dt, y0 - 0.25 * (ym - yp) * d


@dataclass(frozen=True)
class DofOscillation:
    """Oscillation of one DOF over the analysis window.

    Attributes
    ----------
    amplitude : float
        Half peak-to-peak over the last ``n_cycles`` cycles of the reference DOF [SI unit of the DOF].
    frequency_hz : float
        Highest peak of the DOF's amplitude spectrum over the analysis window [Hz]; NaN if none.
    mean : float
        Mean over the last cycles [SI unit].
    """

    amplitude: float
    frequency_hz: float
    mean: float


@dataclass(frozen=True)
class Oscillation:
    """Classification of a time history after its transient (see :func:`classify`).

    Attributes
    ----------
    outcome : str
        ``"converging"``, ``"diverging"``, ``"limit-cycle"`` or ``"undetermined"``.
    growth_rate : float
        Least-squares slope of ln(cycle amplitude) of the reference DOF over the window [1/s];
        negative when converging. NaN without an oscillation.
    growth_per_cycle : float
        growth_rate / frequency [-]: the relative amplitude change per cycle.
    amplitude_spread : float
        (max - min) / mean of the cycle amplitudes of the reference DOF over the last ``n_cycles``
        cycles [-].
    frequency_hz : float
        Dominant frequency of the reference DOF [Hz] (defines the cycle length).
    dofs : dict
        :class:`DofOscillation` of every DOF in :data:`DOFS`.
    reference : str
        Reference DOF.
    window : tuple
        Analysis window (t_start, t_end) [s].
    n_cycles : int
        Cycles of the reference DOF in the window.
    reason : str
        One line on how the outcome was decided.
    """

    outcome: str
    growth_rate: float
    growth_per_cycle: float
    amplitude_spread: float
    frequency_hz: float
    dofs: dict
    reference: str
    window: tuple
    n_cycles: int
    reason: str

    def to_dict(self) -> dict:
        """Plain-Python form (JSON-ready; NaN becomes None)."""
        return {
            "outcome": self.outcome, "reason": self.reason, "reference": self.reference,
            "window": [finite_or_none(self.window[0]), finite_or_none(self.window[1])], "n_cycles": int(self.n_cycles),
            "growth_rate": finite_or_none(self.growth_rate), "growth_per_cycle": finite_or_none(self.growth_per_cycle),
            "amplitude_spread": finite_or_none(self.amplitude_spread),
            "frequency_hz": finite_or_none(self.frequency_hz),
            "dofs": {k: {"amplitude": finite_or_none(v.amplitude), "frequency_hz": finite_or_none(v.frequency_hz),
                         "mean": finite_or_none(v.mean)}
                     for k, v in self.dofs.items()},
        }


def _half_range(t: np.ndarray, s: np.ndarray) -> float:
    """Half peak-to-peak of ``s``, its extreme samples refined by a 3-point parabola."""
    _, vmax = _refined_extrema(t, s, np.array([int(np.argmax(s))]))
    _, vmin = _refined_extrema(t, s, np.array([int(np.argmin(s))]))
    return float(0.5 * (vmax[0] - vmin[0]))


def dominant_frequency(t: np.ndarray, s: np.ndarray) -> float:
    """Frequency of the highest peak of the amplitude spectrum of ``s`` [Hz] (NaN if none).

    Mean removed, Blackman-Harris window, 8 x zero padding, bins above 5 / span, parabola through the
    log amplitude of the top bin and its neighbours (the method of :func:`spectra`).

    Parameters
    ----------
    t : numpy.ndarray
        Evenly spaced times [s].
    s : numpy.ndarray
        Samples [any unit].
    """
    n = s.size
    dt = t[1] - t[0]
    win = scipy.signal.get_window("blackmanharris", n)
    nfft = 8 * n
    a = np.abs(np.fft.rfft((s - s.mean()) * win, nfft))
    f = np.fft.rfftfreq(nfft, dt)
    band = np.nonzero(f >= 5.0 / (n * dt))[0]
    if band.size < 3 or not np.any(a[band] > 0):
        return float("nan")
    k = int(band[np.argmax(a[band])])
    if k <= band[0] or k >= a.size - 1:
        return float("nan")
    lm, l0, lp = np.log(a[k - 1:k + 2] + 1e-300)
    den = lm - 2.0 * l0 + lp
    d = 0.5 * (lm - lp) / den if den < 0 else 0.0
    return float(f[k] + d * (f[1] - f[0]))


def classify(history: TimeHistory, *, transient: float | None = None, reference: str = "theta",
             n_cycles: int = 10, rate_tol: float = 1e-3, amplitude_tol: float = 1e-2) -> Oscillation:
    """Converging, diverging or limit cycle: the motion after a transient (paper section 3, Figures 4, 7).

    Method
    ------
    1. A run stopped by the integrator's bound is ``diverging``.
    2. Window: t >= ``transient`` (default: the second half of the record).
    3. Frequency of a DOF: the highest peak of its amplitude spectrum over the window (mean removed,
       Blackman-Harris window, 8 x zero padding, parabola through the log amplitude of the top three
       bins). The reference DOF's frequency f defines the cycle P = 1/f.
    4. Cycle amplitudes: the window is cut into consecutive blocks of length P; a_j = half
       peak-to-peak of the reference DOF in block j (extreme samples refined by a 3-point parabola).
       growth_rate r = least-squares slope of ln a_j against block time; growth per cycle r / f.
       Settledness: spread = (max - min) / mean of a_j over the last ``n_cycles`` blocks.
    5. Outcome: r / f < -rate_tol -> ``converging``; r / f > rate_tol -> ``diverging``; otherwise,
       if spread <= amplitude_tol -> ``limit-cycle``, else ``undetermined`` (amplitude not settled, e.g. a
       strongly modulated motion; simulate longer). Without an oscillation (no spectral peak, or fewer
       than 4 cycles in the window) the largest |x| of the reference DOF in the last quarter of the
       window against the first quarter decides; an identically zero record is converging.
    6. Per DOF: amplitude = half peak-to-peak over the last ``n_cycles`` cycles (the limit-cycle
       amplitude once settled), frequency as in 3, mean over the same cycles.

    With the defaults a damped oscillation is called converging (or growing, diverging) when
    |damping ratio| > rate_tol / (2 pi) = 1.6e-4; a limit cycle must be settled to 1 % in amplitude.
    A limit cycle that is still being approached inside the window (growth faster than rate_tol per
    cycle) is reported as diverging: simulate longer, or pass a longer ``transient``.

    Parameters
    ----------
    history : TimeHistory
    transient : float, optional
        Time discarded before the analysis [s]; default half the duration.
    reference : str
        DOF whose cycles define the analysis (one of :data:`DOFS`).
    n_cycles : int
        Number of final cycles for the amplitudes and the settledness test.
    rate_tol : float
        Tolerance on the relative amplitude change per cycle [-].
    amplitude_tol : float
        Tolerance on the spread of the last cycle amplitudes [-].

    Returns
    -------
    Oscillation
    """
    if reference not in DOFS:
        raise ConditionError(f"reference = {reference!r}: expected one of {', '.join(DOFS)}")
    t_all = history.t
    t0 = t_all[0] + 0.5 * (t_all[-1] - t_all[0]) if transient is None else t_all[0] + float(transient)
    w = history.window(t0)
    t = w.t
    nan = float("nan")
    empty = {k: DofOscillation(nan, nan, nan) for k in DOFS}
    if not history.completed:
        win = (float(t_all[0]), float(t_all[-1]))
        return Oscillation("diverging", nan, nan, nan, nan, empty, reference, win, 0,
                           f"a state component left the integration bound at t = {history.t[-1]:.4g} s")
    if t.size < 16:
        raise ConditionError("classify: fewer than 16 samples after the transient; simulate longer")
    win = (float(t[0]), float(t[-1]))
    sig = {k: w.x[:, _DOF_INDEX[k]] for k in DOFS}
    s_ref = sig[reference]
    f_ref = dominant_frequency(t, s_ref) if np.ptp(s_ref) > 0 else nan
    n_blocks = int(math.floor((t[-1] - t[0]) * f_ref)) if math.isfinite(f_ref) else 0
    if n_blocks < 4:
        raw = np.abs(s_ref)
        q = max(1, t.size // 4)
        early, late = float(np.max(raw[:q])), float(np.max(raw[-q:]))
        if early == 0.0 and late == 0.0:
            outcome, reason = "converging", "the reference DOF is identically zero (at the equilibrium)"
        elif late < early:
            outcome, reason = "converging", f"no oscillation; max|{reference}| falls {early:.3g} -> {late:.3g}"
        elif late > early:
            outcome, reason = "diverging", f"no oscillation; max|{reference}| grows {early:.3g} -> {late:.3g}"
        else:
            outcome, reason = "undetermined", "no oscillation and no trend"
        dofs = {k: DofOscillation(_half_range(t, v), nan, float(np.mean(v))) for k, v in sig.items()}
        return Oscillation(outcome, nan, nan, nan, f_ref, dofs, reference, win, n_blocks, reason)
    period = 1.0 / f_ref
    edges = t[0] + period * np.arange(n_blocks + 1)
    idx = np.searchsorted(t, edges)
    amps = np.array([_half_range(t[idx[j]:idx[j + 1]], s_ref[idx[j]:idx[j + 1]]) for j in range(n_blocks)])
    tc = 0.5 * (edges[:-1] + edges[1:])
    ok = amps > 0
    rate = float(np.polyfit(tc[ok], np.log(amps[ok]), 1)[0]) if ok.sum() >= 3 else nan
    per_cycle = rate * period
    last = amps[ok][-n_cycles:]
    spread = float((last.max() - last.min()) / last.mean()) if last.size else nan
    if per_cycle < -rate_tol:
        outcome, reason = "converging", f"amplitude falls {abs(per_cycle):.2%} per cycle"
    elif per_cycle > rate_tol:
        outcome, reason = "diverging", f"amplitude grows {per_cycle:.2%} per cycle"
    elif spread <= amplitude_tol:
        outcome, reason = "limit-cycle", (f"amplitude settled: {per_cycle:+.1e} per cycle, spread {spread:.1e} "
                                          f"over the last {last.size} cycles")
    else:
        outcome, reason = "undetermined", (f"bounded oscillation without trend ({per_cycle:+.1e} per cycle) but "
                                           f"with a modulated amplitude (spread {spread:.2e} over the last "
                                           f"{last.size} cycles): not a settled limit cycle -- quasi-periodic, or "
                                           f"still transient (simulate longer to tell)")
    k0 = max(0, n_blocks - n_cycles)
    tail = slice(idx[k0], idx[n_blocks])
    dofs = {}
    for k, v in sig.items():
        fq = dominant_frequency(t, v) if np.ptp(v) > 0 else nan
        dofs[k] = DofOscillation(_half_range(t[tail], v[tail]), fq, float(np.mean(v[tail])))
    return Oscillation(outcome, rate, per_cycle, spread, float(f_ref), dofs, reference, win, n_blocks, reason)


# ---------------------------------------------------------------------------------------------
# Spectra

@dataclass(frozen=True)
class SpectralPeak:
    """One peak of an amplitude spectrum.

    Attributes
    ----------
    frequency_hz : float
        Peak frequency, refined by a parabola through the log amplitude of the three highest bins
        of the zero-padded spectrum [Hz].
    amplitude : float
        Peak height [SI unit of the DOF]: a stationary sinusoid of amplitude a gives a.
    prominence : float
        ``scipy.signal.find_peaks`` prominence divided by the largest amplitude in the band [-].
    """

    frequency_hz: float
    amplitude: float
    prominence: float


@dataclass(frozen=True)
class Spectra:
    """Amplitude spectra of the DOFs of a time history and their peaks (see :func:`spectra`).

    Attributes
    ----------
    frequency_hz : numpy.ndarray
        (m,) frequencies of the zero-padded FFT within the band [Hz].
    amplitude : dict
        DOF name -> (m,) amplitude spectrum [SI unit of the DOF].
    peaks : dict
        DOF name -> list of :class:`SpectralPeak`, sorted by frequency.
    window : str
        Spectral window.
    span : tuple
        Time span analysed (t_start, t_end) [s].
    """

    frequency_hz: np.ndarray
    amplitude: dict
    peaks: dict
    window: str
    span: tuple

    def to_dict(self) -> dict:
        """Peaks per DOF as plain Python."""
        return {k: [{"frequency_hz": p.frequency_hz, "amplitude": p.amplitude, "prominence": p.prominence}
                    for p in v] for k, v in self.peaks.items()}


def spectra(history: TimeHistory, *, t_start: float = 0.0, t_end: float | None = None,
            dofs: tuple[str, ...] = DOFS, f_min: float | None = None, f_max: float | None = None,
            rel_prominence: float = 0.01, max_peaks: int = 6, pad: int = 8,
            window: str = "blackmanharris") -> Spectra:
    """Amplitude spectrum of every DOF and its peaks (the FFT analysis of the paper's Figure 9).

    Method: each DOF over [t_start, t_end] has its mean removed, is multiplied by the window
    (4-term Blackman-Harris by default: sidelobes below -92 dB, so a stationary limit cycle or a strong
    mode leaks no spurious peaks; main lobe +-4 bins), zero-padded to ``pad`` times its length and
    transformed; the amplitude is scaled by 2 / sum(window), so a stationary sinusoid of amplitude a
    shows a peak of height a. For a decaying mode with any non-negative envelope the modulus of the
    transform is largest exactly at the damped frequency, so peak frequencies estimate the damped modal
    frequencies of the nonlinear run.

    Peak rule: ``scipy.signal.find_peaks`` on the amplitude within [f_min, f_max] with
    ``prominence >= rel_prominence * max amplitude in the band`` (default 1 %, -40 dB); at most
    ``max_peaks`` of the most prominent are kept. Each peak's frequency is refined by a parabola through
    the log amplitude of its bin and the two neighbours.

    Parameters
    ----------
    history : TimeHistory
    t_start, t_end : float, optional
        Span analysed [s]; default the whole record.
    dofs : tuple of str
        DOFs to analyse (state names).
    f_min : float, optional
        Lower band edge [Hz]; default 5 / span (outside the main lobe of DC).
    f_max : float, optional
        Upper band edge [Hz]; default the Nyquist frequency.
    rel_prominence : float
        Peak prominence threshold relative to the band maximum [-].
    max_peaks : int
        Most peaks reported per DOF.
    pad : int
        Zero-padding factor (>= 1).
    window : str
        Any ``scipy.signal.get_window`` name.

    Returns
    -------
    Spectra
    """
    w_hist = history.window(t_start, t_end)
    n = w_hist.t.size
    if n < 16:
        raise ConditionError("spectra: fewer than 16 samples in the span; simulate longer")
    dt = w_hist.output_step
    span = n * dt
    win = scipy.signal.get_window(window, n)
    nfft = int(pad) * n
    f = np.fft.rfftfreq(nfft, dt)
    lo = 5.0 / span if f_min is None else float(f_min)
    hi = f[-1] if f_max is None else float(f_max)
    band = (f >= lo) & (f <= hi)
    fb = f[band]
    df = f[1] - f[0]
    amps: dict[str, np.ndarray] = {}
    peaks: dict[str, list[SpectralPeak]] = {}
    for name in dofs:
        if name not in STATE:
            raise ConditionError(f"spectra: unknown DOF {name!r}; expected state names {', '.join(STATE)}")
        s = w_hist[name] - np.mean(w_hist[name])
        a = np.abs(np.fft.rfft(s * win, nfft)) * (2.0 / win.sum())
        ab = a[band]
        amps[name] = ab
        top = float(ab.max()) if ab.size else 0.0
        found: list[SpectralPeak] = []
        if top > 0.0:
            # a prominence never exceeds the height above 0: filtering on height first is exact and fast
            idx, props = scipy.signal.find_peaks(ab, height=rel_prominence * top, prominence=rel_prominence * top)
            keep = np.argsort(props["prominences"])[::-1][:max_peaks]
            for i in keep:
                k = int(idx[i])
                fk, ak = fb[k], ab[k]
                if 0 < k < ab.size - 1 and min(ab[k - 1], ab[k], ab[k + 1]) > 0:
                    lm, l0, lp = np.log(ab[k - 1]), np.log(ab[k]), np.log(ab[k + 1])
                    den = lm - 2.0 * l0 + lp
                    if den < 0:
                        d = 0.5 * (lm - lp) / den
                        fk = fk + d * df
                        ak = float(np.exp(l0 - 0.25 * (lm - lp) * d))
                found.append(SpectralPeak(float(fk), float(ak), float(props["prominences"][i] / top)))
        peaks[name] = sorted(found, key=lambda p: p.frequency_hz)
    return Spectra(fb, amps, peaks, window, (float(w_hist.t[0]), float(w_hist.t[-1])))


# ---------------------------------------------------------------------------------------------
# Convergence

@dataclass(frozen=True)
class Convergence:
    """Envelope decay of one DOF (see :func:`convergence`).

    Attributes
    ----------
    dof : str
        The DOF.
    peak_time : float
        Time of the largest envelope point [s].
    peak : float
        Largest envelope value [SI unit].
    decay_rate : float
        -slope of the least-squares line through ln(envelope) for t >= peak_time [1/s]; positive when
        converging (compare with -Re lambda of the least-damped mode).
    convergence_time : float
        Time after which the envelope stays below ``fraction * peak`` [s]; NaN if not within the record.
    fraction : float
        The threshold fraction [-].
    converged : bool
        Whether convergence_time was reached within the record.
    """

    dof: str
    peak_time: float
    peak: float
    decay_rate: float
    convergence_time: float
    fraction: float
    converged: bool

    def to_dict(self) -> dict:
        """Plain-Python form (NaN -> None)."""
        return {"dof": self.dof, "peak_time": finite_or_none(self.peak_time), "peak": finite_or_none(self.peak),
                "decay_rate": finite_or_none(self.decay_rate),
                "convergence_time": finite_or_none(self.convergence_time),
                "fraction": self.fraction, "converged": self.converged}


def envelope(history: TimeHistory, dof: str = "theta") -> tuple[np.ndarray, np.ndarray]:
    """Peak envelope of the DOF ``dof`` of ``history`` about the equilibrium: the local maxima of |x(t)|,
    parabola-refined.

    Returns
    -------
    (times [s], values [SI unit])
    """
    s = np.abs(history[dof])
    idx, _ = scipy.signal.find_peaks(s)
    return _refined_extrema(history.t, s, idx)


def convergence(history: TimeHistory, dof: str = "theta", fraction: float = 0.1) -> Convergence:
    """Convergence time and decay rate of a DOF towards straight rolling (paper section 3.2, Figure 8).

    Envelope: the local maxima of |x(t)| (:func:`envelope`). Convergence time: the last time the
    envelope is at or above ``fraction`` times its maximum, moved to the crossing of the threshold by
    log-linear interpolation to the next envelope point ("the time for the envelope to fall below 10 %
    of its maximum" with the default). Decay rate: minus the least-squares slope of ln(envelope) against
    time from the maximum on.

    Parameters
    ----------
    history : TimeHistory
    dof : str
        State name; default the torsion angle theta.
    fraction : float
        Threshold fraction of the envelope maximum [-], in (0, 1).

    Returns
    -------
    Convergence
    """
    if not 0 < fraction < 1:
        raise ConditionError(f"fraction = {fraction}: expected a number in (0, 1)")
    te, e = envelope(history, dof)
    nan = float("nan")
    if e.size < 3:
        return Convergence(dof, nan, nan, nan, nan, fraction, False)
    imax = int(np.argmax(e))
    peak = float(e[imax])
    after = slice(imax, None)
    rate = -float(np.polyfit(te[after], np.log(e[after]), 1)[0]) if e.size - imax >= 3 else nan
    above = np.nonzero(e >= fraction * peak)[0]
    j = int(above[-1])
    if j == e.size - 1:
        return Convergence(dof, float(te[imax]), peak, rate, nan, fraction, False)
    thr = np.log(fraction * peak)
    l0, l1 = np.log(e[j]), np.log(e[j + 1])
    tc = te[j] + (te[j + 1] - te[j]) * (l0 - thr) / (l0 - l1) if l0 != l1 else te[j]
    return Convergence(dof, float(te[imax]), peak, rate, float(tc), fraction, True)

"""Bench forward model: predicted spectral features of flywheel-bench runs (BENCH.md sections 2-4).

The flywheel rim's lateral irregularity enters both tyre equations as the same slip velocity w(t), white
with one-sided PSD S_w = q V (BENCH.md section 2); the vibrometer reads v_m = z_m phi' plus white noise
of one-sided PSD N0 (section 3). For a stable run the predicted features are those of the *expected*
Welch estimate of the linear model's velocity PSD (section 4); for an unstable run, those of the
noise-free limit cycle.

A run can carry several channels: ``lateral`` spots read z_m phi' at z_m below the clamp
(BENCH.md section 3), ``torsion`` spots read r theta' at radius r from the steering axis (BENCH.md 9.3).
:func:`predict_channels` predicts, for every channel present, the main features (f_d, A_d, zeta_d,
BENCH.md 5.2) and, for lateral channels, the bending-peak features (f_b, A_b, zeta_b,
:mod:`calibration.features.bending`), with the same feature code that measures records.

The linear step (the state matrix A whose transfer function gives the expected PSD) is one function,
:func:`linear_system`; its ``linearisation`` argument substitutes another (e.g. an equivalent-linear)
Jacobian. Everything is vectorised over the runs and channels of a calibration.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numba import njit
from scipy.signal import resample_poly

from calibration.errors import ConditionError
from calibration.gear import Gear
from calibration.linearise import statistical_linearisation
from calibration.model import DISTURBANCE_INPUT, IDX, STATE_INDEX, ModelParameters, jacobian, model_parameters
from calibration.simulate import ETD2Integrator

#: Threads of :func:`thread_map` at most (independent limit-cycle simulations of a prediction or a Jacobian).
MAX_THREADS = 4
#: The coefficients BENCH.md calibrates: Eq. (7) coefficient, total torsional damping C_theta + C_sh
#: [N m s/rad], lateral-bending damping [N m s/rad], disturbance level [m].
CALIBRATED = ("k_lambda", "c_theta", "C_phi", "q")
#: Channel roles the forward model predicts: lateral (z_m phi') and torsion (r theta').
ROLES = ("lateral", "torsion")
#: A linearisation: ModelParameters of N runs -> (N, 6, 6) state matrices [1/s and mixed].
LinearisationFunction = Callable[[ModelParameters], np.ndarray]
#: The linear step's choice: None or ``"jacobian"`` (the exact Jacobian at straight rolling), ``"statistical"``
#: (the Gaussian-equivalent A_eq of :mod:`calibration.linearise` at the run's q), or a callable.
Linearisation = LinearisationFunction | str
#: Names accepted for the ``linearisation`` argument.
LINEARISATIONS = ("jacobian", "statistical")


@dataclass(frozen=True)
class Channel:
    """One measurement channel of a run.

    Attributes
    ----------
    role : str
        ``lateral`` (v = z phi', z below the clamp along the strut) or ``torsion`` (v = r theta', r from
        the steering axis).
    position : float
        z [m] for a lateral channel, r [m] for a torsion channel.
    noise_psd : float or None
        One-sided measurement-noise PSD N0 of this channel [(m/s)^2/Hz]; None: the run's ``noise_psd``.
    label : Any
        Bookkeeping (e.g. the record number or the database id of the channel).
    """

    role: str
    position: float
    noise_psd: float | None = None
    label: Any = None


@dataclass(frozen=True)
class ChannelTable:
    """The channels of N runs flattened to C rows (arrays of shape (C,)).

    Attributes
    ----------
    run : numpy.ndarray
        Run index of each channel (int).
    role : tuple[str, ...]
        Role of each channel.
    position : numpy.ndarray
        z [m] (lateral) or r [m] (torsion).
    noise_psd : numpy.ndarray
        N0 [(m/s)^2/Hz].
    labels : tuple
        Channel labels.
    """

    run: np.ndarray
    role: tuple[str, ...]
    position: np.ndarray
    noise_psd: np.ndarray
    labels: tuple

    @property
    def size(self) -> int:
        """Number of channels C."""
        return int(self.run.size)

    def output_matrix(self) -> np.ndarray:
        """(C, 6) output rows: z e_phi' (lateral) or r e_theta' (torsion) [m]."""
        out = np.zeros((self.size, 6))
        for i, (role, pos) in enumerate(zip(self.role, self.position, strict=True)):
            out[i, STATE_INDEX["phi_dot" if role == "lateral" else "theta_dot"]] = pos
        return out


@dataclass(frozen=True)
class BenchRuns:
    """Conditions of N bench runs (BENCH.md section 6), as arrays of shape (N,).

    Attributes
    ----------
    strut_outer_length : numpy.ndarray
        L1 [m].
    speed : numpy.ndarray
        Flywheel rim speed V [m/s].
    load : numpy.ndarray
        Total vertical load on both wheels F_z [N].
    p_L, p_R : numpy.ndarray
        Tyre pressure ratios [-].
    z_m : numpy.ndarray
        Vibrometer spot distance below the clamp [m].
    noise_psd : numpy.ndarray
        One-sided vibrometer noise PSD N0 [(m/s)^2/Hz].
    ids : tuple
        Run identifiers (bookkeeping only).
    channels : tuple
        Per run a tuple of :class:`Channel`; empty (the default) means one lateral channel per run at
        ``z_m`` with ``noise_psd`` (single-channel runs). The service fills it from its
        channels table: one Channel(role, position, noise_psd, label) per stored channel.
    """

    strut_outer_length: np.ndarray
    speed: np.ndarray
    load: np.ndarray
    p_L: np.ndarray
    p_R: np.ndarray
    z_m: np.ndarray
    noise_psd: np.ndarray
    ids: tuple = field(default=())
    channels: tuple = field(default=())

    @property
    def size(self) -> int:
        """Number of runs."""
        return int(self.speed.shape[0])

    def run_channels(self, k: int) -> tuple[Channel, ...]:
        """The channels of run ``k`` (the default single lateral channel when none are given)."""
        if self.channels:
            return tuple(self.channels[k])
        return (Channel("lateral", float(self.z_m[k]), float(self.noise_psd[k])),)

    def channel_table(self) -> ChannelTable:
        """All channels of all runs, flattened in run order (:class:`ChannelTable`)."""
        if self.channels and len(self.channels) != self.size:
            raise ConditionError(f"channels: {len(self.channels)} channel lists for {self.size} runs")
        run, role, pos, noise, labels = [], [], [], [], []
        for k in range(self.size):
            for ch in self.run_channels(k):
                run.append(k)
                role.append(ch.role)
                pos.append(float(ch.position))
                noise.append(float(self.noise_psd[k] if ch.noise_psd is None else ch.noise_psd))
                labels.append(ch.label)
        return ChannelTable(np.asarray(run, dtype=int), tuple(role), np.asarray(pos, dtype=float),
                            np.asarray(noise, dtype=float), tuple(labels))

    @classmethod
    def from_records(cls, gear: Gear, records: Sequence[Mapping[str, Any]]) -> BenchRuns:
        """Build from ``records``: dicts with keys strut_outer_length [m], speed [m/s] and optionally load [N],
        p_L, p_R [-] (pressure ratios), z_m [m], noise_psd [(m/s)^2/Hz], id.

        Missing values default to the gear's nominal load, its pressures, and its ``[bench]`` z_m and
        noise density (N0 = noise_asd^2, BENCH.md section 3). An optional ``channels`` key holds a list
        of :class:`Channel` or of dicts ``{"role", "position", "noise_psd"?, "label"?}``; if any record
        has it, every record without it gets the single lateral channel at its z_m.
        """
        bench = gear.bench
        n0 = bench.get("noise_asd", 0.0) ** 2

        def get(key: str, default: float | None) -> np.ndarray:
            vals = []
            for r in records:
                v = r.get(key)
                if v is None:
                    if default is None:
                        raise ValueError(f"bench run {r.get('id', '?')}: {key} is required")
                    v = default
                vals.append(float(v))
            return np.asarray(vals)

        has_channels = any(r.get("channels") for r in records)
        z_m = get("z_m", bench.get("z_m", math.nan if has_channels else None))
        noise = get("noise_psd", n0)
        channels: tuple = ()
        if has_channels:
            lists = []
            for k, r in enumerate(records):
                given = r.get("channels") or [Channel("lateral", float(z_m[k]))]
                lists.append(tuple(c if isinstance(c, Channel) else
                                   Channel(str(c["role"]), float(c["position"]), c.get("noise_psd"), c.get("label"))
                                   for c in given))
            channels = tuple(lists)
        return cls(
            strut_outer_length=get("strut_outer_length", None), speed=get("speed", None),
            load=get("load", gear.params["load"]), p_L=get("p_L", gear.params["p_L"]),
            p_R=get("p_R", gear.params["p_R"]), z_m=z_m,
            noise_psd=noise, ids=tuple(r.get("id") for r in records), channels=channels)


def nominal_coefficients(gear: Gear, variant: str | None = None) -> dict[str, float]:
    """The gear file's values of theta (BENCH.md section 4): k_lambda (switch) [-], c_theta = C_theta + c_sh C_sh
    [N m s/rad], C_phi [N m s/rad], and ``[bench] q`` [m] when present, for the switch ``variant`` (None: the
    gear's default).

    c_theta is rounded to 12 significant digits, so that 0.2 + 0.1 is the spec's 0.30 rather than
    0.30000000000000004.
    """
    sw = gear.switch_values(variant)
    p = gear.params
    out = {"k_lambda": float(sw["k_lambda"]), "c_theta": float(f"{p['C_theta'] + sw['c_sh'] * p['C_sh']:.12g}"),
           "C_phi": float(p["C_phi"])}
    if "q" in gear.bench:
        out["q"] = float(gear.bench["q"])
    return out


def calibrated_overrides(theta: Mapping[str, Any]) -> dict[str, Any]:
    """Model overrides of a coefficient set ``theta`` (BENCH.md section 4): c_theta -> C_theta with C_sh = 0;
    q dropped (it is the disturbance level, not a model parameter); every other key passes through."""
    out: dict[str, Any] = {}
    for key, value in theta.items():
        if key == "q":
            continue
        if key == "c_theta":
            out["C_theta"] = value
            out["C_sh"] = 0.0
        else:
            out[key] = value
    return out


def bench_parameters(gear: Gear, runs: BenchRuns, theta: Mapping[str, Any], variant: str = "paper") -> ModelParameters:
    """Model parameters of the runs under coefficient set ``theta`` (BENCH.md section 4).

    ``theta`` may hold ``k_lambda``, ``c_theta`` (entering as C_theta = c_theta, C_sh = 0), ``C_phi`` and
    any other gear-file key; ``q`` is not a model parameter and is ignored here. ``variant`` is the gear's
    switch variant (MODEL.md, reading R is ``paper``).
    """
    overrides = calibrated_overrides(theta)
    return model_parameters(gear, speed=runs.speed, load=runs.load, strut_outer_length=runs.strut_outer_length,
                            variant=variant, p_L=runs.p_L, p_R=runs.p_R, **overrides)


def linear_system(params: ModelParameters, linearisation: Linearisation | None = None,
                  q: Any = None) -> np.ndarray:
    """THE linear step of the forward model: the state matrix A of each run (BENCH.md section 4).

    Default (None or ``"jacobian"``): the exact analytic Jacobian J at straight rolling (MODEL.md section 7).
    ``"statistical"``: the Gaussian-equivalent matrix A_eq = E[df/dx] of
    :func:`calibration.linearise.statistical_linearisation` at the disturbance level ``q``
    (Roberts & Spanos ch. 5-6), which removes the linear prediction's model-form bias of BENCH.md 8.3/10.1;
    it is J where J is unstable (the forward model then uses its limit-cycle branch) or where the iteration
    did not converge. A callable substitutes any other matrix. Every expected PSD and transfer function of
    this module comes from the A returned here; stability is always decided from J
    (:func:`predict_channels`).

    Parameters
    ----------
    params : ModelParameters
        N run conditions.
    linearisation : str or callable, optional
        None/``"jacobian"``, ``"statistical"``, or ``linearisation(params) -> (N, 6, 6)`` state matrices
        [1/s and mixed units of the state].
    q : array_like, optional
        Disturbance level [m], (N,) or scalar; required by ``"statistical"`` (S_w = q V).

    Returns
    -------
    numpy.ndarray
        (N, 6, 6) state matrices.
    """
    if linearisation is None or linearisation == "jacobian":
        A = jacobian(params)
    elif linearisation == "statistical":
        if q is None:
            raise ConditionError("the statistical linearisation needs the disturbance level q [m]")
        A = statistical_linearisation(params, q).matrix
    elif isinstance(linearisation, str):
        raise ConditionError(f"linearisation {linearisation!r}: expected one of {', '.join(LINEARISATIONS)}, "
                             "None or a callable")
    else:
        A = linearisation(params)
    A = np.asarray(A, dtype=float).reshape(-1, 6, 6)
    if A.shape[0] != params.values.shape[0]:
        raise ConditionError(f"linearisation returned {A.shape[0]} matrices for {params.values.shape[0]} runs")
    return A


def channel_response(A: np.ndarray, outputs: np.ndarray, run: Any | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Modal form of the transfer from the rim slip velocity w to each output y = C x (BENCH.md 2-4, 9.3).

    H(s) = C (sI - A)^-1 B = sum_k r_k / (s - lambda_k), B = (0, 0, 0, 0, 1, 1)^T.

    Parameters
    ----------
    A : numpy.ndarray
        (N, 6, 6) state matrices from :func:`linear_system` [1/s and mixed].
    outputs : numpy.ndarray
        (C, 6) output rows [m]: z_m e_phi' (lateral) or r e_theta' (torsion).
    run : array_like, optional
        (C,) run index of each output row; default row c belongs to run c (C = N).

    Returns
    -------
    (lam, r) : tuple of numpy.ndarray
        Eigenvalues of each row's run [1/s] and residues [m/s per m/s], each (C, 6) complex.
    """
    lam, vec = np.linalg.eig(A)
    vinv = np.linalg.inv(vec)
    vb = vinv @ DISTURBANCE_INPUT
    idx = np.arange(A.shape[0]) if run is None else np.asarray(run, dtype=int)
    cv = np.einsum("cs,csk->ck", np.asarray(outputs, dtype=float), vec[idx])
    return lam[idx], cv * vb[idx]


@njit(cache=True)
def _modal_psd_kernel(lam: np.ndarray, r: np.ndarray, omega: np.ndarray, gain: np.ndarray, noise: np.ndarray,
                      out: np.ndarray) -> None:
    for c in range(lam.shape[0]):
        for g in range(omega.size):
            h = 0j
            s = 1j * omega[g]
            for k in range(lam.shape[1]):
                h += r[c, k] / (s - lam[c, k])
            out[c, g] = (h.real * h.real + h.imag * h.imag) * gain[c] + noise[c]


def modal_psd(lam: np.ndarray, r: np.ndarray, f: Any, s_w: Any, noise_psd: Any) -> np.ndarray:
    """S(f) = |sum_k r_k/(j 2 pi f - lambda_k)|^2 S_w + N0 per output row (BENCH.md section 4.1) [(m/s)^2/Hz].

    Parameters
    ----------
    lam, r : numpy.ndarray
        (C, 6) eigenvalues [1/s] and residues [-] of :func:`channel_response`.
    f : array_like
        (G,) frequencies [Hz].
    s_w : array_like
        (C,) one-sided disturbance PSD S_w = q V [(m/s)^2/Hz].
    noise_psd : array_like
        (C,) one-sided measurement-noise PSD N0 [(m/s)^2/Hz].

    Returns
    -------
    numpy.ndarray
        (C, G).
    """
    omega = 2.0 * math.pi * np.ascontiguousarray(f, dtype=float).ravel()
    C = lam.shape[0]
    out = np.empty((C, omega.size))
    _modal_psd_kernel(np.ascontiguousarray(lam, dtype=complex), np.ascontiguousarray(r, dtype=complex), omega,
                      np.broadcast_to(np.asarray(s_w, dtype=float), (C,)).copy(),
                      np.broadcast_to(np.asarray(noise_psd, dtype=float), (C,)).copy(), out)
    return out


def velocity_response(params: ModelParameters, z_m: Any,
                      linearisation: Linearisation | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Modal form of the transfer from the rim slip velocity w to v_m = z_m phi' (BENCH.md sections 2-4).

    H(s) = C (sI - A)^-1 B = sum_k r_k / (s - lambda_k), with B = (0, 0, 0, 0, 1, 1)^T and C = z_m e_phi_dot;
    A from :func:`linear_system`.

    Parameters
    ----------
    params : ModelParameters
        N run conditions.
    z_m : array_like
        Spot distance below the clamp [m], (N,) or scalar.
    linearisation : callable, optional
        Substitute for the exact Jacobian (:func:`linear_system`).

    Returns
    -------
    (lam, r) : tuple of numpy.ndarray
        Eigenvalues [1/s] and residues [m/s per m/s], each ``(N, 6)`` complex.
    """
    A = linear_system(params, linearisation)
    lam, vec = np.linalg.eig(A)
    vinv = np.linalg.inv(vec)
    cv = np.asarray(z_m, dtype=float).reshape(-1, 1) * vec[:, STATE_INDEX["phi_dot"], :]
    vb = vinv @ DISTURBANCE_INPUT
    return lam, cv * vb


def velocity_psd(params: ModelParameters, z_m: Any, q: Any, f: Any, noise_psd: Any = 0.0) -> np.ndarray:
    """One-sided PSD of the measured velocity, S_v(f) = |H(j 2 pi f)|^2 q V + N0 [(m/s)^2/Hz] (BENCH.md section 4.1).

    Parameters
    ----------
    params : ModelParameters
        N run conditions (stable or not: the linear response is evaluated regardless).
    z_m : array_like
        Spot distance below the clamp [m], (N,) or scalar.
    q : array_like
        Disturbance level [m], (N,) or scalar; S_w = q V.
    f : array_like
        Frequencies [Hz], (K,).
    noise_psd : array_like
        N0 [(m/s)^2/Hz], (N,) or scalar.

    Returns
    -------
    numpy.ndarray
        (N, K).
    """
    lam, r = velocity_response(params, z_m)
    s = 2j * math.pi * np.asarray(f, dtype=float)
    h = np.einsum("nk,nkf->nf", r, 1.0 / (s[None, None, :] - lam[:, :, None]))
    speed = params.values[:, IDX["V"]]
    s_w = np.asarray(q, dtype=float).reshape(-1, 1) * speed[:, None]
    return np.abs(h) ** 2 * s_w + np.asarray(noise_psd, dtype=float).reshape(-1, 1)


# ---------------------------------------------------------------------------------------------
# Predicted features (BENCH.md section 4)

#: Limit-cycle branch settings (BENCH.md section 4, unstable condition).
LIMIT_CYCLE = {"step": 2e-4, "x0": (0.0, 0.0, 0.0, 0.0, 1e-3, 1e-3), "discard": 30.0, "keep": 40.0,
               "resample_down": 5}


def _welch_bins() -> np.ndarray:
    from calibration.features import F_MAX, SEGMENT_DURATION

    df = 1.0 / SEGMENT_DURATION
    return df * np.arange(1, int(round(F_MAX / df)) + 1)


def _kept_welch(v: np.ndarray, noise_psd: Any) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSDs of the kept limit-cycle samples ``v`` ((n, m) at the integrator's 5 kHz, [m/s]): resampled
    5 kHz -> 1 kHz, Welch with the section 5.1 settings, plus N0 ``noise_psd`` ((m,) or scalar
    [(m/s)^2/Hz]) in every bin (BENCH.md 4, unstable runs). Returns bins (K,) [Hz] and PSDs (m, K)."""
    from calibration.features import welch_psd

    lc = LIMIT_CYCLE
    fs = 1.0 / lc["step"] / lc["resample_down"]
    noise = np.broadcast_to(np.asarray(noise_psd, dtype=float), (v.shape[1],))
    rows = []
    f = None
    for i in range(v.shape[1]):
        f, P = welch_psd(resample_poly(v[:, i], 1, lc["resample_down"]), fs)
        rows.append(P + noise[i])
    return f, np.stack(rows)


def limit_cycle_psds(q_row: np.ndarray, outputs: np.ndarray, noise_psd: Any) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSDs of the noise-free limit cycle of one unstable run, one per output row (BENCH.md 4, unstable).

    ETD2 at h = 0.2 ms from x0 = (0, 0, 0, 0, 1 mm, 1 mm); 30 s discarded; the next 40 s of each output
    resampled 5 kHz -> 1 kHz; Welch PSD with the section 5.1 settings (7 segments), plus N0 in every bin.

    Parameters
    ----------
    q_row : numpy.ndarray
        One run's model-parameter row (:data:`calibration.model.PARAMS` order, SI units [m, kg, N, s, rad]).
    outputs : numpy.ndarray
        (m, 6) output rows [m] (z_m e_phi' or r e_theta').
    noise_psd : array_like
        (m,) or scalar N0 [(m/s)^2/Hz].

    Returns
    -------
    (f, P) : tuple of numpy.ndarray
        Bins (K,) [Hz] and PSDs (m, K) [(m/s)^2/Hz].
    """
    lc = LIMIT_CYCLE
    h = lc["step"]
    integ = ETD2Integrator(q_row, lc["x0"], h)
    C = np.atleast_2d(np.asarray(outputs, dtype=float))
    integ.advance(int(round(lc["discard"] / h)), C, decimate=10**9)
    v = integ.advance(int(round(lc["keep"] / h)), C)
    if integ.stopped:
        raise FloatingPointError("the limit-cycle simulation diverged (no bounded limit cycle)")
    return _kept_welch(v, noise_psd)


def orbit_psds(orbit: Any, outputs: np.ndarray, noise_psd: Any, phase: float = 0.0) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSDs of a periodic orbit's outputs, one per output row, as :func:`limit_cycle_psds` computes them
    from the simulation (BENCH.md 4, unstable): the orbit's periodic extension sampled at the integrator's
    5 kHz over the kept 40 s (the collocation polynomials, :meth:`calibration.cycles.Orbit.states`), resampled
    5 kHz -> 1 kHz, Welch PSD with the section 5.1 settings, plus N0 in every bin.

    The record starts at ``phase`` [-] of the period (tau = phase at the first kept sample). Where the
    simulation has settled on the stable orbit this is the same record up to that phase; the features move by
    less than 1e-6 of their value with the phase (the Hann windows' leakage between harmonics).

    Parameters
    ----------
    orbit : calibration.cycles.Orbit
        The orbit (its run's model parameters).
    outputs : numpy.ndarray
        (m, 6) output rows [m] (z_m e_phi' or r e_theta').
    noise_psd : array_like
        (m,) or scalar N0 [(m/s)^2/Hz].
    phase : float
        Phase of the first kept sample [-], in periods.

    Returns
    -------
    (f, P) : tuple of numpy.ndarray
        Bins (K,) [Hz] and PSDs (m, K) [(m/s)^2/Hz].
    """
    lc = LIMIT_CYCLE
    h = lc["step"]
    C = np.atleast_2d(np.asarray(outputs, dtype=float))
    n = int(round(lc["keep"] / h))
    v = orbit.states(h * np.arange(n), phase, C)          # the integrator's samples, 5 kHz
    return _kept_welch(v, noise_psd)


def orbit_feature_matrix(orbit: Any, outputs: np.ndarray, noise_psd: Any, phase: float = 0.0) -> np.ndarray:
    """(m, 6) features f_d [Hz], A_d [m/s], zeta_d [-] (NaN where unresolved) and NaN bending features of each
    output row's limit-cycle record from the orbit (:func:`orbit_psds`), the columns of
    :meth:`PredictedChannels.feature_matrix`; the feature code is that of an unstable run in
    :func:`channel_features` (BENCH.md 4, 5.2).

    Parameters
    ----------
    orbit : calibration.cycles.Orbit
        The orbit (its run's model parameters).
    outputs : numpy.ndarray
        (m, 6) output rows [m] (z_m e_phi' or r e_theta').
    noise_psd : array_like
        (m,) or scalar N0 [(m/s)^2/Hz].
    phase : float
        Phase of the record's first sample [-], in periods (:func:`orbit_psds`).
    """
    from calibration.features import features_from_psd

    f, P = orbit_psds(orbit, outputs, noise_psd, phase)
    out = np.full((P.shape[0], 6), np.nan)
    for i in range(P.shape[0]):
        fd, ad, z, resolved, _, _ = features_from_psd(f, P[i])
        out[i, :3] = fd, ad, (z if resolved else np.nan)
    return out


# ---------------------------------------------------------------------------------------------
# Per-channel predictions

@dataclass(frozen=True)
class PredictedChannels:
    """Predicted features of every channel of N runs (BENCH.md 4, 5.2, 9.3), arrays of shape (C,).

    Row c is channel c of :meth:`BenchRuns.channel_table` (run order, then channel order).

    Attributes
    ----------
    table : ChannelTable
        The channels (run index, role, position [m], N0 [(m/s)^2/Hz]).
    frequency_hz, amplitude, zeta : numpy.ndarray
        Main features f_d [Hz], A_d [m/s], zeta_d [-] (NaN where unresolved) of every channel.
    resolved : numpy.ndarray
        bool, the main peak is resolved.
    flags : tuple
        Main-feature flags per channel.
    bending_frequency_hz, bending_amplitude, bending_zeta : numpy.ndarray
        f_b [Hz], A_b [m/s], zeta_b [-]; NaN for torsion channels, where not requested or unavailable.
    bending_available : numpy.ndarray
        bool, the bending features exist for this channel.
    bending_reason : tuple
        Why a lateral channel has no bending features (None where it has them or is not lateral).
    stable : numpy.ndarray
        bool per channel: its run's linearisation is stable.
    max_real : numpy.ndarray
        Largest real part of the eigenvalues of the channel's run [1/s].
    """

    table: ChannelTable
    frequency_hz: np.ndarray
    amplitude: np.ndarray
    zeta: np.ndarray
    resolved: np.ndarray
    flags: tuple
    bending_frequency_hz: np.ndarray
    bending_amplitude: np.ndarray
    bending_zeta: np.ndarray
    bending_available: np.ndarray
    bending_reason: tuple
    stable: np.ndarray
    max_real: np.ndarray

    def feature_matrix(self) -> np.ndarray:
        """(C, 6) f_d [Hz], A_d [m/s], zeta_d [-], f_b [Hz], A_b [m/s], zeta_b [-] of every channel: the column
        order of :func:`feature_derivatives` and of the calibration's residual blocks."""
        return np.stack([self.frequency_hz, self.amplitude, self.zeta, self.bending_frequency_hz,
                         self.bending_amplitude, self.bending_zeta], axis=1)


def strut_below_clamp(gear: Gear, strut_outer_length: Any) -> np.ndarray:
    """Length of the strut below the clamp that a lateral spot may sit on: L1 + L2 (outer cylinder plus the
    inner rod below it) [m].

    Parameters
    ----------
    gear : Gear
        The gear (its ``L2`` [m]).
    strut_outer_length : array_like
        L1 [m].
    """
    return np.asarray(strut_outer_length, dtype=float) + float(gear.params.get("L2", 0.0))


def validate_channels(gear: Gear, runs: BenchRuns) -> ChannelTable:
    """The runs' channel table, checked: known roles, finite positions, a lateral spot on the strut
    (0 < z <= L1 + L2), a torsion spot off the steering axis (r > 0), N0 >= 0.

    Parameters
    ----------
    gear : Gear
        The bench gear (strut length L2 [m]).
    runs : BenchRuns
        Runs with their channels (positions [m]).

    Raises
    ------
    ConditionError
        Naming the run, the channel and the field.
    """
    table = runs.channel_table()
    top = strut_below_clamp(gear, runs.strut_outer_length)
    for c in range(table.size):
        k = int(table.run[c])
        rid = runs.ids[k] if k < len(runs.ids) and runs.ids[k] is not None else k
        where = f"run {rid}, channel {c - int(np.searchsorted(table.run, k))} ({table.role[c]})"
        role, pos = table.role[c], float(table.position[c])
        if role not in ROLES:
            raise ConditionError(f"{where}: role {role!r} is not predicted by the forward model; expected one of "
                                 f"{', '.join(ROLES)} ('other' channels are stored but not used by the fit)")
        if not math.isfinite(pos):
            raise ConditionError(f"{where}: position = {pos}: a {role} channel needs its position [m]")
        if role == "lateral" and not 0.0 < pos <= top[k] + 1e-12:
            raise ConditionError(
                f"{where}: position = {pos:g} m lies outside the strut: a lateral spot must be 0 < z_m <= "
                f"L1 + L2 = {top[k]:g} m below the clamp (BENCH.md section 3)")
        if role == "torsion" and not pos > 0.0:
            raise ConditionError(
                f"{where}: position = {pos:g} m: a torsion spot on the steering axis (r = 0) sees no r theta'; "
                f"r must be > 0 m (BENCH.md section 9.3)")
        if not (math.isfinite(table.noise_psd[c]) and table.noise_psd[c] >= 0):
            raise ConditionError(f"{where}: noise_psd = {table.noise_psd[c]}: expected N0 >= 0 [(m/s)^2/Hz]")
    return table


@dataclass(frozen=True)
class ChannelSpectra:
    """Expected Welch spectra of every channel of N runs under coefficients theta (BENCH.md 4.1, 9.3).

    Attributes
    ----------
    table : ChannelTable
        The channels (C rows).
    params : ModelParameters
        The runs' model parameters.
    max_real_run : numpy.ndarray
        (N,) largest real part of the Jacobian's eigenvalues per run [1/s].
    stable : numpy.ndarray
        (C,) bool: the channel's run is linearly stable (its spectra exist).
    bins, psd : numpy.ndarray
        Main-band bins (K,) [Hz] and PSDs (C, K) [(m/s)^2/Hz] (NaN rows for unstable runs).
    bending_bins, bending_psd : numpy.ndarray
        Bending-band bins (Kb,) [Hz] and PSDs (C, Kb) (NaN rows for unstable runs and non-lateral channels,
        or all NaN when not requested).
    """

    table: ChannelTable
    params: ModelParameters
    max_real_run: np.ndarray
    stable: np.ndarray
    bins: np.ndarray
    psd: np.ndarray
    bending_bins: np.ndarray
    bending_psd: np.ndarray


def channel_spectra(gear: Gear, runs: BenchRuns, theta: Mapping[str, Any], variant: str = "paper", *,
                    bending: bool = True, linearisation: Linearisation | None = None) -> ChannelSpectra:
    """The expected Welch PSD of every channel of every stable run (BENCH.md 4.1, 9.3), one batched
    evaluation: S_c(f) = |c (j 2 pi f I - A)^-1 B|^2 q V + N0_c, c = z e_phi' (lateral) or r e_theta'
    (torsion), A from :func:`linear_system`. Channels of one run and role (siblings, :func:`sibling_groups`,
    e.g. the points of a scan) share one unit-position spectrum: pos^2 E[Welch](S_unit) + N0 E[Welch](1), equal
    to their own spectra to round-off (1e-14 relative); a channel alone in its run and role is computed from its
    own transfer function, as before.

    Parameters
    ----------
    gear : Gear
        The bench gear.
    runs : BenchRuns
        N runs and their channels (positions [m], noise N0 [(m/s)^2/Hz]).
    theta : Mapping[str, Any]
        Coefficients (``k_lambda`` [-], ``c_theta`` [N m s/rad], ``C_phi`` [N m s/rad], ``q`` [m], any other
        gear key), scalars or (N,) arrays (one value per run; the Jacobian linearisation only).
    variant : str
        Model variant.
    bending : bool
        Also the bending-band PSD of lateral channels.
    linearisation : str or callable, optional
        As :func:`predict_channels`.
    """
    from calibration.features import bending as bend
    from calibration.features import expected_welch, expected_welch_grid

    table = validate_channels(gear, runs)
    q = np.broadcast_to(np.asarray(theta["q"] if "q" in theta else gear.bench["q"], dtype=float), (runs.size,))
    params = bench_parameters(gear, runs, theta, variant)
    if isinstance(linearisation, str) and linearisation not in LINEARISATIONS:
        raise ConditionError(f"linearisation {linearisation!r}: expected one of {', '.join(LINEARISATIONS)}, "
                             "None or a callable")
    J = linear_system(params)
    max_real_run = np.linalg.eigvals(J).real.max(axis=1)
    stable_run = max_real_run < 0.0
    if linearisation is None or linearisation == "jacobian":
        A = J
    else:   # the substitute on the stable branch only; unstable runs keep the limit cycle, decided from J
        if q.size and np.ptp(q) > 0:
            raise ConditionError("a linearisation other than the Jacobian needs one q for every run")
        A = J.copy()
        if stable_run.any():
            sub = ModelParameters(params.values[stable_run], (int(stable_run.sum()),), params.variant, params.gear)
            A[stable_run] = linear_system(sub, linearisation, float(q[0]))
    C = table.size
    bins = _welch_bins()
    fbins = bend.bending_bins()
    P = np.full((C, bins.size), np.nan)
    Pb = np.full((C, fbins.size), np.nan)
    stable = stable_run[table.run]
    rows = np.flatnonzero(stable)
    speed = params.values[:, IDX["V"]]
    unit, shared = sibling_groups(table, rows)
    alone = rows[~shared]
    if alone.size:   # a channel alone in its run and role: its own response, as always
        lam, r = channel_response(A, table.output_matrix()[alone], table.run[alone])
        s_w = q[table.run[alone]] * speed[table.run[alone]]
        P[alone] = expected_welch(bins, modal_psd(lam, r, expected_welch_grid(bins), s_w, table.noise_psd[alone]))
        lat = np.array([table.role[c] == "lateral" for c in alone], dtype=bool)
        if bending and lat.any():
            sel = np.flatnonzero(lat)
            Pb[alone[sel]] = bend.expected_welch_bending(modal_psd(lam[sel], r[sel], bend.bending_grid(), s_w[sel],
                                                                   table.noise_psd[alone[sel]]))
    if unit.size:    # siblings: S_c = pos_c^2 S_unit + N0_c, the unit-position spectrum once per run and role
        _sibling_spectra(A, table, rows[shared], unit[shared], q * speed, bins, P, Pb if bending else None)
    return ChannelSpectra(table, params, max_real_run, stable, bins, P, fbins, Pb)


def sibling_groups(table: ChannelTable, rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The channels among ``rows`` that share their run and role with another of ``rows`` (siblings).

    Siblings differ only by their position and noise floor: a lateral channel reads z phi', a torsion channel
    r theta', so S_c(f) = pos_c^2 |H_unit(f)|^2 q V + N0_c with one unit-position transfer function H_unit
    per run and role (BENCH.md 4.1, 9.3).

    Parameters
    ----------
    table : ChannelTable
        The channels.
    rows : numpy.ndarray
        (R,) channel indices considered (e.g. the stable ones) [-].

    Returns
    -------
    (group, shared) : tuple of numpy.ndarray
        group (R,) int: the index of the row's (run, role) group, numbered in order of first appearance;
        shared (R,) bool: the group holds more than one of ``rows``.
    """
    rows = np.asarray(rows, dtype=int)
    keys: dict[tuple[int, str], int] = {}
    group = np.array([keys.setdefault((int(table.run[c]), table.role[c]), len(keys)) for c in rows], dtype=int)
    shared = np.bincount(group, minlength=len(keys))[group] > 1 if rows.size else np.zeros(0, dtype=bool)
    return group, shared


def _sibling_spectra(A: np.ndarray, table: ChannelTable, rows: np.ndarray, group: np.ndarray, s_w_run: np.ndarray,
                     bins: np.ndarray, P: np.ndarray, Pb: np.ndarray | None) -> None:
    """Fill the expected Welch PSDs of sibling channels ``rows`` (:func:`sibling_groups`) into P (and, for
    lateral ones, Pb when given): E[Welch](pos^2 S_unit + N0) = pos^2 E[Welch](S_unit) + N0 E[Welch](1), the
    expected Welch estimate being linear; S_unit is the noise-free PSD at position 1 m, one per group.

    Parameters
    ----------
    A : numpy.ndarray
        (N, 6, 6) state matrices of the runs.
    table : ChannelTable
        The channels.
    rows, group : numpy.ndarray
        (R,) sibling channel indices and their group numbers [-].
    s_w_run : numpy.ndarray
        (N,) disturbance PSD q V of each run [(m/s)^2/Hz].
    bins : numpy.ndarray
        Main-band Welch bins [Hz].
    P, Pb : numpy.ndarray
        (C, K) main and (C, Kb) bending PSDs [(m/s)^2/Hz], filled in place; Pb None: no bending band.
    """
    from calibration.features import bending as bend
    from calibration.features import expected_welch, expected_welch_grid

    groups, first = np.unique(group, return_index=True)
    reps = rows[first]
    unit_out = np.zeros((reps.size, 6))
    for i, c in enumerate(reps):
        unit_out[i, STATE_INDEX["phi_dot" if table.role[c] == "lateral" else "theta_dot"]] = 1.0
    run = table.run[reps]
    lam, r = channel_response(A, unit_out, run)
    at = np.searchsorted(groups, group)            # each sibling's row in the unit spectra
    pos2 = table.position[rows] ** 2
    noise = table.noise_psd[rows]
    grid = expected_welch_grid(bins)
    E = expected_welch(bins, modal_psd(lam, r, grid, s_w_run[run], 0.0))
    P[rows] = pos2[:, None] * E[at] + noise[:, None] * expected_welch(bins, np.ones(grid.size))[None, :]
    if Pb is None:
        return
    lat_rep = np.array([table.role[c] == "lateral" for c in reps], dtype=bool)
    if not lat_rep.any():
        return
    sel = np.flatnonzero(lat_rep)
    bgrid = bend.bending_grid()
    Eb = np.zeros((reps.size, bend.bending_bins().size))
    Eb[sel] = bend.expected_welch_bending(modal_psd(lam[sel], r[sel], bgrid, s_w_run[run[sel]], 0.0))
    lat = lat_rep[at]
    one_b = bend.expected_welch_bending(np.ones(bgrid.size))
    Pb[rows[lat]] = pos2[lat, None] * Eb[at[lat]] + noise[lat, None] * one_b[None, :]


def predict_channels(gear: Gear, runs: BenchRuns, theta: Mapping[str, Any], variant: str = "paper", *,
                     bending: bool = True, linearisation: Linearisation | None = None) -> PredictedChannels:
    """Predicted features of every channel of every run under coefficients ``theta`` (BENCH.md 4, 9.3).

    Stable runs: the features of the expected Welch estimate of each channel's linear PSD
    (:func:`channel_spectra`, one batched evaluation for all channels). Main features by
    :func:`calibration.features.features_from_psd`, bending features (lateral channels) by
    :func:`calibration.features.bending_from_psd`: the code that measures records. Unstable runs: the main
    features of the noise-free limit cycle of each channel; no bending features (the limit-cycle record is
    sampled at 1 kHz).

    Parameters
    ----------
    gear : Gear
        The bench gear.
    runs : BenchRuns
        N runs and their channels (positions [m], noise N0 [(m/s)^2/Hz]).
    theta : Mapping[str, Any]
        ``k_lambda`` [-], ``c_theta`` [N m s/rad], ``C_phi`` [N m s/rad], ``q`` [m], any other gear key.
    variant : str
        Model variant.
    bending : bool
        Predict the bending features of lateral channels (BENCH.md 9.3).
    linearisation : str or callable, optional
        The linear step (:func:`linear_system`): None/``"jacobian"`` (exact Jacobian), ``"statistical"``
        (Gaussian-equivalent A_eq at q) or a callable; applied to the stable runs only,
        stability being decided from the Jacobian. Every channel (lateral main and bending, torsion) uses
        the same A.
    """
    return channel_features(channel_spectra(gear, runs, theta, variant, bending=bending,
                                            linearisation=linearisation), bending=bending)[0]


@dataclass(frozen=True)
class ChannelFits:
    """The peak fits behind a :class:`PredictedChannels`, one entry per channel (None where there is no fit:
    an edge peak, an unstable run's limit cycle, a torsion channel's bending band, bending not requested or
    unavailable)."""

    main: tuple
    bending: tuple


def channel_features(sp: ChannelSpectra, *, bending: bool = True) -> tuple[PredictedChannels, ChannelFits]:
    """The features of every channel from its spectra (the second half of :func:`predict_channels`), and the
    stable channels' peak fits, which :func:`feature_derivatives` linearises.

    Stable runs: :func:`calibration.features.features_from_psd` and, with ``bending``, for lateral channels
    :func:`calibration.features.bending_from_psd` on ``sp``'s expected spectra. The main peak fit of a channel
    with siblings (:func:`sibling_groups`) starts from the previous sibling's fit (``guess``): the same modes,
    so fewer steps to the same polished minimum, the features those of a cold start to round-off. Unstable
    runs: the main features of each channel's noise-free limit cycle (no fit state kept).
    """
    from calibration.features import bending as bend
    from calibration.features import features_from_psd

    table, params = sp.table, sp.params
    C = table.size
    nan = np.full(C, np.nan)
    fd, ad, zd = nan.copy(), nan.copy(), nan.copy()
    fb, ab, zb = nan.copy(), nan.copy(), nan.copy()
    resolved = np.zeros(C, dtype=bool)
    b_ok = np.zeros(C, dtype=bool)
    flags: list[tuple[str, ...]] = [()] * C
    reasons: list[str | None] = [None] * C
    main_fits: list[Any] = [None] * C
    bend_fits: list[Any] = [None] * C
    sibling: dict[tuple[int, str], Any] = {}     # the last main fit of each run and role
    for c in np.flatnonzero(sp.stable):
        key = (int(table.run[c]), table.role[c])
        fd[c], ad[c], z, resolved[c], flags[c], main_fits[c] = features_from_psd(sp.bins, sp.psd[c],
                                                                                 guess=sibling.get(key))
        if main_fits[c] is not None and main_fits[c].passes:
            sibling[key] = main_fits[c]
        zd[c] = z if resolved[c] else np.nan
        if bending and table.role[c] == "lateral":
            feats, bend_fits[c] = bend.bending_from_psd(sp.bending_bins, sp.bending_psd[c])
            b_ok[c] = feats.available
            reasons[c] = feats.reason
            fb[c], ab[c], zb[c] = feats.frequency_hz, feats.amplitude, feats.zeta
    outputs = table.output_matrix()
    for k in np.flatnonzero(sp.max_real_run >= 0.0):
        cs = np.flatnonzero(table.run == k)
        if not cs.size:
            continue
        f, P = limit_cycle_psds(params.values[k], outputs[cs], table.noise_psd[cs])
        for i, c in enumerate(cs):
            fd[c], ad[c], z, resolved[c], flags[c], _ = features_from_psd(f, P[i])
            zd[c] = z if resolved[c] else np.nan
            if table.role[c] == "lateral" and bending:
                reasons[c] = ("unstable run: the limit-cycle prediction is sampled at 1 kHz and has no bending "
                              "band")
    for c in range(C):
        if table.role[c] == "lateral" and not bending:
            reasons[c] = "bending features not requested"
    pred = PredictedChannels(table, fd, ad, zd, resolved, tuple(flags), fb, ab, zb, b_ok, tuple(reasons),
                             sp.stable, sp.max_real_run[table.run])
    return pred, ChannelFits(tuple(main_fits), tuple(bend_fits))


def tiled_runs(runs: BenchRuns, n: int) -> BenchRuns:
    """``runs`` repeated ``n`` times, block after block (block j = every run, in order): the runs of a
    batched evaluation at n parameter sets (theta arrays ``np.repeat(values, runs.size)``)."""
    return BenchRuns(*(np.tile(a, n) for a in (runs.strut_outer_length, runs.speed, runs.load, runs.p_L,
                                                runs.p_R, runs.z_m, runs.noise_psd)),
                     tuple(runs.ids) * n, tuple(runs.channels) * n)


def thread_map(fn: Callable[[Any], Any], items: Sequence[Any], workers: int | None = None) -> list[Any]:
    """``[fn(x) for x in items]`` on up to ``workers`` threads (default: the CPUs, at most :data:`MAX_THREADS`),
    in order. For independent forward evaluations ``fn`` whose time is in compiled kernels that release the GIL
    (the limit-cycle simulation :func:`calibration.simulate._etd2_kernel`, the peak model
    :func:`calibration.features.peak._model_kernel`)."""
    n = min(len(items), workers or min(os.cpu_count() or 1, MAX_THREADS))
    if n <= 1:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(n) as pool:
        return list(pool.map(fn, items))


def subset_runs(runs: BenchRuns, index: Any) -> BenchRuns:
    """The runs at ``index`` (integer array, in the order given), with their channels and ids."""
    idx = np.asarray(index, dtype=int)
    return BenchRuns(*(np.asarray(a)[idx] for a in (runs.strut_outer_length, runs.speed, runs.load, runs.p_L,
                                                     runs.p_R, runs.z_m, runs.noise_psd)),
                     tuple(runs.ids[i] for i in idx) if runs.ids else (),
                     tuple(runs.channels[i] for i in idx) if runs.channels else ())


def feature_derivatives(sp: ChannelSpectra, fits: ChannelFits, perturbed: ChannelSpectra, steps: Any, *,
                        bending: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Derivatives of every channel's features along p parameter directions, without re-fitting.

    The expected spectra are smooth in theta, the features are minimisers of peak fits to them: each
    stable channel's d feature = (fit sensitivity to its spectrum) x (d spectrum), the fit sensitivity by
    the implicit-function theorem on the centre's fit (:func:`calibration.features.feature_sensitivity`,
    :func:`calibration.features.bending_sensitivity`), d spectrum by a forward difference of the expected
    spectra (exact to the step's truncation; no fit noise). The same linearisation as the prediction's
    feature uncertainty (:func:`calibration.predict._linearised_features`).

    Parameters
    ----------
    sp, fits : ChannelSpectra, ChannelFits
        The centre's spectra and fits (:func:`channel_spectra`, :func:`channel_features`), C channels.
    perturbed : ChannelSpectra
        The spectra at the p perturbed parameter sets, of :func:`tiled_runs` (runs, p): C p channels, block
        j at direction j.
    steps : array_like
        (p,) the steps of the p directions [parameter units].
    bending : bool
        The bending features were predicted.

    Returns
    -------
    (d, exact) : (numpy.ndarray, numpy.ndarray)
        d (C, 6, p): d(f_d [Hz], A_d [m/s], zeta_d [-], f_b [Hz], A_b [m/s], zeta_b [-]) per unit step (0
        where a feature does not exist); exact (C,) bool: False where the linearisation does not hold (an
        unstable run, a run whose stability changes within a step, a fit on a bound or stopped before its
        re-centring converged), to be differenced by re-extraction instead.
    """
    from calibration import features as spec
    from calibration.features import bending as bend

    steps = np.asarray(steps, dtype=float)
    p = steps.size
    C = sp.table.size
    if perturbed.table.size != C * p:
        raise ConditionError(f"feature_derivatives: {perturbed.table.size} perturbed channels for {C} x {p}")
    d = np.zeros((C, 6, p))
    exact = np.zeros(C, dtype=bool)
    blocks = np.arange(p) * C
    for c in np.flatnonzero(sp.stable):
        if not perturbed.stable[blocks + c].all():
            continue
        state = fits.main[c]
        resolved = state is not None and state.resolved
        if resolved and not (state.converged and spec.fit_inside(state.params, state.centre, state.half_width)):
            continue
        bfit = fits.bending[c] if bending and sp.table.role[c] == "lateral" else None
        if bfit is not None and not bend.sensitivity_applies(sp.bending_bins, sp.bending_psd[c], bfit):
            continue
        dP = (perturbed.psd[blocks + c] - sp.psd[c]) / steps[:, None]
        d[c, 0:3] = spec.feature_sensitivity(sp.bins, sp.psd[c], dP, state, resolved)
        if bfit is not None:
            dPb = (perturbed.bending_psd[blocks + c] - sp.bending_psd[c]) / steps[:, None]
            d[c, 3:6] = bend.bending_sensitivity(sp.bending_bins, sp.bending_psd[c], dPb, bfit)
        exact[c] = True
    return np.nan_to_num(d, nan=0.0), exact

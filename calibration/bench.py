"""Bench forward model: predicted spectral features of flywheel-bench runs (BENCH.md sections 2-4).

The flywheel rim's lateral irregularity enters both tyre equations as the same slip velocity w(t), white
with one-sided PSD S_w = q V (BENCH.md section 2); the vibrometer reads v_m = z_m phi' plus white noise
of one-sided PSD N0 (section 3). For a stable run the predicted features are those of the *expected*
Welch estimate of the linear model's velocity PSD (section 4); for an unstable run, those of the
noise-free limit cycle.

Everything is vectorised over the runs of a calibration.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibration.gear import Gear
from calibration.model import IDX, ModelParameters, jacobian, model_parameters

#: The coefficients BENCH.md calibrates: Eq. (7) coefficient, total torsional damping C_theta + C_sh
#: [N m s/rad], lateral-bending damping [N m s/rad], disturbance level [m].
CALIBRATED = ("k_lambda", "c_theta", "C_phi", "q")
_PHI_DOT = 3
_TYRES = (4, 5)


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
    """

    strut_outer_length: np.ndarray
    speed: np.ndarray
    load: np.ndarray
    p_L: np.ndarray
    p_R: np.ndarray
    z_m: np.ndarray
    noise_psd: np.ndarray
    ids: tuple = field(default=())

    @property
    def size(self) -> int:
        """Number of runs."""
        return int(self.speed.shape[0])

    @classmethod
    def from_records(cls, gear: Gear, records: Sequence[Mapping[str, Any]]) -> BenchRuns:
        """Build from dicts with keys strut_outer_length, speed and optionally load, p_L, p_R, z_m, noise_psd, id.

        Missing values default to the gear's nominal load, its pressures, and its ``[bench]`` z_m and
        noise density (N0 = noise_asd^2, BENCH.md section 3).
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

        return cls(
            strut_outer_length=get("strut_outer_length", None), speed=get("speed", None),
            load=get("load", gear.params["load"]), p_L=get("p_L", gear.params["p_L"]),
            p_R=get("p_R", gear.params["p_R"]), z_m=get("z_m", bench.get("z_m")),
            noise_psd=get("noise_psd", n0), ids=tuple(r.get("id") for r in records))


def nominal_coefficients(gear: Gear, variant: str | None = None) -> dict[str, float]:
    """The gear file's values of theta (BENCH.md section 4): k_lambda (switch), c_theta = C_theta + c_sh C_sh,
    C_phi, and ``[bench] q`` when present.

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
    """Model overrides of a coefficient set (BENCH.md section 4): c_theta -> C_theta with C_sh = 0; q dropped
    (it is the disturbance level, not a model parameter); every other key passes through."""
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
    any other gear-file key; ``q`` is not a model parameter and is ignored here.
    """
    overrides = calibrated_overrides(theta)
    return model_parameters(gear, speed=runs.speed, load=runs.load, strut_outer_length=runs.strut_outer_length,
                            variant=variant, p_L=runs.p_L, p_R=runs.p_R, **overrides)


def velocity_response(params: ModelParameters, z_m: Any) -> tuple[np.ndarray, np.ndarray]:
    """Modal form of the transfer from the rim slip velocity w to v_m = z_m phi' (BENCH.md sections 2-4).

    H(s) = C (sI - A)^-1 B = sum_k r_k / (s - lambda_k), with B = (0, 0, 0, 0, 1, 1)^T and C = z_m e_phi_dot.

    Returns
    -------
    (lam, r) : tuple of numpy.ndarray
        Eigenvalues [1/s] and residues [m/s per m/s], each ``(N, 6)`` complex.
    """
    A = jacobian(params).reshape(-1, 6, 6)
    lam, vec = np.linalg.eig(A)
    vinv = np.linalg.inv(vec)
    cv = np.asarray(z_m, dtype=float).reshape(-1, 1) * vec[:, _PHI_DOT, :]
    vb = vinv[:, :, _TYRES[0]] + vinv[:, :, _TYRES[1]]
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


@dataclass(frozen=True)
class PredictedFeatures:
    """Predicted features of N runs (BENCH.md sections 4-5), arrays of shape (N,).

    Attributes
    ----------
    frequency_hz : numpy.ndarray
        f_d [Hz].
    amplitude : numpy.ndarray
        A_d [m/s] (band RMS).
    zeta : numpy.ndarray
        zeta_d [-], NaN where unresolved.
    resolved : numpy.ndarray
        bool, the predicted peak is resolved.
    stable : numpy.ndarray
        bool, the linearisation is stable (the expected-Welch branch was used).
    max_real : numpy.ndarray
        Largest real part of the eigenvalues [1/s].
    flags : tuple
        Feature flags per run.
    fit_states : tuple
        The peak fit of each run (:class:`calibration.spectrum.PeakFit` or None), to warm-start the next
        evaluation of a nearby parameter set.
    """

    frequency_hz: np.ndarray
    amplitude: np.ndarray
    zeta: np.ndarray
    resolved: np.ndarray
    stable: np.ndarray
    max_real: np.ndarray
    flags: tuple
    fit_states: tuple = ()


def _welch_bins() -> np.ndarray:
    from calibration.spectrum import F_MAX, SEGMENT_DURATION

    df = 1.0 / SEGMENT_DURATION
    return df * np.arange(1, int(round(F_MAX / df)) + 1)


def limit_cycle_psd(q_row: np.ndarray, z_m: float, noise_psd: float) -> tuple[np.ndarray, np.ndarray]:
    """Welch PSD of the noise-free limit cycle of one unstable run (BENCH.md section 4, unstable branch).

    ETD2 at h = 0.2 ms from x0 = (0, 0, 0, 0, 1 mm, 1 mm); 30 s discarded; the next 40 s of z_m phi'
    resampled 5 kHz -> 1 kHz; Welch PSD with the section 5.1 settings (7 segments), plus N0 in every bin.

    Returns
    -------
    (f, P) : tuple of numpy.ndarray
        Bins [Hz] and PSD [(m/s)^2/Hz].
    """
    from scipy.signal import resample_poly

    from calibration.simulate import ETD2Integrator
    from calibration.spectrum import welch_psd

    lc = LIMIT_CYCLE
    h = lc["step"]
    integ = ETD2Integrator(q_row, lc["x0"], h)
    C = np.zeros((1, 6))
    C[0, _PHI_DOT] = z_m
    integ.advance(int(round(lc["discard"] / h)), C, decimate=10**9)
    v = integ.advance(int(round(lc["keep"] / h)), C)[:, 0]
    if integ.stopped:
        raise FloatingPointError("the limit-cycle simulation diverged (no bounded limit cycle)")
    fs = 1.0 / h / lc["resample_down"]
    v = resample_poly(v, 1, lc["resample_down"])
    f, P = welch_psd(v, fs)
    return f, P + noise_psd


def predict_features(gear: Gear, runs: BenchRuns, theta: Mapping[str, Any], variant: str = "paper",
                     starts: Sequence[Any] | None = None) -> PredictedFeatures:
    """Predicted features of every run under coefficients ``theta`` (BENCH.md section 4).

    Stable runs: features of the expected Welch estimate of S_v (one batched linear evaluation for all
    stable runs). Unstable runs: features of the noise-free limit cycle. The feature code is
    :func:`calibration.spectrum.features_from_psd`, the same that measures records.

    Parameters
    ----------
    gear : Gear
        The bench gear.
    runs : BenchRuns
        N run conditions.
    theta : Mapping[str, Any]
        ``k_lambda``, ``c_theta`` [N m s/rad], ``C_phi`` [N m s/rad], ``q`` [m] and any other gear key;
        missing ones take the gear's nominal values.
    variant : str
        Model variant (BENCH.md uses ``paper``).
    starts : sequence, optional
        Per-run peak fits to warm-start the stable runs' feature extraction from (``fit_states`` of an
        evaluation at nearby parameters): about 3x faster, but the features can differ from the cold
        start's (the definition) by a few hundredths of their uncertainty, so the calibration does not
        use it.
    """
    from calibration.spectrum import expected_welch, expected_welch_grid, features_from_psd
    from calibration.stability import modes

    q = float(theta["q"]) if "q" in theta else gear.bench["q"]
    params = bench_parameters(gear, runs, theta, variant)
    max_real = modes(params).max_real.reshape(-1)
    stable = max_real < 0.0
    n = runs.size
    fd, ad, zd = np.full(n, np.nan), np.full(n, np.nan), np.full(n, np.nan)
    resolved = np.zeros(n, dtype=bool)
    flags: list[tuple[str, ...]] = [()] * n
    states: list[Any] = [None] * n
    bins = _welch_bins()
    idx = np.flatnonzero(stable)
    if idx.size:
        sub = ModelParameters(params.values[idx], (idx.size,), params.variant, params.gear)
        grid = expected_welch_grid(bins)
        S = velocity_psd(sub, runs.z_m[idx], q, grid, runs.noise_psd[idx])
        P = expected_welch(bins, S)
        for row, k in enumerate(idx):
            start = starts[k] if starts is not None else None
            fd[k], ad[k], zd[k], resolved[k], flags[k], states[k] = features_from_psd(bins, P[row], start=start)
    for k in np.flatnonzero(~stable):
        f, P = limit_cycle_psd(params.values[k], float(runs.z_m[k]), float(runs.noise_psd[k]))
        fd[k], ad[k], zd[k], resolved[k], flags[k], _ = features_from_psd(f, P)
    return PredictedFeatures(fd, ad, np.where(resolved, zd, np.nan), resolved, stable, max_real, tuple(flags),
                             tuple(states))

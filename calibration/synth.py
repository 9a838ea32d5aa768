"""Synthetic flywheel-bench records with a known truth: the generator of BENCH.md section 7.

A record is the vibrometer velocity v = z_m phi' + n of the bench gear (BENCH.md section 3) under the rim
disturbance w of BENCH.md section 2, simulated with the nonlinear model (variant ``paper``) by the ETD2
integrator of :mod:`calibration.simulate` at h = 0.2 ms with the exactly discretised process noise.

Steps (BENCH.md section 7):

1. Parameters from the gear, the run (L1, V, F_z, p) and the truth theta = (k_lambda, c_theta, C_phi, q),
   with c_theta entering as C_theta = c_theta, C_sh = 0 (BENCH.md section 4); A = the analytic Jacobian at
   straight rolling; S_w = q V.
2. Start: linearly stable -> x0 ~ N(0, Sigma_inf), A Sigma + Sigma A^T + (S_w/2) B B^T = 0 (sampled via
   ``eigh``), 2 s pre-roll; unstable -> x0 = (0, 0, 0, 0, 1e-3 m, 1e-3 m), 30 s pre-roll. 0.5 s post-roll.
3. ETD2 with xi_k ~ N(0, Q_d) (Van Loan), drawn as L z with L L^T = Q_d.
4. v_k = z_m phi'_k at every step; ``resample_poly`` 5 kHz -> fs (up/down = fs/5000 reduced); pre- and
   post-roll cut, exactly round(T fs) samples kept.
5. Measurement noise sigma_n N(0, 1) i.i.d., sigma_n = noise_asd sqrt(fs/2).
6. ``numpy.random.default_rng(seed)``, drawn in this order: x0 (6 normals, stable start only), then the
   process noise in chunks of 100,000 steps (an (n, 6) standard-normal array per chunk), then the
   measurement noise (round(T fs) normals).

The integration has N = round((pre + T + post) / h) steps and N + 1 states x_0 ... x_N (v_0 ... v_N).

7. Artefacts (optional, BENCH.md section 11, :mod:`calibration.artefacts`): rotation orders forced through
   the linear model, mains, offset, drift and drop-outs are added at fs after step 5, from the artefacts'
   own generators, so the record without them (the clean twin) is the same noise path, sample for sample.
   :func:`synth_run` with ``simultaneous=False`` simulates every channel on its own noise path (a scanning
   vibrometer measures one point after another).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from fractions import Fraction
from typing import Any

import numpy as np
import scipy.signal

from calibration import bench
from calibration.artefacts import Artefacts, apply_artefacts
from calibration.bench import BenchRuns
from calibration.errors import ConditionError
from calibration.gear import Gear, load_gear
from calibration.linearise import lyapunov_covariance
from calibration.model import DISTURBANCE_INPUT, IDX, ModelParameters, jacobian_point
from calibration.simulate import ETD2Integrator, process_noise_covariance, psd_factor

#: Generator version, written to every record's metadata and to the bundled manifest.
GENERATOR_VERSION = "1.0"
#: Integration step of the generator, h = 0.2 ms (5 kHz) [s], BENCH.md section 7 step 3.
GENERATOR_STEP = 2.0e-4
#: Integration rate 1/h [Hz].
GENERATOR_RATE = 5000
#: Pre-roll of a linearly stable condition (stationary start) [s].
PRE_ROLL_STABLE = 2.0
#: Pre-roll of an unstable condition (deterministic start, limit cycle) [s].
PRE_ROLL_UNSTABLE = 30.0
#: Post-roll against resampler edge effects [s].
POST_ROLL = 0.5
#: Process noise is drawn in chunks of this many steps (BENCH.md section 7 step 6).
NOISE_CHUNK = 100_000
#: Deterministic start of an unstable condition [rad, rad/s, rad, rad/s, m, m] (BENCH.md section 4).
UNSTABLE_X0: tuple[float, ...] = (0.0, 0.0, 0.0, 0.0, 1.0e-3, 1.0e-3)
#: Distance of the hypothetical torsion-channel spot from the steering axis [m] (BENCH.md section 9.3).
TORSION_RADIUS = 0.05


@dataclass(frozen=True)
class Truth:
    """The calibrated parameter set theta of BENCH.md section 4 (the "truth" of a synthetic record).

    Attributes
    ----------
    k_lambda : float
        Lateral force coefficient of Eq. (7) [-].
    c_theta : float
        Torsional damping C_theta + C_sh [N m s/rad]; enters as C_theta = c_theta, C_sh = 0.
    C_phi : float
        Lateral bending damping [N m s/rad].
    q : float
        Disturbance level, S_w = q V [m] (BENCH.md section 2).
    """

    k_lambda: float
    c_theta: float
    C_phi: float
    q: float

    def as_dict(self) -> dict[str, float]:
        """``{"k_lambda": ..., "c_theta": ..., "C_phi": ..., "q": ...}``."""
        return {k: float(v) for k, v in asdict(self).items()}


def nominal_truth(gear: Gear) -> Truth:
    """The gear file's values of theta: k_lambda (switch), C_theta + C_sh, C_phi and ``[bench] q``.

    c_theta = C_theta + C_sh is rounded to 12 significant digits, so that 0.2 + 0.1 is the spec's 0.30
    (BENCH.md section 1.1) rather than 0.30000000000000004.
    """
    if "q" not in gear.bench:
        raise ConditionError(f"gear {gear.name!r} has no [bench] q; give the truth explicitly")
    c = bench.nominal_coefficients(gear, "paper")
    return Truth(c["k_lambda"], c["c_theta"], c["C_phi"], c["q"])


def _truth(gear: Gear, truth: Truth | dict | None) -> Truth:
    """``truth`` as a :class:`Truth`; a dict's missing keys come from :func:`nominal_truth`."""
    if isinstance(truth, Truth):
        return truth
    keys = ("k_lambda", "c_theta", "C_phi", "q")
    given = {} if truth is None else dict(truth)
    unknown = set(given) - set(keys)
    if unknown:
        raise ConditionError(f"truth: unknown keys {sorted(unknown)}; expected {', '.join(keys)}")
    merged = {} if set(given) == set(keys) else nominal_truth(gear).as_dict()
    merged.update({k: float(v) for k, v in given.items()})
    for k, v in merged.items():
        ok = math.isfinite(v) and (v > 0 or (v == 0 and k in ("c_theta", "C_phi")))
        if not ok:
            raise ConditionError(f"truth {k} = {v}: expected a positive number")
    return Truth(**merged)


def condition_parameters(gear: Gear, strut_outer_length: float, speed: float, *, load: float | None = None,
                         p: float | tuple[float, float] = 1.0, truth: Truth | dict | None = None) -> ModelParameters:
    """Model parameters of one bench condition (BENCH.md section 4), variant ``paper``.

    Parameters
    ----------
    gear : Gear
        The bench gear.
    strut_outer_length : float
        L1 [m].
    speed : float
        Flywheel surface speed V [m/s].
    load : float, optional
        Total bench load F_z [N]; default the gear's.
    p : float or (float, float)
        Tyre pressure ratio(s) p_L, p_R [-].
    truth : Truth or dict, optional
        theta; default :func:`nominal_truth` (missing keys of a dict are filled from it).
    """
    th = _truth(gear, truth)
    p_l, p_r = (float(p), float(p)) if np.isscalar(p) else (float(p[0]), float(p[1]))
    runs = BenchRuns.from_records(gear, [{"strut_outer_length": strut_outer_length, "speed": speed, "load": load,
                                          "p_L": p_l, "p_R": p_r, "z_m": 1.0}])
    one = bench.bench_parameters(gear, runs, th.as_dict(), "paper")
    return ModelParameters(one.values, (), one.variant, one.gear)


def _rates(fs: float) -> tuple[int, int]:
    if not (math.isfinite(fs) and fs > 0 and float(fs).is_integer()):
        raise ConditionError(f"fs = {fs}: expected a positive integer sampling rate [Hz] (BENCH.md section 6)")
    r = Fraction(int(fs), GENERATOR_RATE)
    return r.numerator, r.denominator


def _simulate_outputs(g: Gear, strut_outer_length: float, speed: float, load: float | None,
                      p: float | tuple[float, float], rate: float, duration: float,
                      seed: int | np.random.SeedSequence, th: Truth,
                      C: np.ndarray) -> tuple[np.ndarray, np.random.Generator, dict[str, Any]]:
    """One noise path of the nonlinear model observed through the rows of C, resampled to ``rate``
    (BENCH.md section 7 steps 1-4); returns (round(T fs), m) outputs, the generator (for the measurement
    noise) and the run description (with the Jacobian ``A`` at straight rolling)."""
    up, down = _rates(rate)
    params = condition_parameters(g, strut_outer_length, speed, load=load, p=p, truth=th)
    q = params.values[0]
    A = np.empty((6, 6))
    jacobian_point(q, A)
    max_re = float(np.max(np.linalg.eigvals(A).real))
    stable = max_re < 0.0
    V = float(q[IDX["V"]])
    intensity = 0.5 * th.q * V                      # two-sided, S_w / 2
    rng = np.random.default_rng(seed)
    if stable:
        x0 = psd_factor(lyapunov_covariance(A, intensity)) @ rng.standard_normal(6)
        pre = PRE_ROLL_STABLE
    else:
        x0 = np.array(UNSTABLE_X0)
        pre = PRE_ROLL_UNSTABLE
    h = GENERATOR_STEP
    n_steps = int(round((pre + duration + POST_ROLL) / h))
    L = psd_factor(process_noise_covariance(A, DISTURBANCE_INPUT, intensity, h))
    m = C.shape[0]
    integ = ETD2Integrator(q, x0, h)
    v = np.empty((n_steps + 1, m))
    for start in range(0, n_steps, NOISE_CHUNK):
        n = min(NOISE_CHUNK, n_steps - start)
        xi = rng.standard_normal((n, 6)) @ L.T
        out = integ.advance(n, C, noise=xi, bound=1e6)
        if integ.stopped:
            raise ConditionError(f"synth_record: the simulation diverged at t = {integ.k * h:.3f} s "
                                 f"(L1 = {strut_outer_length} m, V = {speed} m/s)")
        v[start:start + n] = out
    v[n_steps] = C @ integ.x
    i0 = int(round(pre * rate))
    n_out = int(round(duration * rate))
    y = np.empty((n_out, m))
    for j in range(m):
        yj = scipy.signal.resample_poly(v[:, j], up, down)
        if i0 + n_out > yj.size:
            raise ConditionError("synth_record: resampled record shorter than expected")  # pragma: no cover
        y[:, j] = yj[i0:i0 + n_out]
    info = {"q": q, "V": V, "stable": stable, "max_re": max_re, "pre": pre, "h": h, "up": up, "down": down,
            "n_out": n_out, "A": A}
    return y, rng, info


def _meta(g: Gear, strut_outer_length: float, info: dict[str, Any], rate: float, duration: float, seed: int,
          th: Truth, asd: float, sigma_n: float) -> dict[str, Any]:
    q = info["q"]
    return {
        "gear": g.name, "variant": "paper",
        "strut_outer_length": float(strut_outer_length), "speed": info["V"], "load": float(q[IDX["F_z"]]),
        "p_L": float(q[IDX["p_L"]]), "p_R": float(q[IDX["p_R"]]),
        "fs": rate, "duration": float(duration), "n_samples": info["n_out"],
        "quantity": "velocity", "unit": "m/s", "seed": int(seed),
        "truth": th.as_dict(), "noise_asd": asd, "noise_rms": sigma_n,
        "linearly_stable": info["stable"], "max_real_eigenvalue": info["max_re"],
        "start": "stationary" if info["stable"] else "deterministic", "pre_roll": info["pre"],
        "post_roll": POST_ROLL,
        "generator": {"module": __name__, "version": GENERATOR_VERSION, "integrator": "ETD2, h = 0.2 ms",
                      "step": info["h"], "noise_chunk": NOISE_CHUNK,
                      "resample": f"resample_poly(up={info['up']}, down={info['down']})"},
    }


def _checked_artefacts(artefacts: Artefacts | None) -> Artefacts | None:
    """``artefacts`` if it has an effect on, None if it is None or all off; anything else is an error."""
    if artefacts is None:
        return None
    if not isinstance(artefacts, Artefacts):
        raise ConditionError(f"artefacts = {artefacts!r}: expected calibration.artefacts.Artefacts or None")
    return artefacts if artefacts.active else None


def _add_artefacts(y: np.ndarray, art: Artefacts, info: dict[str, Any], C: np.ndarray, rate: float,
                   sigma_n: float, seed: int, starts: np.ndarray, separate: bool, meta: dict[str, Any]) -> None:
    """Apply ``art`` to ``y`` (n, m) in place and store its description (and the tacho) in ``meta``."""
    q = info["q"]
    art_seed = int(seed) if art.seed is None else art.seed
    description, tacho = apply_artefacts(y, art, A=info["A"], C=C, V=info["V"], R=float(q[IDX["R"]]), fs=rate,
                                         noise_rms=sigma_n, seed=art_seed, starts=starts,
                                         separate_records=separate)
    meta["artefacts"] = description
    if tacho is not None:
        meta["tacho"] = tacho


def synth_record(gear: Gear | str, strut_outer_length: float, speed: float, *, load: float | None = None,
                 p: float | tuple[float, float] = 1.0, z_m: float | None = None, fs: float | None = None,
                 duration: float = 60.0, seed: int = 0, truth: Truth | dict | None = None,
                 noise_asd: float | None = None, channel: str = "lateral",
                 artefacts: Artefacts | None = None) -> tuple[np.ndarray, dict[str, Any]]:
    """One synthetic bench record (BENCH.md section 7), in m/s, with its metadata.

    With ``artefacts`` (BENCH.md section 11, :mod:`calibration.artefacts`) the record gets rotation orders,
    mains, offset, drift and drop-outs on top of the ideal record; the same call without them (the clean
    twin) has the same noise path and measurement noise, sample for sample. None or all effects off gives
    exactly the ideal record and metadata.

    Parameters
    ----------
    gear : Gear or str
        The bench gear (``bench-uav``) or its name.
    strut_outer_length : float
        L1 [m].
    speed : float
        Flywheel speed V [m/s].
    load : float, optional
        Total bench load F_z [N]; default the gear's.
    p : float or (float, float)
        Tyre pressure ratio(s) [-].
    z_m : float, optional
        Laser-spot distance below the clamp [m]; default ``[bench] z_m``.
    fs : float, optional
        Sampling rate, an integer [Hz]; default ``[bench] fs``.
    duration : float
        Record length T [s] (after the pre-roll).
    seed : int
        Seed of ``numpy.random.default_rng``.
    truth : Truth or dict, optional
        theta = (k_lambda, c_theta, C_phi, q); default :func:`nominal_truth`.
    noise_asd : float, optional
        Vibrometer noise density [m/s/sqrt(Hz)]; default ``[bench] noise_asd``.
    channel : str
        ``"lateral"``: v = z_m phi' (BENCH.md section 3). ``"torsion"``: v = r theta' with r =
        :data:`TORSION_RADIUS`, the hypothetical second spot of BENCH.md section 9.3, on the same noise
        path for the same seed.
    artefacts : Artefacts, optional
        The bench and vibrometer artefacts to add; default none.

    Returns
    -------
    samples : numpy.ndarray
        (round(T fs),) float64 velocity [m/s], sample j at t = j / fs.
    metadata : dict
        The run and generator description (SI units). With artefacts also ``artefacts`` (as
        :func:`synth_run`, one channel) and, with a tacho, ``tacho``: the (round(T fs),) tacho record [V].
    """
    g = load_gear(gear) if isinstance(gear, str) else gear
    bench = g.bench
    z = float(bench.get("z_m", math.nan) if z_m is None else z_m)
    rate = float(bench.get("fs", math.nan) if fs is None else fs)
    asd = float(bench.get("noise_asd", 0.0) if noise_asd is None else noise_asd)
    if not (math.isfinite(z) and z > 0):
        raise ConditionError(f"z_m = {z}: expected the laser-spot distance below the clamp > 0 m")
    if not (math.isfinite(duration) and duration > 0):
        raise ConditionError(f"duration = {duration}: expected a record length > 0 s")
    if channel not in ("lateral", "torsion"):
        raise ConditionError(f"channel = {channel!r}: expected 'lateral' or 'torsion'")
    if not asd >= 0:
        raise ConditionError(f"noise_asd = {asd}: expected >= 0 m/s/sqrt(Hz)")
    art = _checked_artefacts(artefacts)
    th = _truth(g, truth)
    C = np.zeros((1, 6))
    if channel == "lateral":
        C[0, 3] = z
    else:
        C[0, 1] = TORSION_RADIUS
    y, rng, info = _simulate_outputs(g, strut_outer_length, speed, load, p, rate, duration, seed, th, C)
    n_out = info["n_out"]
    samples = np.array(y[:, 0], dtype=np.float64)
    sigma_n = asd * math.sqrt(rate / 2.0)
    samples += sigma_n * rng.standard_normal(n_out)
    meta = _meta(g, strut_outer_length, info, rate, duration, seed, th, asd, sigma_n)
    meta["z_m"] = z if channel == "lateral" else None
    meta["channel"] = channel
    if art is not None:
        _add_artefacts(samples[:, None], art, info, C, rate, sigma_n, seed, np.zeros(1), False, meta)
    return samples, meta


def synth_run(gear: Gear | str, strut_outer_length: float, speed: float, *,
              channels: Sequence[tuple[str, float]] | None = None, load: float | None = None,
              p: float | tuple[float, float] = 1.0, fs: float | None = None, duration: float = 60.0,
              seed: int = 0, truth: Truth | dict | None = None,
              noise_asd: float | None = None, artefacts: Artefacts | None = None,
              simultaneous: bool = True) -> tuple[np.ndarray, dict[str, Any]]:
    """One synthetic multi-channel bench run (BENCH.md 7, 9.3, 11), simultaneous or scanned.

    ``simultaneous=True`` (a multi-channel system): ONE noise path seen by every channel. The nonlinear
    model is integrated once (steps 1-4 of :func:`synth_record`, same seed -> same path as
    :func:`synth_record`); each channel's output (z phi' for ``lateral``, r theta' for ``torsion``) is
    resampled to fs, and each gets its own, independent vibrometer noise sigma_n N(0, 1), drawn after the
    process noise in channel order.

    ``simultaneous=False`` (a scanning vibrometer, BENCH.md section 11.3): the channels are measured one
    after another, so each is its own stretch of time with its own noise path: channel j is simulated as
    :func:`synth_record` would with the generator seed ``numpy.random.SeedSequence(seed).spawn(m)[j]``
    (process noise, then its measurement noise), and starts at j T in scan time, where the rotation orders'
    phases, the mains phase and the speed wander continue.

    ``artefacts`` adds the effects of :class:`calibration.artefacts.Artefacts` to every channel, with its
    own transfer function for the rotation orders and its own drop-outs; the same call without them (the
    clean twin) has the same noise paths and measurement noise, sample for sample. None, or all effects
    off, with ``simultaneous=True`` gives exactly the ideal run and metadata.

    Parameters
    ----------
    gear : Gear or str
        The bench gear or its name.
    strut_outer_length : float
        L1 [m].
    speed : float
        Flywheel speed V [m/s].
    channels : sequence of (role, position), optional
        ``("lateral", z [m])`` and/or ``("torsion", r [m])``; default lateral at ``[bench] z_m`` and torsion
        at :data:`TORSION_RADIUS`.
    load : float, optional
        Total bench load F_z [N].
    p : float or (float, float)
        Tyre pressure ratio(s) [-].
    fs : float, optional
        Sampling rate, an integer [Hz]; default ``[bench] fs``.
    duration : float
        Record length T [s].
    seed : int
        Seed of ``numpy.random.default_rng``.
    truth : Truth or dict, optional
        theta; default :func:`nominal_truth`.
    noise_asd : float, optional
        Vibrometer noise density of every channel [m/s/sqrt(Hz)]; default ``[bench] noise_asd``.
    artefacts : Artefacts, optional
        The bench and vibrometer artefacts to add; default none.
    simultaneous : bool
        True: one noise path for all channels (default). False: one independent noise path per channel,
        measured one after another.

    Returns
    -------
    samples : numpy.ndarray
        (round(T fs), m) float64 velocities [m/s], one column per channel.
    metadata : dict
        As :func:`synth_record`, with ``channels``: [{"role", "position"}, ...] in column order.
        ``simultaneous=False`` adds ``simultaneous`` (False), ``channel_seeds`` (how each channel's
        generator is seeded) and ``channel_start``: each channel's start in scan time [s].
        With artefacts, ``artefacts`` is a dict:

        - ``lines``: every line added, a dict with ``source`` (``"rim k=3"``, ``"wheel k=1"``,
          ``"mains k=2"``), ``order`` k, ``wheel`` (``"left"``, ``"right"`` or None), ``frequency`` [Hz]
          (at the true mean speed), ``amplitude`` (per channel, column order) [m/s] and ``phase`` (per
          channel, at the channel's t = 0: the line is amplitude cos(2 pi f t + phase) without speed
          wander) [rad]; rotation orders also ``runout`` e_k [m], ``runout_phase`` phi_k [rad] and
          ``slip_velocity`` |W| = V_true k e_k / radius [m/s];
        - ``omitted``: lines at or above fs/2, left out;
        - ``dropouts``: [{"channel", "start" (sample), "length" (samples), "kind" ("burst" or "hold")}];
        - ``offset`` [m/s], ``drift`` [m/s per s], ``rim_radius`` [m], ``wheel_radius`` [m],
          ``mains_frequency`` [Hz], ``seed`` (of the artefacts' generators), ``parameters`` (the
          :class:`Artefacts` fields), ``record_start`` (per channel, scan time) [s];
        - ``speed``: ``stated`` V and ``true`` V (1 + bias) [m/s], ``bias`` and ``wander_rms`` [-],
          ``wander_components`` (frequency [Hz], relative amplitude [-], phase [rad] of each sinusoid) and
          ``wander_constant`` [-]: w(t) = sum amplitude sin(2 pi frequency t + phase) + constant, t in
          scan time [s];
        - ``tacho``: None or ``unit`` ("V"), ``level`` [V], ``pulse_width`` [s], ``noise_rms`` [V],
          ``revolution_frequency`` V_true / (2 pi R_fw) [Hz], ``revolutions`` (marks passed per record).

        With the tacho, ``tacho`` holds the record [V] at fs: shape (round(T fs),) when simultaneous,
        (round(T fs), m) (one record per channel, column order) when not.
    """
    g = load_gear(gear) if isinstance(gear, str) else gear
    bench_cfg = g.bench
    if channels is None:
        channels = (("lateral", float(bench_cfg.get("z_m", math.nan))), ("torsion", TORSION_RADIUS))
    channels = [(str(r), float(pos)) for r, pos in channels]
    if not channels:
        raise ConditionError("channels: expected at least one (role, position)")
    rate = float(bench_cfg.get("fs", math.nan) if fs is None else fs)
    asd = float(bench_cfg.get("noise_asd", 0.0) if noise_asd is None else noise_asd)
    if not (math.isfinite(duration) and duration > 0):
        raise ConditionError(f"duration = {duration}: expected a record length > 0 s")
    if not asd >= 0:
        raise ConditionError(f"noise_asd = {asd}: expected >= 0 m/s/sqrt(Hz)")
    C = np.zeros((len(channels), 6))
    L_strut = float(strut_outer_length) + float(g.params.get("L2", 0.0))
    for i, (role, pos) in enumerate(channels):
        if role == "lateral":
            if not (math.isfinite(pos) and 0.0 < pos <= L_strut):
                raise ConditionError(f"channel {i} (lateral): position = {pos} m lies outside the strut "
                                     f"(0 < z_m <= L1 + L2 = {L_strut:g} m)")
            C[i, 3] = pos
        elif role == "torsion":
            if not (math.isfinite(pos) and pos > 0.0):
                raise ConditionError(f"channel {i} (torsion): position = {pos} m: r must be > 0 "
                                     "(a spot on the steering axis sees no r theta')")
            C[i, 1] = pos
        else:
            raise ConditionError(f"channel {i}: role = {role!r}: expected 'lateral' or 'torsion'")
    art = _checked_artefacts(artefacts)
    th = _truth(g, truth)
    sigma_n = asd * math.sqrt(rate / 2.0)
    m = C.shape[0]
    if simultaneous:
        y, rng, info = _simulate_outputs(g, strut_outer_length, speed, load, p, rate, duration, seed, th, C)
        for i in range(m):
            y[:, i] += sigma_n * rng.standard_normal(info["n_out"])
    else:
        columns = []
        for i, child in enumerate(np.random.SeedSequence(int(seed)).spawn(m)):
            yi, rng, info = _simulate_outputs(g, strut_outer_length, speed, load, p, rate, duration, child, th,
                                              C[i:i + 1])
            columns.append(yi[:, 0] + sigma_n * rng.standard_normal(info["n_out"]))
        y = np.stack(columns, axis=1)
    meta = _meta(g, strut_outer_length, info, rate, duration, seed, th, asd, sigma_n)
    meta["channels"] = [{"role": r, "position": pos} for r, pos in channels]
    meta["z_m"] = next((pos for r, pos in channels if r == "lateral"), None)
    starts = np.zeros(m)
    if not simultaneous:
        starts = np.arange(m) * (info["n_out"] / rate)
        meta["simultaneous"] = False
        meta["channel_seeds"] = "numpy.random.default_rng(numpy.random.SeedSequence(seed).spawn(m)[j])"
        meta["channel_start"] = [float(x) for x in starts]
    if art is not None:
        _add_artefacts(y, art, info, C, rate, sigma_n, seed, starts, not simultaneous, meta)
    return y, meta

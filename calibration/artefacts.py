"""Artefacts of a real flywheel-bench record, for the synthetic generator (BENCH.md section 11).

:class:`Artefacts` describes what a real bench and vibrometer add to the ideal record of BENCH.md section 7;
every effect is a parameter and off by default. :func:`calibration.synth.synth_record` and
:func:`calibration.synth.synth_run` apply them, on the samples at fs, AFTER the resampling and the
measurement noise, in this order:

1. **Rotation orders** (BENCH.md section 11.1), forced through the linear model. The rim's lateral track
   y_r(psi) = sum_k e_k cos(k psi + phi_k) (psi the flywheel angle from the tacho mark, k = 1..n) gives the
   slip velocity w(t) = d y_r / dt = Re sum_k W_k e^{i k psi(t)}, W_k = i V (k / R_fw) e_k e^{i phi_k}, on both
   tyres (B = e5 + e6); each wheel's own runout gives the same with the wheel angle chi(t) = s(t) / R (R the
   tyre rolling radius of the gear, s the rolled distance) on its own tyre only (B = e5 left, e6 right), with
   its own phases. Each line adds Re{C (i omega I - A)^-1 B W e^{i k psi(t)}} to each channel (C the channel's
   output row, A the Jacobian at straight rolling, omega = k V / R_fw resp. k V / R the nominal line frequency).
   With speed wander the phase k psi(t) is the instantaneous one while the transfer function and the
   slip-velocity amplitude stay those of the mean speed: an approximation valid for a wander that is slow
   and small against the line's distance to the mode, which the bench's fraction of a percent is.
   Lines at or above fs/2 are left out (the acquisition's anti-aliasing filter) and listed as ``omitted``.
   The linear response is exact for a stable condition; for an unstable one (limit cycle) it is only the
   linearised forced response superposed on the cycle.
2. **Mains** pick-up: sum_h a_h cos(2 pi h f_mains t + phi_h), added to the vibrometer output.
3. **Offset and drift** of the decoder: offset + drift t (t from the record's start).
4. **Speckle drop-outs**: a Poisson process of the given rate; each drop-out replaces its samples either by
   burst noise (``dropout_level`` x the vibrometer noise RMS, zero-mean Gaussian) or by the last value before
   it (``hold``).

The flywheel's true speed is V (1 + ``tacho_speed_bias``) (1 + w(t)), with w a slow random wander of RMS
``speed_wander``; the model's own speed stays the stated V, so only the rotation orders and the tacho see
the bias and the wander. The tacho is a once-per-revolution pulse train on the same flywheel angle.

Random numbers: every effect draws from its own generator ``numpy.random.default_rng([seed, 0xA57, key,
...])`` (see :data:`SEED_KEYS`), never from the run's generator, so the clean twin (the same call without
artefacts) has the same noise path and measurement noise sample for sample, and switching one effect on
does not change another's realisation.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import Any

import numpy as np

from calibration.errors import ConditionError

__all__ = ["Artefacts", "ARTEFACT_SEED_TAG", "SEED_KEYS", "WANDER_COMPONENTS", "apply_artefacts"]

#: Second entropy word of the artefacts' generators: ``default_rng([seed, ARTEFACT_SEED_TAG, key, ...])``.
ARTEFACT_SEED_TAG = 0xA57
#: Third entropy word per effect (drop-outs and tacho noise add the record index as a fourth).
SEED_KEYS: dict[str, int] = {"rim": 1, "wheel": 2, "mains": 3, "dropouts": 4, "wander": 5, "tacho": 6}
#: Number of random sinusoids of the speed wander.
WANDER_COMPONENTS = 6
#: Block length of the phasor tables [samples].
_BLOCK = 1024
#: Input vectors of the rotation orders: both tyres (rim), left tyre, right tyre.
_B_RIM = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 1.0])
_B_LEFT = np.array([0.0, 0.0, 0.0, 0.0, 1.0, 0.0])
_B_RIGHT = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 1.0])


def _amplitudes(name: str, value: Any) -> tuple[float, ...]:
    try:
        out = tuple(float(v) for v in ((value,) if np.isscalar(value) else value))
    except (TypeError, ValueError):
        raise ConditionError(f"artefacts {name} = {value!r}: expected a sequence of amplitudes") from None
    if not all(math.isfinite(v) and v >= 0 for v in out):
        raise ConditionError(f"artefacts {name} = {value!r}: expected finite amplitudes >= 0")
    return out


def _number(name: str, value: Any, lo: float | None = None, hi: float | None = None, *,
            lo_open: bool = False) -> float:
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConditionError(f"artefacts {name} = {value!r}: expected a number") from None
    bad = not math.isfinite(v) or (lo is not None and (v <= lo if lo_open else v < lo)) or (hi is not None and v > hi)
    if bad:
        rng = f"{'(' if lo_open else '['}{lo}, {hi}]"
        raise ConditionError(f"artefacts {name} = {value!r}: expected a finite number in {rng}")
    return v



def _interval(name: str, value: Any, unit: str) -> tuple[float, float]:
    """``value`` as a finite interval (min, max) with 0 < min <= max [``unit``]; otherwise ConditionError."""
    try:
        lo, hi = (float(v) for v in value)
    except (TypeError, ValueError):
        raise ConditionError(f"artefacts {name} = {value!r}: expected (min, max) [{unit}]") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0.0 < lo <= hi):
        raise ConditionError(f"artefacts {name} = {value!r}: expected 0 < min <= max")
    return lo, hi

@dataclass(frozen=True)
class Artefacts:
    """The artefacts of a real bench record (BENCH.md section 11), every one off by default.

    Attributes
    ----------
    rim_radius : float or None
        Flywheel rim radius R_fw [m]; None: no rim orders and no tacho.
    rim_runout : tuple of float
        Lateral runout amplitudes e_k of the rim for the orders k = 1..n [m]; lines at k V / (2 pi R_fw) [Hz].
    wheel_runout : tuple of float
        Lateral runout amplitudes e_k of each wheel for the orders k = 1..n [m]; lines at k V / (2 pi R) [Hz],
        R the gear's tyre rolling radius; the left and the right wheel each with their own phases.
    mains_frequency : float
        Mains frequency, 50 or 60 [Hz].
    mains : tuple of float
        Amplitudes of the mains fundamental and its harmonics 2, 3, ... in the vibrometer output [m/s].
    offset : float
        Decoder DC offset [m/s].
    drift : float
        Decoder linear drift [m/s per s], offset + drift t with t from the record's start [s].
    dropout_rate : float
        Mean rate of speckle drop-outs [1/s] (a Poisson process).
    dropout_duration : (float, float)
        Range (min, max) of a drop-out's duration, drawn uniformly [s]; at least one sample.
    dropout_level : float
        RMS of a burst drop-out's noise as a multiple of the vibrometer noise RMS [-].
    dropout_hold_fraction : float
        Fraction of drop-outs that hold the last value instead of bursting [-].
    speed_wander : float
        RMS relative wander of the flywheel speed over the record (or the scan) [-], e.g. 0.002: the sum of
        :data:`WANDER_COMPONENTS` random sinusoids in ``speed_wander_band``, with its mean removed and scaled
        to exactly this RMS over the record's (or the scan's) time span in continuous time (on the samples
        to about 1e-6 relative).
    speed_wander_band : (float, float)
        Frequency range of the wander's sinusoids [Hz]; the default (0.1, 0.5) gives time scales of seconds.
    tacho : bool
        Produce a tacho reference record: one pulse per flywheel revolution (needs ``rim_radius``).
    tacho_speed_bias : float
        Relative difference of the true flywheel speed from the stated one [-]: the true mean speed is
        V (1 + bias) for the orders and the tacho, while the model and the metadata keep V.
    tacho_level : float
        Pulse height of the tacho [V] on a 0 V baseline.
    tacho_pulse_width : float
        Pulse width of the tacho [s] (at least one sample).
    tacho_noise : float
        RMS of the tacho's white noise [V].
    seed : int or None
        Seed of the artefacts' own generators; None: the run's seed.
    """

    rim_radius: float | None = None
    rim_runout: tuple[float, ...] = ()
    wheel_runout: tuple[float, ...] = ()
    mains_frequency: float = 50.0
    mains: tuple[float, ...] = ()
    offset: float = 0.0
    drift: float = 0.0
    dropout_rate: float = 0.0
    dropout_duration: tuple[float, float] = (1.0e-3, 1.0e-2)
    dropout_level: float = 30.0
    dropout_hold_fraction: float = 0.5
    speed_wander: float = 0.0
    speed_wander_band: tuple[float, float] = (0.1, 0.5)
    tacho: bool = False
    tacho_speed_bias: float = 0.0
    tacho_level: float = 5.0
    tacho_pulse_width: float = 1.0e-3
    tacho_noise: float = 0.01
    seed: int | None = field(default=None)

    def __post_init__(self) -> None:
        """Validate and normalise the fields (tuples of floats); a bad value raises ConditionError."""
        s = object.__setattr__
        if self.rim_radius is not None:
            s(self, "rim_radius", _number("rim_radius", self.rim_radius, 0.0, None, lo_open=True))
        for name in ("rim_runout", "wheel_runout", "mains"):
            s(self, name, _amplitudes(name, getattr(self, name)))
        if any(self.rim_runout) and self.rim_radius is None:
            raise ConditionError("artefacts rim_runout needs rim_radius (the flywheel rim radius R_fw [m])")
        if self.tacho and self.rim_radius is None:
            raise ConditionError("artefacts tacho needs rim_radius (one pulse per flywheel revolution)")
        s(self, "mains_frequency", _number("mains_frequency", self.mains_frequency, 0.0, None, lo_open=True))
        s(self, "offset", _number("offset", self.offset))
        s(self, "drift", _number("drift", self.drift))
        s(self, "dropout_rate", _number("dropout_rate", self.dropout_rate, 0.0))
        s(self, "dropout_duration", _interval("dropout_duration", self.dropout_duration, "s"))
        s(self, "dropout_level", _number("dropout_level", self.dropout_level, 0.0))
        s(self, "dropout_hold_fraction", _number("dropout_hold_fraction", self.dropout_hold_fraction, 0.0, 1.0))
        s(self, "speed_wander", _number("speed_wander", self.speed_wander, 0.0, 0.1))
        s(self, "speed_wander_band", _interval("speed_wander_band", self.speed_wander_band, "Hz"))
        s(self, "tacho", bool(self.tacho))
        s(self, "tacho_speed_bias", _number("tacho_speed_bias", self.tacho_speed_bias, -0.5, 0.5))
        s(self, "tacho_level", _number("tacho_level", self.tacho_level))
        s(self, "tacho_pulse_width", _number("tacho_pulse_width", self.tacho_pulse_width, 0.0, None, lo_open=True))
        s(self, "tacho_noise", _number("tacho_noise", self.tacho_noise, 0.0))
        if self.seed is not None:
            if isinstance(self.seed, bool) or not isinstance(self.seed, int | np.integer) or self.seed < 0:
                raise ConditionError(f"artefacts seed = {self.seed!r}: expected an integer >= 0 or None")
            s(self, "seed", int(self.seed))

    @property
    def active(self) -> bool:
        """True if any effect is on (a line, offset, drift, drop-outs, the tacho, a speed bias or wander)."""
        return bool(any(self.rim_runout) or any(self.wheel_runout) or any(self.mains) or self.offset
                    or self.drift or self.dropout_rate > 0 or self.tacho or self.tacho_speed_bias
                    or self.speed_wander)

    def as_dict(self) -> dict[str, Any]:
        """The fields as a JSON-ready dict (tuples as lists)."""
        return {k: (list(v) if isinstance(v, tuple) else v) for k, v in asdict(self).items()}


# ============================================================================ application (synth)

def _rng(seed: int, effect: str, *index: int) -> np.random.Generator:
    return np.random.default_rng([int(seed), ARTEFACT_SEED_TAG, SEED_KEYS[effect], *index])


def _phasor(omega: float, t0: float, n: int, fs: float) -> np.ndarray:
    """exp(i omega (t0 + j / fs)) for j = 0..n-1, by a coarse and a fine table (n / 1024 + 1024 exponentials)."""
    nb = -(-n // _BLOCK)
    coarse = np.exp(1j * omega * (t0 + np.arange(nb) * (_BLOCK / fs)))
    fine = np.exp(1j * omega * (np.arange(_BLOCK) / fs))
    return (coarse[:, None] * fine[None, :]).ravel()[:n]


def _mean_cos(w: np.ndarray, c: np.ndarray, T: float) -> np.ndarray:
    """(1/T) int_0^T cos(w t + c) dt, stable for w -> 0."""
    return np.sinc(w * T / (2.0 * np.pi)) * np.cos(w * T / 2.0 + c)


class _Kinematics:
    """Relative speed wander w(t) [-] and its integral I(t) = int_0^t w [s] of the flywheel, in scan time.

    The flywheel surface rolls s(t) = V_true (t + I(t)). w = sigma (u(t) - mu) / rho with
    u = sum_j a_j sin(2 pi f_j t + b_j); mu and rho are the mean and RMS of u over the span [0, T_span) in
    continuous time (closed form), so that w has mean 0 and RMS sigma there (on the samples to the
    discretisation's order 1/(fs T_span)), and the integral is analytic.
    """

    def __init__(self, art: Artefacts, span: float, seed: int) -> None:
        self.sigma = art.speed_wander
        self.components: list[dict[str, float]] = []
        self.constant = 0.0
        if self.sigma > 0:
            rng = _rng(seed, "wander")
            f = rng.uniform(*art.speed_wander_band, WANDER_COMPONENTS)
            b = rng.uniform(0.0, 2.0 * np.pi, WANDER_COMPONENTS)
            a = rng.standard_normal(WANDER_COMPONENTS)
            w = 2.0 * np.pi * f
            mu = float(np.sum(a * _mean_cos(w, b - np.pi / 2.0, span)))       # sin x = cos(x - pi/2)
            dw, sw = w[:, None] - w[None, :], w[:, None] + w[None, :]
            db, sb = b[:, None] - b[None, :], b[:, None] + b[None, :]
            m2 = 0.5 * float(a @ (_mean_cos(dw, db, span) - _mean_cos(sw, sb, span)) @ a)
            rho = math.sqrt(max(m2 - mu * mu, 0.0))
            self.w, self.b, self.scale = w, b, self.sigma / rho
            self.a = a
            self.constant = -mu * self.scale
            self.components = [{"frequency": float(fj), "amplitude": float(aj * self.scale), "phase": float(bj)}
                               for fj, aj, bj in zip(f, a, b, strict=True)]

    def evaluate(self, t0: float, n: int, fs: float) -> tuple[np.ndarray, np.ndarray]:
        """w and I at t0 + j / fs, j = 0..n-1 ([-], [s]); zeros without wander."""
        if self.sigma == 0:
            return np.zeros(n), np.zeros(n)
        wander = np.full(n, self.constant)
        integral = self.constant * (t0 + np.arange(n) / fs)
        for wj, bj, aj in zip(self.w, self.b, self.a, strict=True):
            e = _phasor(wj, t0, n, fs) * np.exp(1j * bj)                    # exp(i (w t + b))
            wander += aj * self.scale * e.imag
            integral += aj * self.scale / wj * (math.cos(bj) - e.real)
        return wander, integral


def _transfer(A: np.ndarray, C: np.ndarray, B: np.ndarray, omega: float) -> np.ndarray:
    """C (i omega I - A)^-1 B for every row of C, shape (m,)."""
    x = np.linalg.solve(1j * omega * np.eye(A.shape[0]) - A, B.astype(complex))
    return C @ x


def apply_artefacts(y: np.ndarray, art: Artefacts, *, A: np.ndarray, C: np.ndarray, V: float, R: float, fs: float,
                    noise_rms: float, seed: int, starts: np.ndarray, separate_records: bool
                    ) -> tuple[dict[str, Any], np.ndarray | None]:
    """Add the artefacts to the records ``y`` in place; return their description and the tacho [V].

    Parameters
    ----------
    y : numpy.ndarray
        (n, m) records at fs, one column per channel [m/s], modified in place.
    art : Artefacts
        The artefacts.
    A : numpy.ndarray
        (6, 6) Jacobian at straight rolling at the stated speed [1/s and mixed].
    C : numpy.ndarray
        (m, 6) output rows of the channels [m].
    V : float
        Stated flywheel speed [m/s].
    R : float
        Tyre rolling radius of the gear [m].
    fs : float
        Sampling rate [Hz].
    noise_rms : float
        Vibrometer noise RMS sigma_n [m/s].
    seed : int
        Seed of the artefacts' generators (the artefacts' own or the run's).
    starts : numpy.ndarray
        (m,) start time of each channel's record in scan time [s] (zeros: simultaneous channels).
    separate_records : bool
        True: each channel is its own stretch of time with its own tacho record ((n, m) tacho); False: one
        simultaneous record ((n,) tacho).

    Returns
    -------
    description : dict
        The ``artefacts`` metadata entry (see :func:`calibration.synth.synth_run`).
    tacho : numpy.ndarray or None
        The tacho record(s) [V], None without ``tacho``.
    """
    n, m = y.shape
    starts = np.asarray(starts, dtype=float)
    t = np.arange(n) / fs
    v_true = V * (1.0 + art.tacho_speed_bias)
    kin = _Kinematics(art, float(starts.max()) + n / fs, seed)
    lines: list[dict[str, Any]] = []
    omitted: list[dict[str, Any]] = []
    R_fw = art.rim_radius
    psi0 = 0.0
    if R_fw is not None:
        psi0 = float(_rng(seed, "rim").uniform(0.0, 2.0 * np.pi))         # flywheel angle at t = 0 from the mark

    # Rotation orders: (entry, angle rate Omega [rad/s], angle at t = 0 [rad], k, complex amplitudes (m,)).
    orders: list[tuple[dict[str, Any], float, float, int, np.ndarray]] = []

    def add_orders(runout: tuple[float, ...], radius: float, B: np.ndarray, angle0: float, phases: np.ndarray,
                   label: str, wheel: str | None) -> None:
        for k, (e_k, ph) in enumerate(zip(runout, phases, strict=True), start=1):
            if e_k == 0:
                continue
            omega = k * v_true / radius
            f_k = omega / (2.0 * np.pi)
            entry = {"source": f"{label} k={k}", "order": k, "wheel": wheel, "frequency": f_k, "runout": e_k,
                     "runout_phase": float(ph), "slip_velocity": v_true * k / radius * e_k}
            if f_k >= fs / 2.0:
                omitted.append(entry)
                continue
            W = 1j * v_true * (k / radius) * e_k * np.exp(1j * ph)
            HW = _transfer(A, C, B, omega) * W                              # (m,) complex channel amplitudes
            entry.update(amplitude=[float(a) for a in np.abs(HW)], phase=[])
            orders.append((entry, v_true / radius, angle0, k, HW))
            lines.append(entry)

    if R_fw is not None and art.rim_runout:
        ph = _rng(seed, "rim").uniform(0.0, 2.0 * np.pi, len(art.rim_runout) + 1)[1:]
        add_orders(art.rim_runout, R_fw, _B_RIM, psi0, ph, "rim", None)
    if art.wheel_runout:
        ph = _rng(seed, "wheel").uniform(0.0, 2.0 * np.pi, (2, len(art.wheel_runout)))
        add_orders(art.wheel_runout, R, _B_LEFT, 0.0, ph[0], "wheel", "left")
        add_orders(art.wheel_runout, R, _B_RIGHT, 0.0, ph[1], "wheel", "right")
    mains: list[tuple[dict[str, Any], float, float, float]] = []
    if art.mains:
        ph = _rng(seed, "mains").uniform(0.0, 2.0 * np.pi, len(art.mains))
        for h, (a_h, p_h) in enumerate(zip(art.mains, ph, strict=True), start=1):
            f_h = h * art.mains_frequency
            entry = {"source": f"mains k={h}", "order": h, "wheel": None, "frequency": f_h, "amplitude": [a_h] * m}
            if a_h == 0:
                continue
            if f_h >= fs / 2.0:
                omitted.append(entry)
                continue
            entry["phase"] = []
            mains.append((entry, f_h, a_h, float(p_h)))
            lines.append(entry)

    tacho_records = (m if separate_records else 1) if art.tacho else 0
    tacho = np.empty((n, tacho_records))
    width = max(art.tacho_pulse_width, 1.0 / fs)
    revolutions: list[int] = []
    for j in range(m):                                                    # one channel at a time: O(n) memory
        if orders or j < tacho_records:
            wander, integral = kin.evaluate(starts[j], n, fs)
        unit: dict[tuple[float, float], np.ndarray] = {}                  # exp(i angle(t)) per rotating part
        powers: dict[tuple[float, float], tuple[int, np.ndarray]] = {}
        for entry, rate, angle0, k, HW in orders:
            key = (rate, angle0)
            if key not in unit:
                z = np.exp(1j * angle0) * _phasor(rate, starts[j], n, fs)
                if kin.sigma > 0:
                    z *= np.exp(1j * rate * integral)
                unit[key] = z
                powers[key] = (1, z)
            kk, zk = powers[key]
            if kk > k:
                kk, zk = 1, unit[key]
            while kk < k:                                                 # exp(i k angle) by multiplication
                kk, zk = kk + 1, zk * unit[key]
            powers[key] = (kk, zk)
            line = HW[j] * zk
            y[:, j] += line.real
            entry["phase"].append(float(np.angle(line[0])))
        for entry, f_h, a_h, p_h in mains:
            z = a_h * np.exp(1j * p_h) * _phasor(2.0 * np.pi * f_h, starts[j], n, fs)
            y[:, j] += z.real
            entry["phase"].append(float(np.angle(z[0])))
        if j < tacho_records:
            rate = v_true / R_fw
            psi = psi0 + rate * (starts[j] + t + integral)
            since = np.mod(psi, 2.0 * np.pi) / (rate * (1.0 + wander))   # time since the last mark [s]
            tacho[:, j] = np.where(since < width, art.tacho_level, 0.0)
            tacho[:, j] += art.tacho_noise * _rng(seed, "tacho", j).standard_normal(n)
            revolutions.append(int(np.floor(psi[-1] / (2 * np.pi)) - np.floor(psi[0] / (2 * np.pi))))
    if art.offset or art.drift:
        y += (art.offset + art.drift * t)[:, None]

    dropouts: list[dict[str, Any]] = []
    if art.dropout_rate > 0:
        lo, hi = art.dropout_duration
        for j in range(m):
            rng = _rng(seed, "dropouts", j)
            count = int(rng.poisson(art.dropout_rate * n / fs))
            first = np.sort(rng.integers(1, n, count))                     # sample 0 is never in a drop-out
            lengths = np.maximum(1, np.rint(rng.uniform(lo, hi, count) * fs).astype(int))
            hold = rng.random(count) < art.dropout_hold_fraction
            for i0, ln, hd in zip(first, lengths, hold, strict=True):
                ln = int(min(ln, n - i0))
                if hd:
                    y[i0:i0 + ln, j] = y[i0 - 1, j]
                else:
                    y[i0:i0 + ln, j] = art.dropout_level * noise_rms * rng.standard_normal(ln)
                dropouts.append({"channel": j, "start": int(i0), "length": ln, "kind": "hold" if hd else "burst"})

    tacho_info = None
    if art.tacho:
        tacho_info = {"unit": "V", "level": art.tacho_level, "pulse_width": width, "noise_rms": art.tacho_noise,
                      "revolution_frequency": v_true / (2.0 * np.pi * R_fw), "revolutions": revolutions,
                      "records": "one per channel (column)" if separate_records else "one"}
    tacho_out = None if not art.tacho else (tacho if separate_records else tacho[:, 0])

    description = {
        "parameters": art.as_dict(), "seed": int(seed),
        "lines": lines, "omitted": omitted,
        "dropouts": dropouts, "offset": art.offset, "drift": art.drift,
        "rim_radius": R_fw, "wheel_radius": float(R), "mains_frequency": art.mains_frequency,
        "speed": {"stated": float(V), "true": v_true, "bias": art.tacho_speed_bias,
                  "wander_rms": art.speed_wander, "wander_components": kin.components,
                  "wander_constant": kin.constant},
        "record_start": [float(x) for x in starts],
        "tacho": tacho_info,
    }
    return description, tacho_out

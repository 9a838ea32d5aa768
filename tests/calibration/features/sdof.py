"""Synthetic records of known PSD for the feature tests (BENCH.md sections 4-6), compared with analytic truth.

- a linear SDOF oscillator driven by white noise, simulated by its exact discrete-time equivalent
  (zero-order-hold state transition and Van Loan noise covariance, run through ``scipy.signal.lfilter``),
  whose sampled-process PSD is known in closed form;
- Gaussian records synthesised in the frequency domain, whose displacement, velocity and acceleration are
  exact derivatives of one another.
"""

from __future__ import annotations

import numpy as np
import scipy.signal
from scipy.linalg import cholesky, expm


def sdof_discrete(fn, zeta, fs, qc=1.0):
    """Exact discretisation of y'' + 2 zeta w y' + w^2 y = n(t), E[n(t) n(s)] = qc delta(t - s).

    Returns lfilter coefficients (b_j, a) such that the sampled velocity is sum_j lfilter(b_j, a, z_j) for
    independent unit normal sequences z_0, z_1 (state noise L z with L L^T = Q_d).
    """
    w = 2.0 * np.pi * fn
    A = np.array([[0.0, 1.0], [-w * w, -2.0 * zeta * w]])
    h = 1.0 / fs
    F = np.zeros((4, 4))
    F[:2, :2] = -A
    F[:2, 2:] = np.array([[0.0, 0.0], [0.0, qc]])
    F[2:, 2:] = A.T
    E = expm(F * h)
    Phi = E[2:, 2:].T
    Qd = Phi @ E[:2, 2:]
    L = cholesky(0.5 * (Qd + Qd.T), lower=True)
    a = np.array([1.0, -np.trace(Phi), np.linalg.det(Phi)])
    # velocity = [0, 1] (zI - Phi)^-1 L z  ->  (L1j z + Phi10 L0j - Phi00 L1j) / (z^2 - tr z + det)
    bs = [np.array([0.0, L[1, j], Phi[1, 0] * L[0, j] - Phi[0, 0] * L[1, j]]) for j in range(2)]
    return bs, a


def simulate_sdof(fn, zeta, fs, duration, rng, qc=1.0, noise_sd=0.0):
    """Stationary sampled velocity of the SDOF oscillator [m/s], plus white measurement noise."""
    bs, a = sdof_discrete(fn, zeta, fs, qc)
    n_burn = int(30.0 / (zeta * 2.0 * np.pi * fn) * fs)  # transient decays by e^-30
    n = int(round(duration * fs))
    z = rng.standard_normal((2, n_burn + n))
    y = scipy.signal.lfilter(bs[0], a, z[0]) + scipy.signal.lfilter(bs[1], a, z[1])
    y = y[n_burn:]
    if noise_sd:
        y = y + noise_sd * rng.standard_normal(n)
    return y


def sdof_psd(f, fn, zeta, fs, qc=1.0, noise_sd=0.0):
    """Exact one-sided PSD of the sampled SDOF velocity (aliasing included) plus the noise [(m/s)^2/Hz]."""
    bs, a = sdof_discrete(fn, zeta, fs, qc)
    zi = np.exp(-2j * np.pi * np.asarray(f, dtype=float) / fs)
    den = a[0] + a[1] * zi + a[2] * zi * zi
    S = sum(np.abs((b[0] + b[1] * zi + b[2] * zi * zi) / den) ** 2 for b in bs)
    return 2.0 / fs * S + 2.0 * noise_sd ** 2 / fs


def sdof_psd_continuous(f, fn, zeta, qc=1.0):
    """One-sided velocity PSD of the continuous SDOF oscillator [(m/s)^2/Hz]."""
    w = 2.0 * np.pi * np.asarray(f, dtype=float)
    wn = 2.0 * np.pi * fn
    return 2.0 * qc * w * w / ((wn * wn - w * w) ** 2 + (2.0 * zeta * wn * w) ** 2)


def synthesise(velocity_psd, duration, fs, rng):
    """Periodic Gaussian record with the given velocity PSD: (displacement, velocity, acceleration)."""
    n = int(round(duration * fs))
    fk = np.arange(n // 2 + 1) * fs / n
    X = np.sqrt(velocity_psd(fk) * n * fs / 4.0) * (rng.standard_normal(fk.size) + 1j * rng.standard_normal(fk.size))
    X[0] = 0.0
    X[-1] = X[-1].real
    jw = 2j * np.pi * fk
    Xd = np.zeros_like(X)
    Xd[1:] = X[1:] / jw[1:]
    return np.fft.irfft(Xd, n), np.fft.irfft(X, n), np.fft.irfft(X * jw, n)


def band_integral(S, lo, hi, n=20001):
    x = np.linspace(lo, hi, n)
    return float(np.trapezoid(S(x), x))

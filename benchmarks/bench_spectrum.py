"""Timing of :func:`calibration.features.measure_features` on bench-like records (BENCH.md section 8.5).

Run: ``.venv/bin/python benchmarks/bench_spectrum.py [--repeat N] [--profile]``

The records are Gaussian, synthesised in the frequency domain from a bench-like velocity PSD: the 10 Hz
shimmy peak (zeta 0.036), the 178 Hz bending resonance carrying most of the power, and vibrometer noise
N0 = 1e-12 (m/s)^2/Hz (BENCH.md sections 1.3-1.4, 3). BENCH.md 8.5 reports 0.48 s for 60 s at 2 kHz and
1.4 s for 180 s at 25 kHz.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import scipy.signal

from calibration.features import measure_features


def bench_psd(f):
    """Bench-like one-sided velocity PSD [(m/s)^2/Hz] at f [Hz]."""
    f = np.asarray(f, dtype=float)

    def sdof(fn, zeta, peak):
        u = f / fn
        return peak * (2 * zeta) ** 2 * u * u / ((1 - u * u) ** 2 + (2 * zeta * u) ** 2)

    return sdof(10.4, 0.036, 1.6e-10) + sdof(178.0, 0.010, 2.0e-7) + 1e-12


def synthetic_record(duration, fs, seed):
    """A Gaussian record of ``duration`` [s] at ``fs`` [Hz] with PSD :func:`bench_psd` [m/s]."""
    n = int(round(duration * fs))
    rng = np.random.default_rng(seed)
    fk = np.arange(n // 2 + 1) * fs / n
    amp = np.sqrt(bench_psd(fk) * n * fs / 4.0)
    X = amp * (rng.standard_normal(fk.size) + 1j * rng.standard_normal(fk.size))
    X[0] = 0.0
    return np.fft.irfft(X, n)


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=3)
    parser.add_argument("--profile", action="store_true", help="profile with pyinstrument if installed")
    args = parser.parse_args()
    cases = [(60.0, 2000.0), (180.0, 25000.0)]
    records = {case: synthetic_record(*case, seed=1) for case in cases}
    measure_features(records[cases[0]], cases[0][1])  # warm-up (imports, caches)
    for (duration, fs), x in records.items():
        times = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            feats = measure_features(x, fs)
            times.append(time.perf_counter() - t0)
        print(f"{duration:5.0f} s at {fs / 1000:4.0f} kHz ({feats.n_segments} segments): best {min(times):.3f} s, "
              f"median {sorted(times)[len(times) // 2]:.3f} s; f_d = {feats.frequency_hz:.3f} +- "
              f"{feats.frequency_std:.3f} Hz, zeta_d = {feats.zeta:.4f} +- {feats.zeta_std:.4f}, flags {feats.flags}")
        nper = int(round(10.0 * fs))
        base = []
        for _ in range(args.repeat):
            t0 = time.perf_counter()
            scipy.signal.welch(x, fs, window="hann", nperseg=nper, noverlap=nper // 2, detrend="constant")
            base.append(time.perf_counter() - t0)
        print(f"      baseline scipy.signal.welch, same settings: best {min(base):.3f} s;  "
              f"ratio features/welch {min(times) / min(base):.1f} (features add the peak fit and the "
              f"{feats.n_segments}-replicate jackknife)")
        if args.profile:
            from pyinstrument import Profiler

            profiler = Profiler()
            profiler.start()
            measure_features(x, fs)
            profiler.stop()
            print(profiler.output_text(unicode=False, color=False))


if __name__ == "__main__":
    main()

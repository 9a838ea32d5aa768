"""Fixtures of the feature tests: a long record of a known oscillator."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.features import measure_features
from tests.calibration.features.sdof import simulate_sdof


@pytest.fixture(scope="package")
def sdof_record():
    """180 s of a 10 Hz, zeta = 0.02 oscillator at 250 Hz, with 5 % measurement noise (rms)."""
    fn, zeta, fs = 10.0, 0.02, 250.0
    rng = np.random.default_rng(20240601)
    y = simulate_sdof(fn, zeta, fs, 180.0, rng)
    noise_sd = 0.05 * float(np.std(y))
    y = y + noise_sd * rng.standard_normal(y.size)
    return {"y": y, "fn": fn, "zeta": zeta, "fs": fs, "noise_sd": noise_sd,
            "features": measure_features(y, fs)}

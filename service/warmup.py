"""Warm-up of a fresh server: compile (first start on a machine) or load (numba's cache) the compiled kernels of a
prediction in a background thread, so that the first user's prediction does not wait for them.

On a fresh install the first prediction took 11 s, of which 10 s were numba compiling the modal, Hopf, spectrum
and peak-fit kernels; with the cache on disk it takes about 1.4 s to load them. ``shimmylab serve`` starts
:func:`start_warm_up` before it begins serving; a request that arrives during the warm-up simply shares
numba's compile lock.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable

#: The bundled gear whose prediction exercises every kernel a prediction uses, and a stable condition inside its
#: envelope: L1 [m], V [m/s].
WARM_UP_GEAR = "bench-uav"
WARM_UP_CONDITION = (0.14, 10.0)


def warm_up(gear_name: str = WARM_UP_GEAR) -> float:
    """One prediction with bench features (modes, critical speeds, expected spectra, peak fits and their
    sensitivities) on ``gear_name``'s nominal coefficients at :data:`WARM_UP_CONDITION`; returns its time [s]."""
    import numpy as np

    from calibration.fit import CalibrationResult, ParameterEstimate, start_values
    from calibration.gear import load_gear
    from calibration.predict import Condition, predict

    t0 = time.perf_counter()
    gear = load_gear(gear_name)
    nominal = start_values(gear)
    names = ("k_lambda", "c_theta", "q")
    est = {n: ParameterEstimate(float(nominal[n]), 0.01 * float(nominal[n]), float(nominal[n]),
                                float(nominal[n]) / 10, float(nominal[n]) * 10, True) for n in names}
    cal = CalibrationResult(parameters=est, correlation={}, chisqr=math.nan, redchi=math.nan, aic=math.nan,
                            bic=math.nan, ndata=0, nvarys=len(names), nfev=0, success=True, message="warm-up",
                            residuals=[], warnings=[], identifiability={}, method="least_squares", variant="paper",
                            fixed={}, wall_time=0.0, covariance=(1e-4 * np.eye(len(names))).tolist())
    predict(gear, cal, Condition(*WARM_UP_CONDITION), features=True)
    return time.perf_counter() - t0


def start_warm_up(report: Callable[[str], None], gear_name: str = WARM_UP_GEAR) -> threading.Thread:
    """:func:`warm_up` on a daemon thread; ``report`` gets one line when it ends (its time, or why it failed: a
    failed warm-up only means that the first prediction compiles instead)."""

    def run() -> None:
        try:
            report(f"warm-up: prediction kernels ready in {warm_up(gear_name):.1f} s")
        except Exception as exc:  # noqa: BLE001 -- the server serves either way
            report(f"warm-up skipped ({type(exc).__name__}: {exc}); the first prediction compiles its kernels")

    thread = threading.Thread(target=run, name="shimmylab-warm-up", daemon=True)
    thread.start()
    return thread

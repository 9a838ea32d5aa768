"""The cases of the prediction reference (``tests/calibration/data/prediction_reference.json``): predictions,
critical speeds and a banded map whose numbers must not change when their code is made faster.

The stored values were computed by the code before the speed work (main at 653f899, after the limit cycles were
merged); regenerate them only for a deliberate change of results:
``PYTHONPATH=$PWD .venv/bin/python -m tests.calibration.prediction_cases OUT.json``.
"""

from __future__ import annotations

import json
import math
import sys
from typing import Any

import numpy as np

from calibration._numbers import plain
from calibration.fit import CalibrationResult, ParameterEstimate
from calibration.gear import load_gear
from calibration.hopf import critical_speeds
from calibration.map_band import boundary_band
from calibration.maps import stability_map
from calibration.predict import Condition, predict

#: ln k_lambda, ln c_theta, ln q: the spread of the synthetic calibration [-].
SIGMA = np.diag([0.20, 0.02, 0.30]) ** 2


def calibration(variant: str = "paper") -> CalibrationResult:
    """A synthetic calibration of the bench gear (k_lambda 1, c_theta 0.30 N m s/rad, q 1e-6 m, covariance)."""
    est = {n: ParameterEstimate(v, v * math.sqrt(SIGMA[i, i]), v, v / 10, v * 10, True)
           for i, (n, v) in enumerate((("k_lambda", 1.0), ("c_theta", 0.30), ("q", 1.0e-6)))}
    return CalibrationResult(parameters=est, correlation={}, chisqr=0.0, redchi=1.0, aic=0.0, bic=0.0, ndata=36,
                             nvarys=3, nfev=0, success=True, message="", residuals=[], warnings=[],
                             identifiability={}, method="least_squares", variant=variant, fixed={}, wall_time=0.0,
                             covariance=SIGMA.tolist())


#: name -> (kind, arguments)
CASES: dict[str, tuple[str, dict[str, Any]]] = {
    "two crossings 120 N": ("predict", {"cond": (0.125, 3.0, 120.0), "features": False}),
    "two crossings, samples": ("predict", {"cond": (0.125, 3.0, 120.0), "features": False,
                                           "uncertainty": "samples"}),
    "stable 70 N, 12 m/s, L1 0.111": ("predict", {"cond": (0.111, 12.0, 70.0), "features": False}),
    "70 N, 12 m/s, L1 0.169": ("predict", {"cond": (0.169, 12.0, 70.0), "features": False}),
    "150 N, 10 m/s, L1 0.14": ("predict", {"cond": (0.14, 10.0, 150.0), "features": False}),
    "250 N, 12 m/s, L1 0.13": ("predict", {"cond": (0.13, 12.0, 250.0), "features": False}),
    "200 N, 30 m/s, L1 0.2": ("predict", {"cond": (0.2, 30.0, 200.0), "features": False}),
    "physical variant 150 N": ("predict", {"cond": (0.125, 8.0, 150.0), "features": False,
                                           "variant": "physical"}),
    "features, stable 70 N": ("predict", {"cond": (0.125, 12.0, 70.0), "features": True}),
    "nominal paper-nlg": ("critical", {"gear": "paper-nlg", "range": (20.0, 320.0), "samples": 400,
                                       "strut_outer_length": 1.488, "load": 160000.0}),
    "nominal bench-uav": ("critical", {"gear": "bench-uav", "range": (3.0, 48.0), "samples": 400,
                                       "strut_outer_length": 0.15, "load": 150.0}),
    "banded map 150 N": ("map", {"nx": 17, "ny": 9, "samples": 8, "load": 150.0}),
}


def run_case(name: str) -> Any:
    """The outputs of case ``name`` as plain JSON values."""
    kind, a = CASES[name]
    if kind == "predict":
        L1, V, load = a["cond"]
        cal = calibration(a.get("variant", "paper"))
        return plain(predict(load_gear("bench-uav"), cal, Condition(L1, V, load), features=a["features"],
                              uncertainty=a.get("uncertainty", "linearised")))
    if kind == "critical":
        found = critical_speeds(load_gear(a["gear"]), a["range"], samples=a["samples"], lyapunov=False,
                                strut_outer_length=a["strut_outer_length"], load=a["load"])
        return plain([c.to_dict() for c in found])
    gear, cal = load_gear("bench-uav"), calibration()
    x, y = ("speed", 5.0, 20.0), ("strut_outer_length", 0.11, 0.17)
    from calibration.map_band import map_overrides

    smap = stability_map(gear, x, y, nx=a["nx"], ny=a["ny"], curves=True, variant=cal.variant, load=a["load"],
                         **map_overrides(cal.values(), x, y))
    band = boundary_band(gear, cal, x, y, nx=a["nx"], ny=a["ny"], n_samples=a["samples"], load=a["load"],
                         estimate=smap)  # as the API: the map at the calibrated values reused
    return plain({"map": smap.to_dict(), "band": band.to_dict()})


if __name__ == "__main__":
    json.dump({n: run_case(n) for n in CASES}, open(sys.argv[1], "w"), indent=0)

"""shimmylab's science library: the 4-DOF dual-wheel shimmy model, its bench forward model and calibration.

The public API, shown in ``docs/python.md`` (whose code blocks run as a test). SI units throughout
[m, m/s, N, Hz, s]; the equations are MODEL.md's (the model, sections 2-7) and BENCH.md's (the bench and its
features, sections 3-6).

Gears (MODEL.md section 2, the gear file)
    :func:`load_gear` (a bundled name or a TOML path), :func:`bundled_gears`, :class:`Gear`,
    :func:`envelope` (the condition ranges a gear file declares), :func:`check_condition`.
Modes and stability (MODEL.md section 7)
    :func:`model_parameters` (the model's parameters at a condition), :func:`modes` (eigenvalues, shimmy modes,
    damping ratios; :class:`Modes`), :func:`critical_speeds` (Hopf points along the speed; :class:`Crossing`),
    :func:`hopf_curves` (Hopf curves of a parameter plane; :class:`HopfDiagram`), :func:`stability_map`.
Features of a record (BENCH.md section 5)
    :func:`measure_features` (f_d, A_d, ζ_d with their uncertainties from a velocity record; :class:`Features`),
    :func:`synth_record` (a synthetic bench record of known truth, BENCH.md section 7).
Calibration on in-memory records (BENCH.md section 6)
    :class:`BenchRuns` (the runs' conditions, :meth:`BenchRuns.from_records`), :class:`MeasuredFeatures`
    (:meth:`MeasuredFeatures.from_features`), :func:`calibrate` (:class:`CalibrationResult`); predictions at a
    :class:`Condition` from a calibration are ``calibration.predict.predict`` (the module ``calibration.predict``
    owns the name ``predict`` of this package, so the function is not re-exported).
Errors
    :class:`ShimmyError`, the base of every domain error.

Modules (what each owns)
    ``parameters`` public names, units, aliases; ``errors`` typed exceptions; ``gear`` gear files, envelope,
    strut stiffness (Eqs. 19-20); ``tyre`` tyre relations (Eqs. 5, 7, 8, 11-18); ``model`` right-hand side,
    equilibrium, analytic Jacobian, the state layout and the disturbance input; ``stability`` modes; ``hopf``
    (a package: ``plane`` the parameter box, ``sweep`` critical values and speeds, ``defining`` the bordered
    Hopf system, ``curves`` continuation and double-Hopf points, ``grid`` the dense-grid reference) critical
    speeds, Hopf curves, double-Hopf points; ``lyapunov`` first Lyapunov coefficient; ``cycles`` limit-cycle
    branches by collocation, Floquet
    multipliers, folds; ``maps`` and ``map_band`` stability maps and the boundary's band; ``simulate``
    nonlinear time histories (ETD2); ``synth`` and ``artefacts`` synthetic bench records (BENCH.md sections 7
    and 11); ``features`` the model-free features of a record (BENCH.md sections 4, 5, 9.3, 11): the
    sub-package of ``welch`` (Welch estimate, expected Welch PSD), ``peak`` (the peak fit), ``main_peak``
    (f_d, A_d, zeta_d), ``bending`` (f_b, A_b, zeta_b), ``lines`` (rotation orders, mains lines, drift and
    drop-outs out of a record), ``channels`` (every channel of a run) and ``sensitivity`` (a fit's
    sensitivity to its data); ``bench`` the bench forward model; ``linearise`` statistical linearisation;
    ``fit`` calibration; ``predict`` predictions with uncertainty.
    ``fit_features`` the features a calibration fits (names, selection, the measurements) and ``fit_report``
    what it reports beside its estimates (residual rows, chi^2, identifiability, warnings), both re-exported by
    ``fit``; ``_numbers`` the NaN -> None rule of every JSON form.

The names are re-exports of the modules that define them (``calibration.gear``, ``calibration.stability``,
...), imported on first use: ``import calibration`` stays cheap (no numba compilation) until a name is used.
"""

from __future__ import annotations

import importlib
from typing import Any

#: Public name -> the module that defines it.
_EXPORTS: dict[str, str] = {
    "Gear": "calibration.gear", "load_gear": "calibration.gear", "bundled_gears": "calibration.gear",
    "envelope": "calibration.gear", "check_condition": "calibration.gear",
    "ModelParameters": "calibration.model", "model_parameters": "calibration.model",
    "Modes": "calibration.stability", "modes": "calibration.stability",
    "Crossing": "calibration.hopf", "critical_speeds": "calibration.hopf", "HopfDiagram": "calibration.hopf",
    "hopf_curves": "calibration.hopf",
    "StabilityMap": "calibration.maps", "stability_map": "calibration.maps",
    "Features": "calibration.features.main_peak", "measure_features": "calibration.features.main_peak",
    "synth_record": "calibration.synth",
    "BenchRuns": "calibration.bench",
    "MeasuredFeatures": "calibration.fit", "CalibrationResult": "calibration.fit", "calibrate": "calibration.fit",
    "Condition": "calibration.predict",
    "ShimmyError": "calibration.errors",
}

__all__ = sorted(_EXPORTS)


def __getattr__(name: str) -> Any:
    """The public name ``name``, imported from its module on first use."""
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module 'calibration' has no attribute {name!r}")
    value = getattr(importlib.import_module(module), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))

"""Tables of runs, calibrations, predictions and maps: one set of column definitions for the client's
``.to_frame()`` (:mod:`service.client`) and the REST exports (``format=csv`` / ``format=parquet``).

Each table is a tuple of :class:`Column` and a function that turns the API's JSON document (the
``model_dump(mode="json")`` of its response model, or the dict a route returns) into rows. The client builds a
pandas DataFrame from the rows (:func:`frame`); a route writes the same rows as CSV (:func:`csv_chunks`) or
Parquet (:func:`parquet_bytes`). So a column has one name, one unit and one value on both sides.

Units convention: SI units, written as a suffix of the column name -- ``speed_m_s`` [m/s], ``load_N`` [N],
``strut_outer_length_m`` [m], ``frequency_Hz`` [Hz], ``duration_s`` [s]; ``/`` and spaces become ``_``
(:func:`unit_suffix`). A column without a suffix is dimensionless (``zeta``, ``p_L``, ``damping_ratio``), a
count or an id, or text. A long table whose values have different units (a calibration's coefficients) has a
``unit`` column instead.

How the values are written (CSV cells, dtypes, formula-safe text, Parquet) is :mod:`service.table_formats`; its
names are importable from here too.
"""

from __future__ import annotations

import re
from collections.abc import Callable, Iterable, Iterator, Mapping
from typing import Any

from service.table_formats import (
    CSV_CHUNK_ROWS,
    FORMULA_PREFIXES,
    TABLE_MEDIA,
    USER_TEXT,
    Column,
    Kind,
    Row,
    csv_chunks,
    csv_text,
    frame,
    parquet_available,
    parquet_bytes,
    table_response,
)

__all__ = [
    "CALIBRATION_TABLES", "CHANNEL_COLUMNS", "COEFFICIENT_COLUMNS", "COVARIANCE_COLUMNS", "CSV_CHUNK_ROWS",
    "FORMULA_PREFIXES", "PREDICTION_COLUMNS", "RESIDUAL_COLUMNS", "RUN_COLUMNS", "TABLE_MEDIA", "USER_TEXT", "Column",
    "Kind", "Row", "channel_rows", "coefficient_rows", "covariance_rows", "csv_chunks", "csv_text", "cycle_columns",
    "cycle_rows", "frame", "map_columns", "map_rows", "parquet_available", "parquet_bytes", "prediction_rows",
    "residual_rows", "run_rows", "table_response", "unit_suffix", "with_unit",
]


def unit_suffix(unit: str | None) -> str:
    """The column-name suffix of an SI unit: ``m/s`` -> ``m_s``, ``N m s/rad`` -> ``N_m_s_rad``, ``m/s²`` ->
    ``m_s2``; empty for a dimensionless quantity (``-``, ``1`` or nothing)."""
    if unit is None or unit.strip() in ("", "-", "1"):
        return ""
    text = unit.replace("²", "2").replace("³", "3").replace("·", " ")
    return re.sub(r"[^0-9A-Za-z]+", "_", text).strip("_")


def with_unit(name: str, unit: str | None) -> str:
    """``name`` with the suffix of ``unit`` (:func:`unit_suffix`)."""
    suffix = unit_suffix(unit)
    return f"{name}_{suffix}" if suffix else name


def _path(*keys: str) -> Callable[[Row], Any]:
    """A getter of the nested value ``row[k0][k1]...`` (None where a level is missing or null)."""
    def get(row: Row) -> Any:
        value: Any = row
        for key in keys:
            if not isinstance(value, Mapping):
                return None
            value = value.get(key)
        return value
    return get


def _joined(*keys: str) -> Callable[[Row], Any]:
    """A getter of a list of text joined with ``;`` (None when empty)."""
    inner = _path(*keys)

    def get(row: Row) -> Any:
        value = inner(row)
        return ";".join(str(v) for v in value) if value else None
    return get


def _col(name: str, kind: Kind, *keys: str) -> Column:
    return Column(name, kind, _path(*(keys or (name,))))


# ----------------------------------------------------------------------------------------------- runs

#: Condition columns of a run (RunOut fields).
_CONDITION = (
    _col("run_id", "int"), _col("label", "str"), _col("gear", "str"), _col("gear_version", "int"),
    _col("strut_outer_length_m", "float", "strut_outer_length"), _col("speed_m_s", "float", "speed"),
    _col("load_N", "float", "load"), _col("p_L", "float"), _col("p_R", "float"),
)

#: One row per run: condition, record facts and the primary channel's features (``RunOut``).
RUN_COLUMNS: tuple[Column, ...] = (
    *_CONDITION,
    _col("z_m_m", "float", "z_m"), _col("quantity", "str"), _col("unit", "str"), _col("si_scale", "float"),
    _col("sampling_rate_Hz", "float", "sampling_rate"), _col("n_samples", "int"), _col("duration_s", "float",
                                                                                        "duration"),
    _col("start_time", "str"), _col("operator", "str"), _col("source_filename", "str"),
    _col("source_format", "str"), _col("source_sha256", "str"), _col("record_number", "int"),
    Column("n_channels", "int", lambda r: len(r.get("channels") or [])), _col("channel_rule", "str"),
    _col("excluded", "bool"),
    _col("feature_algorithm", "str", "features", "algorithm_version"),
    _col("frequency_Hz", "float", "features", "frequency_hz"),
    _col("frequency_std_Hz", "float", "features", "frequency_std"),
    _col("amplitude_m_s", "float", "features", "amplitude"),
    _col("amplitude_std_m_s", "float", "features", "amplitude_std"),
    _col("zeta", "float", "features", "zeta"), _col("zeta_std", "float", "features", "zeta_std"),
    _col("resolved", "bool", "features", "resolved"), _col("n_segments", "int", "features", "n_segments"),
    Column("flags", "str", _joined("flags")),
    _col("rim_radius_m", "float", "rim_radius"), _col("mains_frequency_Hz", "float", "mains_frequency"),
    _col("notes", "str"),
)

#: One row per channel of a run: the run's condition, the channel, its main and bending features.
CHANNEL_COLUMNS: tuple[Column, ...] = (
    *_CONDITION,
    _col("sampling_rate_Hz", "float", "sampling_rate"),
    _col("channel", "int", "ch", "number"), _col("role", "str", "ch", "role"),
    _col("position_m", "float", "ch", "position"), _col("primary", "bool", "ch", "primary"),
    _col("record", "int", "ch", "record"), _col("quantity", "str", "ch", "quantity"),
    _col("unit", "str", "ch", "unit"), _col("n_samples", "int", "ch", "n_samples"),
    _col("frequency_Hz", "float", "ch", "features", "main", "frequency_hz"),
    _col("frequency_std_Hz", "float", "ch", "features", "main", "frequency_std"),
    _col("amplitude_m_s", "float", "ch", "features", "main", "amplitude"),
    _col("amplitude_std_m_s", "float", "ch", "features", "main", "amplitude_std"),
    _col("zeta", "float", "ch", "features", "main", "zeta"),
    _col("zeta_std", "float", "ch", "features", "main", "zeta_std"),
    _col("resolved", "bool", "ch", "features", "main", "resolved"),
    _col("bending_available", "bool", "ch", "features", "bending", "available"),
    _col("bending_frequency_Hz", "float", "ch", "features", "bending", "frequency_hz"),
    _col("bending_frequency_std_Hz", "float", "ch", "features", "bending", "frequency_std"),
    _col("bending_amplitude_m_s", "float", "ch", "features", "bending", "amplitude"),
    _col("bending_amplitude_std_m_s", "float", "ch", "features", "bending", "amplitude_std"),
    _col("bending_zeta", "float", "ch", "features", "bending", "zeta"),
    _col("bending_zeta_std", "float", "ch", "features", "bending", "zeta_std"),
    Column("flags", "str", _joined("ch", "features", "flags")),
)


def run_rows(runs: Iterable[Row]) -> Iterator[Row]:
    """Rows of :data:`RUN_COLUMNS`: the runs themselves."""
    return iter(runs)


def channel_rows(runs: Iterable[Row]) -> Iterator[Row]:
    """Rows of :data:`CHANNEL_COLUMNS`: one per channel of each run (key ``ch`` the channel)."""
    for run in runs:
        for ch in run.get("channels") or []:
            yield {**run, "ch": ch}


# ------------------------------------------------------------------------------------------ calibrations

#: A calibration's coefficients: the fitted ones (value ± standard error) and the ones held fixed.
COEFFICIENT_COLUMNS: tuple[Column, ...] = (
    _col("calibration_id", "int"), _col("gear", "str"), _col("gear_version", "int"), _col("parameter", "str"),
    _col("value", "float"), _col("stderr", "float"), _col("unit", "str"), _col("varied", "bool"),
)

#: The covariance of the fitted coefficients, long: one row per pair (correlation [-]; covariance in the product
#: of the two parameters' units, cov_ij = rho_ij se_i se_j).
COVARIANCE_COLUMNS: tuple[Column, ...] = (
    _col("calibration_id", "int"), _col("parameter", "str"), _col("other", "str"), _col("correlation", "float"),
    _col("covariance", "float"),
)

#: A calibration's normalised residuals (model - measured) / sigma [-], long: one row per run, channel and feature.
RESIDUAL_COLUMNS: tuple[Column, ...] = (
    _col("calibration_id", "int"), _col("run_id", "int"), _col("strut_outer_length_m", "float"),
    _col("speed_m_s", "float"), _col("stable", "bool"), _col("channel", "str"), _col("role", "str"),
    _col("position_m", "float"), _col("feature", "str"), _col("residual", "float"),
)


def _parameter_unit(name: str) -> str:
    from calibration.parameters import parameter_unit

    try:
        return parameter_unit(name)
    except Exception:  # noqa: BLE001 -- a name the parameter tables do not know: no unit to state
        return "-"


def coefficient_rows(cal: Row) -> Iterator[Row]:
    """Rows of :data:`COEFFICIENT_COLUMNS` of a calibration (``CalibrationDetail``): fitted, then fixed."""
    head = {"calibration_id": cal.get("id"), "gear": cal.get("gear"), "gear_version": cal.get("gear_version")}
    for name, est in (cal.get("parameters") or {}).items():
        yield {**head, "parameter": name, "value": est.get("value"), "stderr": est.get("stderr"),
               "unit": _parameter_unit(name), "varied": True}
    for name, value in (cal.get("fixed") or {}).items():
        yield {**head, "parameter": name, "value": value, "stderr": None, "unit": _parameter_unit(name),
               "varied": False}


def covariance_rows(cal: Row) -> Iterator[Row]:
    """Rows of :data:`COVARIANCE_COLUMNS` of a calibration: every ordered pair of fitted parameters."""
    params = cal.get("parameters") or {}
    corr = cal.get("correlation") or {}
    for a in params:
        for b in params:
            rho = (corr.get(a) or {}).get(b)
            se_a, se_b = params[a].get("stderr"), params[b].get("stderr")
            cov = rho * se_a * se_b if None not in (rho, se_a, se_b) else None
            yield {"calibration_id": cal.get("id"), "parameter": a, "other": b, "correlation": rho,
                   "covariance": cov}


def residual_rows(cal: Row) -> Iterator[Row]:
    """Rows of :data:`RESIDUAL_COLUMNS` of a calibration: per run, each channel's residual of each feature (the
    legacy per-run ``frequency`` / ``amplitude`` / ``zeta`` as ``lateral.*`` where a run has no channel list)."""
    for res in cal.get("residuals") or []:
        head = {"calibration_id": cal.get("id"), "run_id": res.get("run"),
                "strut_outer_length_m": res.get("strut_outer_length"), "speed_m_s": res.get("speed"),
                "stable": res.get("stable")}
        channels = res.get("channels") or [{"channel": None, "role": "lateral", "position": None, "residuals": {
            f"lateral.{k}": res.get(k) for k in ("frequency", "amplitude", "zeta")}}]
        for ch in channels:
            for feature, value in (ch.get("residuals") or {}).items():
                yield {**head, "channel": ch.get("channel"), "role": ch.get("role"), "position_m": ch.get("position"),
                       "feature": feature, "residual": value}


#: The tables of a calibration by name (``table=`` of the export, ``Calibration.to_frame(table)``): columns, rows.
CALIBRATION_TABLES: dict[str, tuple[tuple[Column, ...], Callable[[Row], Iterator[Row]]]] = {
    "coefficients": (COEFFICIENT_COLUMNS, coefficient_rows),
    "covariance": (COVARIANCE_COLUMNS, covariance_rows),
    "residuals": (RESIDUAL_COLUMNS, residual_rows),
}


# ------------------------------------------------------------------------------------------- predictions


def _least_damped(label: str, key: str) -> Callable[[Row], Any]:
    """The ``key`` of the least-damped mode labelled ``label`` of a prediction."""
    def get(row: Row) -> Any:
        found = [m for m in row.get("modes") or [] if m.get("label") == label and m.get("damping_ratio") is not None]
        return min(found, key=lambda m: m["damping_ratio"]).get(key) if found else None
    return get


def _first_critical(key: str, index: int | None = None) -> Callable[[Row], Any]:
    """The ``key`` of the lowest critical speed of a prediction (``index`` into a list value)."""
    def get(row: Row) -> Any:
        crit = sorted(row.get("critical_speeds") or [], key=lambda c: c["speed"])
        if not crit:
            return None
        value = crit[0].get(key)
        return value[index] if index is not None and value is not None else value
    return get


#: One row per prediction (``PredictionOut``): condition, stability, the least-damped torsional and lateral modes,
#: the lowest critical speed of the searched range (every one is in the JSON) and the predicted bench features.
#: ``calibration_id`` is empty for a nominal prediction.
PREDICTION_COLUMNS: tuple[Column, ...] = (
    _col("calibration_id", "int"), _col("gear", "str"), _col("gear_version", "int"), _col("variant", "str"),
    _col("strut_outer_length_m", "float", "condition", "strut_outer_length"),
    _col("speed_m_s", "float", "condition", "speed"), _col("load_N", "float", "condition", "load"),
    _col("p_L", "float", "condition", "p_L"), _col("p_R", "float", "condition", "p_R"),
    _col("extrapolated", "bool"), _col("stable", "bool"), _col("probability_stable", "float"),
    Column("torsional_frequency_Hz", "float", _least_damped("torsional", "frequency_hz")),
    Column("torsional_damping_ratio", "float", _least_damped("torsional", "damping_ratio")),
    Column("lateral_frequency_Hz", "float", _least_damped("lateral", "frequency_hz")),
    Column("lateral_damping_ratio", "float", _least_damped("lateral", "damping_ratio")),
    Column("n_critical_speeds", "int", lambda r: len(r.get("critical_speeds") or [])),
    Column("critical_speed_m_s", "float", _first_critical("speed")),
    Column("critical_speed_std_m_s", "float", _first_critical("std")),
    Column("critical_speed_ci95_lo_m_s", "float", _first_critical("ci95", 0)),
    Column("critical_speed_ci95_hi_m_s", "float", _first_critical("ci95", 1)),
    Column("critical_label", "str", _first_critical("label")),
    Column("critical_direction", "str", _first_critical("direction")),
    Column("critical_frequency_Hz", "float", _first_critical("frequency_hz")),
    Column("speed_min_m_s", "float", lambda r: (r.get("speed_range") or [None, None])[0]),
    Column("speed_max_m_s", "float", lambda r: (r.get("speed_range") or [None, None])[-1]),
    _col("frequency_Hz", "float", "predicted", "frequency_hz"),
    _col("frequency_std_Hz", "float", "predicted", "frequency_std"),
    _col("amplitude_m_s", "float", "predicted", "amplitude"),
    _col("amplitude_std_m_s", "float", "predicted", "amplitude_std"),
    _col("uncertainty", "str"), _col("n_samples", "int"),
)


def prediction_rows(items: Iterable[Row]) -> Iterator[Row]:
    """Rows of :data:`PREDICTION_COLUMNS`: the predictions themselves, in order."""
    return iter(items)


# --------------------------------------------------------------------------------------------------- maps


def map_columns(doc: Row) -> tuple[Column, ...]:
    """The long table of a stability map (``GET /stability-map`` JSON): one row per grid node, the axes named
    with their units (``speed_m_s``, ``strut_outer_length_m``, ...)."""
    x, y = doc["x"], doc["y"]
    return (
        _col(with_unit(x["name"], x.get("unit")), "float", "x"), _col(with_unit(y["name"], y.get("unit")), "float",
                                                                      "y"),
        _col("classification", "int"), _col("class_name", "str"), _col("least_damping_ratio", "float"),
        _col("least_damped_frequency_Hz", "float", "least_damped_frequency_hz"),
    )


def map_rows(doc: Row) -> Iterator[Row]:
    """Rows of :func:`map_columns`: y outer, x inner (the order of the JSON's ``classification[iy][ix]``)."""
    xs, ys = doc["x"]["values"], doc["y"]["values"]
    classes = doc.get("classes") or {}
    cls, zeta, freq = doc["classification"], doc["least_damping_ratio"], doc["least_damped_frequency_hz"]
    for j, yv in enumerate(ys):
        for i, xv in enumerate(xs):
            c = cls[j][i]
            yield {"x": xv, "y": yv, "classification": c, "class_name": classes.get(str(c)),
                   "least_damping_ratio": zeta[j][i], "least_damped_frequency_hz": freq[j][i]}


def cycle_columns(doc: Row) -> tuple[Column, ...]:
    """The long table of limit-cycle branches (``GET /limit-cycles`` JSON): one row per orbit, its branch (the
    index and the Hopf point's mode label), the continuation parameter with its unit, period, frequency, the
    amplitudes of theta [rad], phi [rad] and the vibrometer velocity [m/s], and the Floquet stability."""
    return (
        _col("branch", "int"), _col("mode", "str"),
        _col(with_unit(str(doc.get("parameter") or "speed"), doc.get("unit")), "float", "parameter"),
        _col("period_s", "float", "period"), _col("frequency_Hz", "float", "frequency_hz"),
        _col("theta_amplitude_rad", "float", "amplitudes", "theta"),
        _col("phi_amplitude_rad", "float", "amplitudes", "phi"),
        _col("velocity_amplitude_m_s", "float", "amplitudes", "velocity"), _col("stable", "bool"),
    )


def cycle_rows(doc: Row) -> Iterator[Row]:
    """Rows of :func:`cycle_columns`, branch by branch in the order of the JSON."""
    for k, branch in enumerate(doc.get("branches") or []):
        mode = (branch.get("hopf") or {}).get("label")
        for point in branch.get("points") or []:
            yield {**point, "branch": k, "mode": mode}

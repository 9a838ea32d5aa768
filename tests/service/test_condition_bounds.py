"""Upload, prediction, map, limit-cycle and gear-file validation agree at the edges of the one bounds table
(calibration.parameters.BOUNDS): a value just inside a bound is accepted everywhere, one just outside is refused
everywhere, and the model's domain (what no extrapolation leaves) is the same interval."""

from __future__ import annotations

import tomllib
from collections.abc import Callable

import pytest
from pydantic import ValidationError

from calibration.errors import GearFileError
from calibration.gear import CONDITION_ENVELOPE, GEAR_DIR, SCHEMA, gear_from_dict, physical_range
from calibration.parameters import BOUNDS
from service.api.limit_cycles import LimitCycleQuery
from service.api.maps import MapQuery
from service.api.predictions import ConditionIn
from service.ingest import InvalidMetadataError, RunMetadata

#: The conditions a request or a run states, and the gear-file keys of their nominal values.
CONDITIONS = {"strut_outer_length": ("L1",), "speed": ("speed",), "load": ("load",), "pressure": ("p_L", "p_R")}
#: Relative step from a bound to a value just inside or just outside it [-].
STEP = 1e-9
#: Every lower bound of the table is below 1 and every upper one above: a value below 1 is at a lower edge.
LOWER_EDGE = 1.0


def _bench() -> dict:
    data = tomllib.loads((GEAR_DIR / "bench-uav.toml").read_text(encoding="utf-8"))
    data.pop("envelope")
    return data


def upload(name: str, value: float) -> None:
    fields = {"p_L": value, "p_R": value} if name == "pressure" else {name: value}
    RunMetadata(**{"gear": "bench-uav", "strut_outer_length": 0.14, "speed": 10.0, **fields})


def prediction(name: str, value: float) -> None:
    ConditionIn(**{"strut_outer_length": 0.14, "speed": 10.0, name: value})


def stability_map(name: str, value: float) -> None:
    MapQuery(gear="bench-uav", **{name: value})


def limit_cycles(name: str, value: float) -> None:
    if name == "speed":  # the ends of the speed range
        lo, hi = BOUNDS["speed"].lo, BOUNDS["speed"].hi
        ends = {"speed_min": value, "speed_max": hi} if value < LOWER_EDGE else {"speed_min": lo, "speed_max": value}
        LimitCycleQuery(gear="bench-uav", **ends)
    else:
        LimitCycleQuery(gear="bench-uav", **{name: value})


def gear_nominal(name: str, value: float) -> None:
    data = _bench()
    for key in CONDITIONS[name]:
        data[SCHEMA[key].section][key] = value
    gear_from_dict(data, source="edge.toml")


def gear_envelope(name: str, value: float) -> None:
    data, bounds = _bench(), BOUNDS[name]
    # a range that holds the gear's nominal value
    data["envelope"] = {name: [value, bounds.hi] if value < LOWER_EDGE else [bounds.lo, value]}
    gear_from_dict(data, source="edge.toml")


def model_domain(name: str, value: float) -> None:
    field = "p_L" if name == "pressure" else name
    if not physical_range(field).contains(value):
        raise ValueError(f"{name} = {value!r} is outside the model's domain")


LAYERS: dict[str, Callable[[str, float], None]] = {
    "upload": upload, "prediction": prediction, "map": stability_map, "limit_cycles": limit_cycles,
    "gear_nominal": gear_nominal, "gear_envelope": gear_envelope, "model_domain": model_domain,
}
EDGES = [(name, edge) for name in CONDITIONS for edge in ("lo", "hi")]
REFUSED = (ValidationError, InvalidMetadataError, GearFileError, ValueError)


def _values(name: str, edge: str) -> tuple[float, float, float]:
    """(at the bound, just inside, just outside)."""
    b = BOUNDS[name]
    if edge == "lo":
        return b.lo, b.lo * (1 + STEP), b.lo * (1 - STEP)
    return b.hi, b.hi * (1 - STEP), b.hi * (1 + STEP)


@pytest.mark.parametrize("layer", LAYERS)
@pytest.mark.parametrize("name, edge", EDGES, ids=[f"{n}-{e}" for n, e in EDGES])
def test_just_inside_is_accepted_and_just_outside_refused_everywhere(layer, name, edge):
    check = LAYERS[layer]
    at, inside, outside = _values(name, edge)
    check(name, at)  # the bounds are inclusive
    check(name, inside)
    with pytest.raises(REFUSED):
        check(name, outside)


@pytest.mark.parametrize("layer", LAYERS)
@pytest.mark.parametrize("value", [float("nan"), float("inf"), 0.0, -1.0])
def test_not_finite_or_not_positive_is_refused_everywhere(layer, value):
    if layer == "gear_envelope" and value == 0.0:
        pytest.skip("an envelope's lower bound of 0 is an open bound: (0, hi]")
    for name in CONDITIONS:
        with pytest.raises(REFUSED):
            LAYERS[layer](name, value)


def test_every_lower_bound_is_below_one_and_every_upper_one_above():
    assert all(BOUNDS[name].lo < LOWER_EDGE < BOUNDS[name].hi for name in CONDITIONS)


def test_the_envelope_keys_are_the_condition_names():
    assert set(CONDITION_ENVELOPE.values()) == set(CONDITIONS)
    for field, key in CONDITION_ENVELOPE.items():
        assert physical_range(field).key == key and BOUNDS[field] == BOUNDS[key]


def test_the_openapi_bounds_are_the_table_s():
    from service.app import create_app

    paths = create_app().openapi()["paths"]
    for path in ("/api/v1/predictions", "/api/v1/stability-map", "/api/v1/limit-cycles"):
        params = {p["name"]: p["schema"] for p in paths[path]["get"]["parameters"]}
        params.setdefault("speed", params.get("speed_min"))  # the limit cycles' speed range
        for name in CONDITIONS:
            schema = params[name] if "anyOf" not in params[name] else params[name]["anyOf"][0]
            assert (schema["minimum"], schema["maximum"]) == (BOUNDS[name].lo, BOUNDS[name].hi), (path, name)

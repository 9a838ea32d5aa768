"""Extreme extrapolated conditions: the model's physical bounds hold whatever ``extrapolate`` says, and a model
evaluation that is not finite is a 422 naming the condition -- never a 500 (on SQLite and PostgreSQL)."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import ConditionError
from calibration.gear import check_domain
from calibration.model import model_parameters
from calibration.stability import modes

EXTREME = [
    ("/api/v1/predictions", {"gear": "bench-uav", "calibration": "nominal", "strut_outer_length": 5e-324,
                             "speed": 5e-324, "features": "true", "extrapolate": "true"}, "strut_outer_length"),
    ("/api/v1/predictions", {"gear": "bench-uav", "calibration": "nominal", "strut_outer_length": 0.14,
                             "speed": 1e-300, "extrapolate": "true"}, "speed"),
    ("/api/v1/stability-map", {"gear": "bench-uav", "calibration": "nominal", "x": "speed:5:20",
                               "y": "I_theta:1e-300:1e-299", "nx": 21, "ny": 21, "extrapolate": "true"}, "y"),
    ("/api/v1/stability-map", {"gear": "paper-nlg", "calibration": "nominal", "x": "speed:0.001:1000",
                               "y": "load:1:1e8", "strut_outer_length": 1.688, "nx": 21, "ny": 21,
                               "extrapolate": "true"}, "x"),
    ("/api/v1/stability-map", {"gear": "paper-nlg", "calibration": "nominal", "x": "speed:0.01:300",
                               "y": "load:1:1e8", "strut_outer_length": 1.688, "nx": 21, "ny": 21,
                               "extrapolate": "true"}, "y"),
]


@pytest.mark.parametrize("path, params, field", EXTREME, ids=["L1-V-tiny", "V-tiny", "I_theta-tiny", "V-axis-tiny",
                                                              "load-past-tyre-law"])
def test_extreme_extrapolation_is_422_naming_the_field(client, path, params, field):
    r = client.get(path, params=params)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == field, err
    # the request's bounds (calibration.parameters.BOUNDS) refuse a condition before the model's domain does
    refused_by = ("no extrapolation", "plausible range", "Input should be greater than or equal to")
    assert any(why in err["message"] for why in refused_by), err


def test_extrapolation_within_the_physical_bounds_still_computes(client):
    r = client.get("/api/v1/predictions", params={"gear": "bench-uav", "calibration": "nominal",
                                                  "strut_outer_length": 0.14, "speed": 0.01, "extrapolate": "true"})
    assert r.status_code == 200 and r.json()["extrapolated"] is True, r.text


def test_physical_domain_names_the_field(bench_gear):
    assert check_domain(bench_gear, {}) == []
    assert [v.field for v in check_domain(bench_gear, {"speed": [1e-9, 10.0]})] == ["speed"]
    assert [v.field for v in check_domain(bench_gear, {"load": 1e7})] == ["load"]       # past the tyre law


def test_a_non_finite_model_evaluation_is_a_condition_error(bench_gear):
    params = model_parameters(bench_gear, speed=np.array([10.0, 1e-320]))
    with pytest.raises(ConditionError, match="not finite at speed = 9.99989e-321 m/s"):
        modes(params)


@pytest.mark.parametrize("route", ["/api/v1/predictions?strut_outer_length=0.14&speed=10",
                                   "/api/v1/stability-map?x=speed:5:20&y=strut_outer_length:0.11:0.17"])
def test_a_gear_name_with_a_nul_byte_is_a_422_on_either_backend(client, route):
    """PostgreSQL text cannot hold NUL: a gear name that no gear can have must be refused before the lookup."""
    r = client.get(f"{route}&gear=U%00x")
    assert r.status_code == 422, r.text
    assert r.json()["error"]["field"] == "gear"

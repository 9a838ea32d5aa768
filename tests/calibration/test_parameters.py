"""The one vocabulary of conditions and parameters: aliases resolve to the public names, axes parse, bad ones fail."""

from __future__ import annotations

import pytest

from calibration.hopf import HopfError
from calibration.parameters import (
    ALIASES,
    BOUNDS,
    QUANTITIES,
    REMOVED_NAMES,
    ParameterError,
    canonical_parameter,
    condition_kwargs,
    parameter_unit,
    parse_axis,
    parse_range,
)


@pytest.mark.parametrize("alias", ["strut_outer_length", "l1", "L1"])
def test_every_spelling_of_l1_is_strut_outer_length(alias):
    assert canonical_parameter(alias) == "strut_outer_length"


def test_the_removed_spelling_strut_length_is_refused():
    assert REMOVED_NAMES == {"strut_length": "strut_outer_length"} and "strut_length" not in ALIASES
    with pytest.raises(ParameterError, match="unknown parameter 'strut_length'"):
        canonical_parameter("strut_length")


def test_the_bounds_table_is_the_glossary_s():
    assert BOUNDS == {name: q.bounds for name, q in QUANTITIES.items() if q.bounds is not None}
    assert {"strut_outer_length", "speed", "load", "pressure", "p_L", "p_R", "z_m", "sampling_rate"} <= set(BOUNDS)
    for name, b in BOUNDS.items():
        assert 0 < b.lo < b.hi, name
        assert b.contains(b.lo) and b.contains(b.hi) and not b.contains(float("nan")), name
    assert BOUNDS["pressure"] == BOUNDS["p_L"] == BOUNDS["p_R"]
    assert QUANTITIES["load"].describe("default the gear's") == ("total vertical load on both wheels F_z [N]; "
                                                                 "default the gear's")


def test_axis_parsing_and_units():
    assert parse_axis("l1:0.1:0.2") == ("strut_outer_length", 0.1, 0.2)
    assert parse_axis("V:5:20") == ("speed", 5.0, 20.0)
    assert parse_axis("C_sh:0:10") == ("C_sh", 0.0, 10.0)
    assert parameter_unit("strut_outer_length") == "m" and parameter_unit("speed") == "m/s"
    assert parameter_unit("load") == "N"


@pytest.mark.parametrize("text", ["speed:5", "speed:9:5", "speed:a:b", "speed:1:inf", "bogus:1:2", "g:0:1",
                                  "speed:1:2:3"])
def test_bad_axes_are_refused(text):
    with pytest.raises(ParameterError):
        parse_axis(text)


def test_range_and_conditions():
    assert parse_range("1:250") == (1.0, 250.0)
    with pytest.raises(ParameterError):
        parse_range("250:1")
    assert condition_kwargs({"pressure": 0.9, "l1": 1.5, "load": None}) == {"p_L": 0.9, "p_R": 0.9,
                                                                             "strut_outer_length": 1.5}


def test_hopf_error_is_the_parameter_error():
    with pytest.raises(HopfError):
        canonical_parameter("nonsense")

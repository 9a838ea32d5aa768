"""The one vocabulary of conditions and parameters: aliases resolve to the public names, axes parse, bad ones fail."""

from __future__ import annotations

import pytest

from calibration.hopf import HopfError
from calibration.parameters import (
    DEPRECATED,
    ParameterError,
    canonical_parameter,
    condition_kwargs,
    parameter_unit,
    parse_axis,
    parse_range,
)


@pytest.mark.parametrize("alias", ["strut_outer_length", "l1", "L1", "strut_length"])
def test_every_spelling_of_l1_is_strut_outer_length(alias):
    assert canonical_parameter(alias) == "strut_outer_length"


def test_deprecated_names_are_listed():
    assert DEPRECATED == {"strut_length": "strut_outer_length"}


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

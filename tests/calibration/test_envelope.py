"""Gear envelopes: declared ranges, derived defaults, condition checks."""

from __future__ import annotations

import time
import tomllib

import numpy as np
import pytest

from calibration.errors import GearFileError
from calibration.gear import GEAR_DIR, check_condition, envelope, gear_from_dict


def _data(name: str) -> dict:
    return tomllib.loads((GEAR_DIR / f"{name}.toml").read_text())


def test_bench_envelope_is_the_bench_grid(bench_gear):
    env = envelope(bench_gear)
    assert (env["strut_outer_length"].lo, env["strut_outer_length"].hi) == (0.11, 0.17)   # BENCH.md: H3..H1
    assert (env["speed"].lo, env["speed"].hi) == (5.0, 20.0)
    assert env["strut_outer_length"].declared and not env["load"].declared


@pytest.mark.parametrize("condition, field", [({"strut_outer_length": 5.0}, "strut_outer_length"),
                                              ({"load": 1e7}, "load"),
                                              ({"speed": 100.0}, "speed"),
                                              ({"p_L": 3.0}, "p_L")])
def test_far_conditions_violate_the_bench_envelope_fast(bench_gear, condition, field):
    check_condition(bench_gear, {})  # the envelope is derived once per gear
    t0 = time.perf_counter()
    violations = check_condition(bench_gear, {"strut_outer_length": 0.14, "speed": 10.0, **condition})
    assert time.perf_counter() - t0 < 0.1
    assert [v.field for v in violations] == [field]
    rng = violations[0].range
    assert rng.text() in violations[0].message and "bench-uav" in violations[0].message


def test_inside_the_envelope_no_violation(bench_gear, paper_gear):
    assert check_condition(bench_gear, {"strut_outer_length": 0.155, "speed": 12.0, "load": 70.0}) == []
    assert check_condition(bench_gear, {}) == []        # nominal values
    assert check_condition(paper_gear, {"strut_outer_length": np.linspace(1.2, 1.8, 5), "speed": [2.0, 250.0],
                                        "load": 160e3}) == []


def test_array_conditions_report_the_extreme_value(bench_gear):
    (v,) = check_condition(bench_gear, {"strut_outer_length": [0.12, 0.15, 0.3]})
    assert v.value == 0.3


def test_defaults_follow_the_stated_rules(paper_gear):
    data = _data("paper-nlg")
    del data["envelope"]
    g = gear_from_dict(data)
    env = envelope(g)
    p = g.params
    assert not any(r.declared for r in env.ranges.values())
    strut = env["strut_outer_length"]
    assert strut.lo == pytest.approx(0.5 * p["L1"]) and strut.hi == pytest.approx(1.5 * p["L1"])  # dH_dL1 = 0: H does
    # not limit L1
    assert env["speed"].hi == 4 * p["speed"] == 200.0                # Table 1: 0-200 m/s
    assert env["load"].hi == 4 * p["load"]                           # below the Eq. (12) limit of ~1 MN
    assert "4 x the nominal speed" in env["speed"].rule and "Eq. (12)" in env["load"].rule


def test_default_strut_range_keeps_the_contact_above_the_axle(bench_gear):
    data = _data("bench-uav")
    del data["envelope"]
    data["geometry"]["H"] = 0.17                      # contact 0 m below the strut end at nominal L1 = 0.17
    g = gear_from_dict(data)
    lo = envelope(g)["strut_outer_length"].lo
    # H(L1) = 0.17 + (L1 - 0.17) >= R = 0.065 needs L1 >= 0.065
    assert lo == pytest.approx(max(0.5 * 0.17, 0.065))
    data["geometry"]["H"] = 0.10                     # now H(L1) >= R needs L1 >= 0.135 > 0.085
    assert envelope(gear_from_dict(data))["strut_outer_length"].lo == pytest.approx(0.135)


def test_default_load_is_capped_where_the_relaxation_length_vanishes():
    data = _data("bench-uav")
    data["operating"]["load"] = 2000.0                 # 4 x 2000 N is past the Eq. (12) limit of 2279 N
    g = gear_from_dict(data)
    hi = envelope(g)["load"].hi
    assert 2000.0 <= hi < 8000.0
    assert check_condition(g, {"load": 2200.0, "p_L": 0.5})      # at half pressure the tyre law fails first
    assert not check_condition(g, {"load": 2200.0})


@pytest.mark.parametrize("envelope_table, key, fragment", [
    ({"strut_len": [0.1, 0.2]}, "strut_len", "unknown key"),
    ({"speed": 20.0}, "speed", "expected [lo, hi] in m/s"),
    ({"speed": [20.0, 5.0]}, "speed", "lo < hi"),
    ({"speed": [20.0, 30.0]}, "speed", "does not contain"),
    ({"load": [0.0, 50.0]}, "load", "does not contain"),
    ({"pressure": [-1.0, 2.0]}, "pressure", "not physical"),
    ({"strut_outer_length": ["a", 0.2]}, "strut_outer_length", "expected a number in m"),
    ({"strut_length": [0.11, 0.17]}, "strut_length", "now called strut_outer_length"),  # renamed before 0.1.0
])
def test_bad_envelope_names_the_key(envelope_table, key, fragment):
    data = _data("bench-uav")
    data["envelope"] = envelope_table
    with pytest.raises(GearFileError) as err:
        gear_from_dict(data, source="my-gear.toml")
    assert err.value.key == key and fragment in str(err.value)


@pytest.mark.parametrize("mutate, key", [
    (lambda d: d.update(gear=5), "gear"),
    (lambda d: d["gear"].update(colour="red"), "colour"),
    (lambda d: d["gear"].update(name=3), "name"),
    (lambda d: d.update(switches=[1]), "switches"),
    (lambda d: d.update(e=0.1), "e"),
])
def test_malformed_sections_name_the_key(mutate, key):
    data = _data("paper-nlg")
    mutate(data)
    with pytest.raises(GearFileError) as err:
        gear_from_dict(data)
    assert err.value.key == key


def test_a_default_envelope_stops_at_the_physical_bounds():
    from calibration.parameters import BOUNDS

    data = _data("paper-nlg")
    data.pop("envelope")
    data["operating"]["speed"] = 250.0  # 4 x nominal would be 1000 m/s
    env = envelope(gear_from_dict(data))
    assert env["speed"].hi == BOUNDS["speed"].hi and not env["speed"].declared
    assert env["speed"].rule.endswith("at most the physical bound 300 m/s")
    assert env["load"].hi == 4 * 160e3 and "physical bound" not in env["load"].rule  # inside: as before

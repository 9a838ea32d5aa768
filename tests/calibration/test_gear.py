"""Gear files: the paper's Tables 1-4, validation errors that name the key."""

from __future__ import annotations

import tomllib

import numpy as np
import pytest

from calibration.errors import GearFileError
from calibration.gear import GEAR_DIR, gear_from_dict, load_gear, strut_stiffness

# Paper, Table 3 and Table 4, "theoretical" columns, for L1 = 1.688 - r, r = 0, 0.1, ..., 0.5 m
TABLE3_K_PHI = [3_122_200, 3_493_500, 3_902_800, 4_348_000, 4_824_600, 5_324_300]  # N/m
TABLE4_K_THETA = [439_890, 443_130, 446_420, 449_770, 453_160, 456_610]  # N m/rad


def test_tables_3_and_4_theoretical_columns(paper_gear):
    r = np.arange(6) * 0.1
    k_phi, k_theta = strut_stiffness(paper_gear, 1.688 - r)
    np.testing.assert_allclose(k_phi, TABLE3_K_PHI, rtol=5e-4)
    np.testing.assert_allclose(k_theta, TABLE4_K_THETA, rtol=5e-4)


def test_text_values_of_section_2_3(paper_gear):
    # "The lateral bending stiffness of the strut K1 is 3.1225e6 N/m", "giving a result of 4.3988e5 N m/rad"
    k_phi, k_theta = strut_stiffness(paper_gear)
    assert k_phi == pytest.approx(3.1225e6, rel=5e-4)
    assert k_theta == pytest.approx(4.3988e5, rel=5e-4)


def test_stiffness_rises_as_strut_shortens(paper_gear):
    k_phi, k_theta = strut_stiffness(paper_gear, np.linspace(1.688, 1.188, 20))
    assert np.all(np.diff(k_phi) > 0) and np.all(np.diff(k_theta) > 0)


def test_bench_gear_geometry_follows_l1(bench_gear):
    # BENCH.md section 1.2 table
    from calibration.model import model_parameters

    p = model_parameters(bench_gear, strut_outer_length=np.array([0.17, 0.14, 0.11]))
    np.testing.assert_allclose(p["H"], [0.32, 0.29, 0.26], rtol=1e-12)
    np.testing.assert_allclose(p["I_phi"], [0.1355, 0.1110, 0.0889], atol=6e-5)
    np.testing.assert_allclose(p["K_phi"], [1.684e5, 2.300e5, 3.018e5], rtol=6e-4)
    np.testing.assert_allclose(p["K_theta"], [16.37, 16.39, 16.42], atol=6e-3)


def _paper_dict():
    return tomllib.loads((GEAR_DIR / "paper-nlg.toml").read_text())


def _expect_error(data, key, *fragments):
    with pytest.raises(GearFileError) as err:
        gear_from_dict(data, source="my-gear.toml")
    assert err.value.key == key
    for fragment in fragments:
        assert fragment in str(err.value)
    return str(err.value)


def test_missing_key_is_named():
    data = _paper_dict()
    del data["strut"]["L3"]
    _expect_error(data, "L3", "missing key", "[strut] L3", "m")


def test_wrong_unit_scale_is_caught():
    data = _paper_dict()
    data["strut"]["E"] = 210
    _expect_error(data, "E", "E = 210", "Pa", "210e9")


def test_negative_inertia_is_rejected():
    data = _paper_dict()
    data["inertia"]["I_theta"] = -100.0
    _expect_error(data, "I_theta", "I_theta = -100", "not physical")


def test_inner_diameter_must_be_smaller():
    data = _paper_dict()
    data["strut"]["d2"] = 0.2
    _expect_error(data, "d2", "d2", "smaller than", "d1")


@pytest.mark.parametrize("delta", [1.6, -1.6, 3.0])
def test_rake_angle_outside_half_pi(delta):
    data = _paper_dict()
    data["geometry"]["delta"] = delta
    _expect_error(data, "delta", "delta", "pi/2")


def test_text_instead_of_number():
    data = _paper_dict()
    data["tyre"]["k_v"] = "4e6"
    _expect_error(data, "k_v", "expected a number")


def test_unknown_key_and_misplaced_key():
    data = _paper_dict()
    data["tyre"]["kv"] = 1.0
    _expect_error(data, "kv", "unknown key 'kv'")
    data = _paper_dict()
    data["tyre"]["E"] = 210e9
    _expect_error(data, "E", "belongs in [strut]")


def test_bad_switch_and_variant():
    data = _paper_dict()
    data["switches"] = {"g": 2}
    _expect_error(data, "g", "g = 2", "expected one of")
    data = _paper_dict()
    data["gear"]["variant"] = "papr"
    _expect_error(data, "variant", "papr", "expected one of", "paper")


def test_unknown_gear_lists_bundled():
    with pytest.raises(GearFileError, match="paper-nlg"):
        load_gear("no-such-gear")


def test_gear_from_path_and_hash(tmp_path):
    text = (GEAR_DIR / "paper-nlg.toml").read_text()
    path = tmp_path / "mine.toml"
    path.write_text(text.replace('name = "paper-nlg"', 'name = "mine"'))
    g = load_gear(path)
    assert g.name == "mine"
    assert g.sha256 != load_gear("paper-nlg").sha256
    assert g.params == load_gear("paper-nlg").params


def test_malformed_toml(tmp_path):
    path = tmp_path / "broken.toml"
    path.write_text("[strut\nd1 = ")
    with pytest.raises(GearFileError, match="not valid TOML"):
        load_gear(path)

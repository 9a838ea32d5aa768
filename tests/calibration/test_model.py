"""The nonlinear model: analytic Jacobian, equilibrium, symmetry, variants, vectorisation."""

from __future__ import annotations

import numpy as np
import pytest

from calibration.errors import ConditionError, GearFileError
from calibration.gear import VARIANTS
from calibration.model import (
    IDX,
    equilibrium,
    jacobian,
    jacobian_fd,
    model_parameters,
    rhs,
)

# Conditions covering both gears, all three variants and unequal pressures
CASES = [
    ("paper-nlg", "paper", dict(speed=50.0, load=50e3, strut_outer_length=1.688)),
    ("paper-nlg", "paper", dict(speed=148.0, load=160e3, strut_outer_length=1.3, p_L=0.8, p_R=1.1)),
    ("paper-nlg", "printed", dict(speed=20.0, load=300e3, strut_outer_length=1.5)),
    ("paper-nlg", "physical", dict(speed=200.0, load=100e3, strut_outer_length=1.4, p_L=1.2)),
    ("bench-uav", "paper", dict(speed=5.0, strut_outer_length=0.11)),
    ("bench-uav", "paper", dict(speed=20.0, strut_outer_length=0.17, p_R=0.7, sig_sqrt=1)),
]


@pytest.mark.parametrize(("gear", "variant", "cond"), CASES)
def test_analytic_jacobian_matches_finite_difference(gear, variant, cond):
    from calibration.gear import load_gear

    p = model_parameters(load_gear(gear), variant=variant, **cond)
    A = jacobian(p)
    F = jacobian_fd(p, rel_step=1e-6)
    scale = np.abs(A).max(axis=-1, keepdims=True) + 1e-300  # row scale
    assert np.max(np.abs(A - F) / scale) < 1e-6


def test_straight_rolling_is_equilibrium_with_unequal_pressures(paper_gear):
    p = model_parameters(paper_gear, speed=80.0, load=120e3, p_L=0.7, p_R=1.3)
    assert np.all(rhs(np.zeros(6), p) == 0.0)
    # the Newton solve converges to it from a nearby start
    x = equilibrium(p, x0=[0.01, 0.0, -0.005, 0.0, 0.002, -0.001])
    np.testing.assert_allclose(x, 0.0, atol=1e-12)
    assert np.max(np.abs(rhs(x, p))) < 1e-9


def test_unequal_pressures_break_tyre_symmetry(paper_gear):
    p = model_parameters(paper_gear, speed=80.0, load=120e3, p_L=0.7, p_R=1.3)
    A = jacobian(p)
    assert A[4, 4] != A[5, 5]  # different relaxation lengths
    assert A[1, 4] != A[1, 5]  # different aligning stiffness


def _mirror(x):
    th, thd, ph, phd, dl, dr = np.moveaxis(x, -1, 0)
    return np.stack([-th, -thd, -ph, -phd, -dr, -dl], axis=-1)


@pytest.mark.parametrize("variant", ["paper", "physical"])
def test_mirror_symmetry(paper_gear, variant):
    """MODEL.md section 1: (theta, phi, D_L, D_R) -> (-theta, -phi, -D_R, -D_L) maps solutions to solutions."""
    rng = np.random.default_rng(1)
    x = rng.normal(size=(50, 6)) * [0.02, 0.3, 0.005, 0.05, 0.01, 0.01]
    p = model_parameters(paper_gear, variant=variant, speed=np.full(50, 60.0), load=150e3)
    np.testing.assert_allclose(rhs(_mirror(x), p), _mirror(rhs(x, p)), rtol=1e-10, atol=1e-12)


def test_printed_variant_breaks_mirror_symmetry(paper_gear):
    x = np.array([0.01, 0.1, 0.004, 0.02, 0.003, -0.001])
    p = model_parameters(paper_gear, variant="printed", speed=60.0, load=150e3)
    assert not np.allclose(rhs(_mirror(x), p), _mirror(rhs(x, p)), rtol=1e-6)


def test_antisymmetric_tyre_mode_decouples(paper_gear):
    """MODEL.md section 7: Delta_L - Delta_R decouples with eigenvalue -V/sigma0."""
    p = model_parameters(paper_gear, speed=70.0, load=90e3)
    A = jacobian(p)
    v = np.array([0, 0, 0, 0, 1.0, -1.0])
    Av = A @ v
    np.testing.assert_allclose(Av, A[4, 4] * v, atol=1e-9 * abs(A[4, 4]))
    eig = np.linalg.eigvals(A)
    assert np.min(np.abs(eig - A[4, 4])) < 1e-9 * abs(A[4, 4])


EXPECTED_SWITCHES = {
    "printed": dict(c_sh=0, g=1, s_H=-1, s_L=1, caster=0, k_lambda=1.0, sig_sqrt=0),
    "paper": dict(c_sh=1, g=-1, s_H=1, s_L=-1, caster=0, k_lambda=0.3, sig_sqrt=0),
    "physical": dict(c_sh=1, g=-1, s_H=1, s_L=-1, caster=1, k_lambda=20 / 7, sig_sqrt=0),
}


@pytest.mark.parametrize("variant", sorted(EXPECTED_SWITCHES))
def test_variant_switch_values(paper_gear, variant):
    p = model_parameters(paper_gear, variant=variant)
    for name, value in EXPECTED_SWITCHES[variant].items():
        assert p[name].item() == pytest.approx(value), name
    assert set(VARIANTS) == set(EXPECTED_SWITCHES)


def test_gear_file_switch_overrides_variant(bench_gear):
    assert model_parameters(bench_gear)["k_lambda"].item() == 1.0  # bench file sets k_lambda = 1
    assert model_parameters(bench_gear, k_lambda=0.5)["k_lambda"].item() == 0.5  # call site wins


def test_shimmy_damper_switch_enters_torsional_damping(paper_gear):
    on = jacobian(model_parameters(paper_gear, variant="paper"))
    off = jacobian(model_parameters(paper_gear, variant="paper", c_sh=0))
    i_theta = paper_gear.params["I_theta"]
    assert (off[1, 1] - on[1, 1]) * i_theta == pytest.approx(paper_gear.params["C_sh"], rel=1e-12)


def test_caster_switch_adds_caster_moment(paper_gear):
    p0 = model_parameters(paper_gear, variant="physical", caster=0)
    p1 = model_parameters(paper_gear, variant="physical")
    assert jacobian(p0)[1, 4] != jacobian(p1)[1, 4]
    assert jacobian(p0)[3, 4] == jacobian(p1)[3, 4]


def test_vectorised_equals_pointwise(paper_gear):
    speeds = np.linspace(5, 200, 7)
    lengths = np.array([1.2, 1.4, 1.688])
    p = model_parameters(paper_gear, speed=speeds[:, None], strut_outer_length=lengths[None, :],
                         p_L=np.array([0.9, 1.0, 1.1]))
    assert p.shape == (7, 3)
    A = jacobian(p)
    for i, v in enumerate(speeds):
        for j, length in enumerate(lengths):
            single = jacobian(model_parameters(paper_gear, speed=v, strut_outer_length=length,
                                               p_L=[0.9, 1.0, 1.1][j]))
            np.testing.assert_array_equal(A[i, j], single)


def test_overrides_of_any_parameter(paper_gear):
    p = model_parameters(paper_gear, C_phi=np.array([100.0, 300.0]), K_theta=5e5, E=200e9)
    np.testing.assert_array_equal(p["C_phi"], [100.0, 300.0])
    assert np.all(p["K_theta"] == 5e5)
    assert p.values.shape[1] == len(IDX)


@pytest.mark.parametrize(("kwargs", "exc", "fragment"), [
    (dict(speed=0.0), ConditionError, "speed must be > 0"),
    (dict(speed=np.array([10.0, -1.0])), ConditionError, "speed must be > 0"),
    (dict(load=-5.0), ConditionError, "load must be > 0"),
    (dict(strut_outer_length=0.0), ConditionError, "strut_outer_length"),
    (dict(I_theta=-1.0), GearFileError, "I_theta"),
    (dict(g=0.5), GearFileError, "switch g"),
    (dict(p_L=np.nan), ConditionError, "finite"),
    (dict(no_such_key=1.0), GearFileError, "unknown parameter"),
])
def test_bad_conditions_raise_clear_errors(paper_gear, kwargs, exc, fragment):
    with pytest.raises(exc, match=fragment):
        model_parameters(paper_gear, **kwargs)

import numpy as np
import pytest

from excavrl.primitives import (
    PARAMETER_HIGH,
    PARAMETER_LOW,
    PrimitiveExecutor,
    action_to_params,
    params_to_action,
)
from excavrl.primitives.primitives import LIFT_MIN_SPEED, LIFT_RELEASE_FRACTION


def test_action_mapping_hits_table1_ranges_and_round_trips():
    np.testing.assert_allclose(action_to_params(-np.ones(8)), PARAMETER_LOW)
    np.testing.assert_allclose(action_to_params(np.ones(8)), PARAMETER_HIGH)
    np.testing.assert_allclose(PARAMETER_LOW, [-0.1, 25, 0.015, -0.5, 40, 0.1, -0.03, 40])
    np.testing.assert_allclose(PARAMETER_HIGH, [0.1, 40, 0.03, 0.5, 70, 0.2, 0.03, 70])
    a = np.random.default_rng(0).uniform(-1, 1, 8)
    np.testing.assert_allclose(params_to_action(action_to_params(a)), a)


def test_out_of_range_actions_are_clipped_and_nan_is_an_error():
    np.testing.assert_allclose(action_to_params(np.full(8, 5.0)), PARAMETER_HIGH)
    bad = np.zeros(8)
    bad[3] = np.nan
    with pytest.raises(ValueError, match="NaN or infinite"):
        action_to_params(bad)
    with pytest.raises(ValueError, match="shape"):
        action_to_params(np.zeros(7))


def params(vx=0.05, f_lim_x=30.0, d_lim_x=0.02, w=0.0, m_lim=50.0, a_lim=0.15, vz=-0.02,
           f_lim_z=50.0):
    return np.array([vx, f_lim_x, d_lim_x, w, m_lim, a_lim, vz, f_lim_z])


def test_sweep_reverses_at_the_displacement_limit_and_keeps_direction_across_steps():
    ex = PrimitiveExecutor()
    ex.set_params(params(vx=0.05, d_lim_x=0.02))
    assert ex.velocity(np.array([0.019, 0, 0]), np.zeros(3))[0] == pytest.approx(0.05)
    v = ex.velocity(np.array([0.020, 0, 0]), np.zeros(3))
    assert v[0] == pytest.approx(-0.05) and ex.reacted[0]
    ex.set_params(params(vx=0.07))  # same sign as before: the reversed direction persists
    assert ex.velocity(np.array([0.0, 0, 0]), np.zeros(3))[0] == pytest.approx(-0.07)
    ex.set_params(params(vx=-0.03))  # a new sign is a new choice of direction
    ex.set_params(params(vx=0.03))
    assert ex.velocity(np.array([0.0, 0, 0]), np.zeros(3))[0] == pytest.approx(0.03)


def test_sweep_reverses_when_the_resisting_force_reaches_its_limit():
    ex = PrimitiveExecutor()
    ex.set_params(params(vx=0.05, f_lim_x=30.0))
    assert ex.velocity(np.zeros(3), np.array([-29.0, 0, 0]))[0] > 0
    assert ex.velocity(np.zeros(3), np.array([-30.0, 0, 0]))[0] < 0
    # a force pushing along the motion is not resistance
    ex2 = PrimitiveExecutor()
    ex2.set_params(params(vx=0.05, f_lim_x=30.0))
    assert ex2.velocity(np.zeros(3), np.array([80.0, 0, 0]))[0] > 0


def test_rotate_reverses_at_angle_and_moment_limits():
    ex = PrimitiveExecutor()
    ex.set_params(params(w=-0.3, a_lim=0.12, m_lim=45.0))
    assert ex.velocity(np.array([0, 0, -0.11]), np.zeros(3))[2] == pytest.approx(-0.3)
    assert ex.velocity(np.array([0, 0, -0.12]), np.zeros(3))[2] == pytest.approx(0.3)
    assert ex.velocity(np.array([0, 0, 0.0]), np.array([0, 0, -45.0]))[2] == pytest.approx(-0.3)


def test_penetrate_lifts_at_f_lim_z_and_resumes_below_the_release_level():
    ex = PrimitiveExecutor()
    ex.set_params(params(vz=-0.005, f_lim_z=50.0))
    assert ex.velocity(np.zeros(3), np.array([0, 49.9, 0]))[1] == pytest.approx(-0.005)
    v = ex.velocity(np.zeros(3), np.array([0, 50.0, 0]))
    assert v[1] == pytest.approx(LIFT_MIN_SPEED) and ex.reacted[1]
    still = np.array([0, LIFT_RELEASE_FRACTION * 50.0 + 1, 0])
    assert ex.velocity(np.zeros(3), still)[1] > 0  # latched until the release level
    assert ex.velocity(np.zeros(3), np.array([0, 24.0, 0]))[1] == pytest.approx(-0.005)

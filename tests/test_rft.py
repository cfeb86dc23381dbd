import numpy as np
import pytest

from excavrl.scene.config import BucketGeometry
from excavrl.scene.rft import RFTBucket, alpha

SURF_X = np.linspace(-1, 1, 11)


def force(z, qd, zeta=1.0, surface=0.0):
    return RFTBucket(BucketGeometry()).generalized_force(
        np.array([0.0, z, 0.0]), np.array(qd, float), SURF_X, np.full(11, surface), zeta)


def test_generic_coefficients_match_li_2013_for_a_horizontal_plate_moving_down():
    ax, az = alpha(np.array(0.0), np.array(np.pi / 2))
    assert az == pytest.approx(0.206 + 0.169 + 0.212 + 0.358 + 0.055)
    assert abs(ax) < 0.01


def test_no_force_above_the_surface():
    np.testing.assert_array_equal(force(0.5, [0, -0.02, 0]), 0.0)


def test_resistance_grows_with_depth_and_scales_with_zeta():
    tip_z = -0.1146  # the teeth tip below the wrist at pitch 0 (default bucket)
    shallow = force(-tip_z - 0.01, [0, -0.02, 0])
    deep = force(-tip_z - 0.04, [0, -0.02, 0])
    assert 0 < shallow[1] < deep[1]
    np.testing.assert_allclose(force(-tip_z - 0.04, [0, -0.02, 0], zeta=0.5), 0.5 * deep)


def test_penetration_resists_more_than_extraction_and_forces_oppose_motion():
    z = 0.1146 - 0.03
    down = force(z, [0, -0.02, 0])
    up = force(z, [0, 0.02, 0])
    assert down[1] > 0 > up[1] and down[1] > abs(up[1])
    assert force(z, [0.05, 0, 0])[0] < 0 < force(z, [-0.05, 0, 0])[0]

import numpy as np
import pytest

from excavrl.control.reflex import ReflexConfig, reflex_triggered
from excavrl.control.wrench import WrenchEstimator, WrenchSensorConfig


def test_reflex_fires_on_any_component_above_its_threshold():
    th = ReflexConfig().thresholds()
    assert not reflex_triggered(np.array([99.0, -99.0, 99.0]), th)
    assert reflex_triggered(np.array([0.0, -100.5, 0.0]), th)
    assert reflex_triggered(np.array([100.5, 0.0, 0.0]), th)
    assert reflex_triggered(np.array([0.0, 0.0, 101.0]), th)


@pytest.mark.parametrize("field,value", [("force_x_N", 40.0), ("force_z_N", 65.0),
                                         ("moment_pitch_Nm", 70.0)])
def test_reflex_thresholds_must_sit_above_table1_limits(field, value):
    with pytest.raises(ValueError, match="must exceed the primitives' largest limit"):
        ReflexConfig(**{field: value})


def test_the_filtered_noise_does_not_depend_on_the_physics_step():
    """The noise stds are per 1 kHz sample; a 500 Hz sample averages over twice the time
    (std / sqrt(2)), so what the reflex and the policy see after the filter is the same."""
    spreads = []
    for dt in (0.001, 0.002):
        est = WrenchEstimator(WrenchSensorConfig(), dt, np.random.default_rng(1))
        values = np.array([est.update(np.zeros(3)).copy() for _ in range(int(20 / dt))])[1000:]
        spreads.append(values[:, 1].std())
        assert est.noise[1] == pytest.approx(WrenchSensorConfig().force_noise_std_N * np.sqrt(0.001 / dt))
    assert spreads[1] == pytest.approx(spreads[0], rel=0.1)


def test_wrench_estimate_is_filtered_and_unbiased():
    est = WrenchEstimator(WrenchSensorConfig(), 0.001, np.random.default_rng(0))
    true = np.array([10.0, 40.0, 2.0])
    values = np.array([est.update(true).copy() for _ in range(5000)])[1000:]
    np.testing.assert_allclose(values.mean(axis=0), true, atol=0.05)
    assert values[:, 0].std() < 0.5 * WrenchSensorConfig().force_noise_std_N


def test_noise_free_unfiltered_sensor_is_exact():
    est = WrenchEstimator(WrenchSensorConfig(0.0, 0.0, 0.0), 0.001, np.random.default_rng(0))
    np.testing.assert_array_equal(est.update(np.array([1.0, 2.0, 3.0])), [1.0, 2.0, 3.0])

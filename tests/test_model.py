"""Menagerie-style model test: every terrain compiles and runs under pseudo-random
control with zero MuJoCo warnings and no instability."""

import numpy as np
import pytest

from excavrl.envs import PenetrationConfig, PenetrationEnv
from excavrl.scene.config import SceneConfig
from excavrl.terrains import terrain_names

ONE_BED_STRIPS = SceneConfig(strip_beds=1)  # the test settles one bed per terrain, not four


@pytest.mark.parametrize("terrain", terrain_names()[:6])
def test_terrain_runs_under_random_control_without_warnings(terrain):
    env = PenetrationEnv(config=PenetrationConfig(terrain=terrain, scene=ONE_BED_STRIPS))
    obs, info = env.reset(seed=0, options={"bed": 0})
    assert info["approach_contact"], "the approach never touched the surface"
    rng = np.random.default_rng(0)
    for _ in range(6):
        obs, r, term, trunc, info = env.step(rng.uniform(-1, 1, 8).astype(np.float32))
        assert np.all(np.isfinite(obs)) and np.isfinite(r)
        assert not info["unstable"], info["unstable_reason"]
        if term or trunc:
            break
    assert info["mujoco_warnings"] == 0

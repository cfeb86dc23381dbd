"""excavrl: offline RL for bucket penetration into terrains of rigid objects."""

import gymnasium as _gym

__version__ = "0.1.0"  # the package version (pyproject.toml reads it from here)

if "excavrl/Penetration-v0" not in _gym.registry:
    _gym.register(
        id="excavrl/Penetration-v0",
        entry_point="excavrl.envs.penetration:PenetrationEnv",
        max_episode_steps=None,  # the env truncates itself at config.horizon_steps
    )

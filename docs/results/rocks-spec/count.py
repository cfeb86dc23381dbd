"""Dynamic particles, contacts and CPU time per 1 ms tick of a fragmented-rock variant:

    python docs/results/rocks-spec/count.py '{"solref_timeconst_s": 0.006, "size_range_m": [0.045, 0.08]}'

Resets on seeds 2000-2002 (their beds) and times 300 ticks of a slow plunge.
"""

import dataclasses
import json
import sys
import time

import numpy as np

from excavrl.envs import PenetrationEnv
from excavrl.terrains import get_terrain, register

over = json.loads(sys.argv[1])
fields = {k: tuple(v) if isinstance(v, list) else v for k, v in over.items()}
register(dataclasses.replace(get_terrain("fragmented_rocks"), **fields), replace=True)
env = PenetrationEnv(terrain="fragmented_rocks")
for seed in (2000, 2001, 2002):
    obs, info = env.reset(seed=seed)
    t = time.process_time()
    for _ in range(300):
        env._physics_tick(np.array([0.0, -0.02, 0.0]))
    cpu_ms = (time.process_time() - t) / 300 * 1e3
    print(over, "bed", info["bed"], "dynamic", info["n_dynamic_particles"], "contacts", env.scene.data.ncon,
          f"CPU ms per tick {cpu_ms:.2f}")

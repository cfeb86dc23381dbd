"""Contacts and CPU per 1 ms tick with MuJoCo 4's multi-point convex collision on and off.

    python docs/results/speed/multiccd.py fragmented_rocks base      # as the testbed runs
    python docs/results/speed/multiccd.py fragmented_rocks nomulti   # mjDSBL_MULTICCD set

Resets on seed 2000, plunges slowly for 50 ticks, then times 200 ticks in CPU time
(process time, so other jobs on the machine do not inflate it).
"""

import sys
import time

import mujoco
import numpy as np

from excavrl.envs import PenetrationEnv

terrain, flag = sys.argv[1], sys.argv[2]
env = PenetrationEnv(terrain=terrain)
env.reset(seed=2000)
m, d = env.scene.model, env.scene.data
if flag == "nomulti":
    m.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD
for _ in range(50):
    env._physics_tick(np.array([0.0, -0.02, 0.0]))
n, ncon, t = 200, 0, time.process_time()
for _ in range(n):
    env._physics_tick(np.array([0.0, -0.02, 0.0]))
    ncon += d.ncon
cpu_ms = (time.process_time() - t) / n * 1e3
print(f"{terrain} {flag}: contacts {ncon / n:.0f}, CPU ms per tick {cpu_ms:.2f}")

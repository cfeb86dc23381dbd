"""Largest particle angular velocity per episode, with and without rotational inertia scaling.

Reproduces the measurement behind `rotational_inertia_scale` (docs/physics.md, 'Terrains'):

    python docs/results/spin/spin_check.py wood_blocks vertical_downward 1000-1009 1,2
    python docs/results/spin/spin_check.py wood_blocks scripted 1000-1009 1,2
    python docs/results/spin/spin_check.py red_mulch vertical_downward 1000-1007 1,2

Per scale it prints each episode's outcome (S success, J jam, U unstable, . truncated)
with its largest particle angular velocity (rad/s), then the counts. The scale is
swapped into the terrain's registered spec in this process only; cached beds are shared
(inertia does not shape a settled bed).
"""

from __future__ import annotations

import dataclasses
import sys

import gymnasium as gym
import numpy as np

import excavrl  # noqa: F401  (registers the env)
from excavrl.policies.baselines import make_policy
from excavrl.policies.rollout import run_episode
from excavrl.terrains import catalog, get_terrain

SPIN_LIMIT_RAD_S = 20.0  # a 40 mm block pushed at <= 0.1 m/s turns at a few rad/s


def main(terrain: str, policy: str, seeds: list[int], scales: list[float]) -> None:
    spec = get_terrain(terrain)
    for scale in scales:
        catalog.register(dataclasses.replace(spec, rotational_inertia_scale=scale), replace=True)
        env = gym.make("excavrl/Penetration-v0", terrain=terrain)
        base, spins, tags = env.unwrapped, [], []
        for seed in seeds:
            peak = [0.0]

            def watch(peak=peak, base=base):
                if len(base._angular_dofs):
                    peak[0] = max(peak[0], float(np.abs(base.scene.data.qvel[base._angular_dofs]).max()))
            r = run_episode(env, make_policy(policy), seed, on_step=watch)
            tags.append("U" if r.unstable else "J" if r.jammed else "S" if r.success else ".")
            spins.append(peak[0])
        outcomes = " ".join(f"{t}{w:.0f}" for t, w in zip(tags, spins, strict=True))
        print(f"{terrain} {policy} scale {scale:g}: {outcomes}")
        print(f"  jams {tags.count('J')}/{len(tags)}, successes {tags.count('S')}, unstable {tags.count('U')}, "
              f"spin > {SPIN_LIMIT_RAD_S:g} rad/s in {sum(w > SPIN_LIMIT_RAD_S for w in spins)}, "
              f"max {max(spins):.0f} rad/s", flush=True)


if __name__ == "__main__":
    lo, hi = (int(s) for s in sys.argv[3].split("-"))
    main(sys.argv[1], sys.argv[2], list(range(lo, hi + 1)), [float(s) for s in sys.argv[4].split(",")])

"""Fragmented-rock spec variants on check-sim's seeds (scripted 2000+i, plunges 1000+i).

    python rocks_variant.py NAME '{"solref_timeconst_s": 0.006}' scripted,vertical_downward 0-5|6,12 OUT.jsonl

Appends one JSON line per episode to OUT (resumable: finished (name, policy, seed) skipped).
"""
from __future__ import annotations

import dataclasses
import json
import sys
from pathlib import Path

import gymnasium as gym

import excavrl  # noqa: F401
from excavrl.envs import PenetrationConfig
from excavrl.policies.baselines import make_policy
from excavrl.policies.rollout import run_episode
from excavrl.terrains import get_terrain, register


def main(name: str, overrides: dict, policies: list[str], seeds: range, out: Path) -> None:
    base = get_terrain("fragmented_rocks")
    fields = {k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()}
    register(dataclasses.replace(base, **fields), replace=True)
    done = set()
    if out.exists():
        done = {(r["variant"], r["policy"], r["seed"]) for r in map(json.loads, out.read_text().splitlines())}
    env = gym.make("excavrl/Penetration-v0", config=PenetrationConfig(terrain="fragmented_rocks"))
    for policy in policies:
        for i in seeds:
            seed = (1000 if policy == "vertical_downward" else 2000) + i
            if (name, policy, seed) in done:
                continue
            r = run_episode(env, make_policy(policy), seed)
            row = {"variant": name, "overrides": overrides, "policy": policy, "seed": seed,
                   "jammed": r.jammed, "success": r.success, "steps": r.steps,
                   "max_contact_force_N": r.max_contact_force_N, "episode_return": r.episode_return,
                   "unstable": r.unstable, "wall_time_s": r.wall_time_s}
            with out.open("a") as f:
                f.write(json.dumps(row) + "\n")
            print(json.dumps(row), flush=True)


if __name__ == "__main__":
    spec = sys.argv[4]
    seeds = range(*map(int, spec.split("-"))) if "-" in spec else [int(x) for x in spec.split(",")]
    main(sys.argv[1], json.loads(sys.argv[2]), sys.argv[3].split(","), seeds, Path(sys.argv[5]))

"""Vertical-downward plunges on check-sim's seeds with another force-z halt threshold.

Verifies halt_sweep.py's reading of the logged peak forces by running the plunges:

    python docs/results/halt-sweep/plunge_at.py 75 TERRAINS 20 OUT.jsonl

with TERRAINS a comma list (sand,wood_blocks,pea_pebbles,marble_chips,fragmented_rocks,red_mulch).

Seeds 1000 + i are check-sim's plunge seeds. One JSON line per episode goes to OUT
(appended, so a killed run resumes: finished (terrain, seed) pairs are skipped).
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gymnasium as gym

import excavrl  # noqa: F401  (registers the env)
from excavrl.control.reflex import ReflexConfig
from excavrl.envs import PenetrationConfig
from excavrl.policies.baselines import make_policy
from excavrl.policies.rollout import run_episode


def main(force_z_N: float, terrains: list[str], episodes: int, out: Path) -> None:
    done = set()
    if out.exists():
        done = {(r["terrain"], r["seed"]) for r in map(json.loads, out.read_text().splitlines())}
    for terrain in terrains:
        config = PenetrationConfig(terrain=terrain, reflex=ReflexConfig(force_z_N=force_z_N))
        env = gym.make("excavrl/Penetration-v0", config=config)
        for seed in range(1000, 1000 + episodes):
            if (terrain, seed) in done:
                continue
            r = run_episode(env, make_policy("vertical_downward"), seed)
            row = {"terrain": terrain, "seed": seed, "force_z_N": force_z_N, "jammed": r.jammed,
                   "success": r.success, "steps": r.steps, "max_contact_force_N": r.max_contact_force_N,
                   "unstable": r.unstable, "wall_time_s": r.wall_time_s}
            with out.open("a") as f:
                f.write(json.dumps(row) + "\n")
        rows = [json.loads(line) for line in out.read_text().splitlines()]
        mine = [r for r in rows if r["terrain"] == terrain]
        print(f"{terrain}: halt at {force_z_N:g} N: plunge jams {sum(r['jammed'] for r in mine)}/{len(mine)}",
              flush=True)


if __name__ == "__main__":
    main(float(sys.argv[1]), sys.argv[2].split(","), int(sys.argv[3]), Path(sys.argv[4]))

"""Simulated-operator variants on compare-sources' seeds, paired with its recorded scripted episodes.

    python docs/results/operator-v3/operator_variants.py NAME OVERRIDES TERRAIN N OUT.jsonl

NAME labels the variant, OVERRIDES is a JSON object of `OperatorModel` fields (lists for
ranges; '{}' is the default operator), the seeds are the teleop dataset's first N
(1 000 000 + i). Each episode is appended to OUT as one JSON line (a killed run resumes)
beside the scripted demonstrator's return on the same seed, read from
docs/results/compare-sources/ (those ran at the 100 N halt and never reached 75 N, so
they hold at 75 N). Prints the variant's mean return, the paired difference to the
scripted demonstrator and on how many seeds it was better.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import gymnasium as gym
import numpy as np

import excavrl  # noqa: F401  (registers the env)
from excavrl.pipeline.evaluate import trial_metrics
from excavrl.policies.operator import OperatorModel, SimulatedOperator
from excavrl.policies.rollout import run_episode

COMPARE = Path(__file__).resolve().parents[1] / "compare-sources"


def recorded() -> dict:
    out = {}
    for f in sorted(COMPARE.glob("*.json")):
        for terrain, v in json.loads(f.read_text())["terrains"].items():
            for e in v["episodes"]:
                out[(terrain, e["source"], e["seed"])] = e
    return out


def main(name: str, overrides: dict, terrain: str, n: int, out: Path) -> None:
    model = OperatorModel(**{k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()})
    ref = recorded()
    env = gym.make("excavrl/Penetration-v0", terrain=terrain)
    rows = [json.loads(line) for line in out.read_text().splitlines()] if out.exists() else []
    done = {(r["name"], r["terrain"], r["seed"]) for r in rows}
    for seed in range(1_000_000, 1_000_000 + n):
        if (name, terrain, seed) in done:
            continue
        m = trial_metrics(run_episode(env, SimulatedOperator(model), seed), 0.1)
        scripted = ref.get((terrain, "scripted", seed), {}).get("return")
        row = {"name": name, "overrides": overrides, "terrain": terrain, "seed": seed, "return": m["return"],
               "success": m["success"], "jammed": m["jammed"], "steps": m["steps"],
               "mean_F": m["mean_contact_force_N"], "max_F": m["max_contact_force_N"], "scripted_return": scripted}
        with out.open("a") as f:
            f.write(json.dumps(row) + "\n")
        rows.append(row)
    mine = [r for r in rows if r["name"] == name and r["terrain"] == terrain and r["seed"] < 1_000_000 + n]
    diff = [r["return"] - r["scripted_return"] for r in mine if r["scripted_return"] is not None]
    print(f"{name} {terrain} n={len(mine)}: return {np.mean([r['return'] for r in mine]):.1f}, "
          f"paired difference to scripted {np.mean(diff):+.1f} (better on {sum(d > 0 for d in diff)}/{len(diff)}), "
          f"success {np.mean([r['success'] for r in mine]):.2f}, jam {np.mean([r['jammed'] for r in mine]):.2f}, "
          f"steps {np.mean([r['steps'] for r in mine]):.0f}, mean force {np.mean([r['mean_F'] for r in mine]):.1f} N",
          flush=True)


if __name__ == "__main__":
    main(sys.argv[1], json.loads(sys.argv[2]), sys.argv[3], int(sys.argv[4]), Path(sys.argv[5]))

"""Fine-tune a standard-preset run's sand IQL policy at several constant actor LRs, evaluate each.

Usage: python docs/results/standard/finetune_actor_lr.py RUN_DIR   (RUN_DIR: the --out of
`excavrl reproduce --preset standard`). Prints one line per variant: mean return, success
rate and steps over the first 5 evaluation seeds. Results of 2026-12-13 in docs/report.md.
"""

import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from excavrl.learning import FinetuneConfig, finetune, load_agent, load_policy
from excavrl.pipeline.config import preset
from excavrl.pipeline.evaluate import eval_seeds
from excavrl.pipeline.jobs import episodes_of, online_collector
from excavrl.policies.rollout import run_episode
from excavrl.runtime.parallel import env_for


def main(run: Path, terrain: str = "sand") -> None:
    torch.set_num_threads(1)
    cfg = preset("standard")
    seeds = {(terrain, "scripted"): set(range(cfg.scripted_episodes)),
             (terrain, "teleop"): set(range(1_000_000, 1_000_000 + cfg.teleop_episodes))}
    offline = episodes_of(run, seeds, terrain)
    source = run / "policies" / "iql" / terrain / "seed0"
    env = env_for(terrain)

    def score(policy_dir: Path, label: str) -> None:
        policy = load_policy(policy_dir, terrain=terrain)
        res = [run_episode(env, policy, s) for s in eval_seeds(5)]
        print(f"{label:28s} return {np.mean([r.episode_return for r in res]):7.1f}  "
              f"success {np.mean([r.success for r in res]):.1f}  steps {np.mean([r.steps for r in res]):.1f}")

    score(source, "offline IQL (no fine-tuning)")
    for actor_lr in (None, 3e-5):
        agent, enc, _ = load_agent(source)
        dest = Path(tempfile.mkdtemp()) / "ft"
        finetune(agent, online_collector(terrain, 0), offline, terrain, dest,
                 FinetuneConfig(rounds=5, seed=0, actor_lr=actor_lr), encoders=enc)
        score(dest, f"fine-tuned, actor LR {actor_lr or 3e-4:g}")
        shutil.rmtree(dest.parent)


if __name__ == "__main__":
    main(Path(sys.argv[1]))

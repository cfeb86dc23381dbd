"""Fine-tuning an offline IQL policy at several constant actor learning rates, each evaluated.

    python studies/finetune_actor_lr.py --scale full --run RUN --out studies/finetune_actor_lr

full: RUN is the folder of `excavrl reproduce --preset standard --out RUN`; its sand IQL
policy (training seed 0) is fine-tuned from the same checkpoint on its own demonstrations
for 5 rounds at each actor LR (None: `IQLConfig.actor_lr`, the reference's), and it and
every fine-tuned policy run the first 5 evaluation trials. tiny: a policy trained here on
one scripted demonstration for a few updates, one round, one trial, episodes cut at 1 s. Writes
OUT/finetune_actor_lr.json (per policy: mean return, success rate, steps).
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

import gymnasium as gym
import numpy as np

from excavrl.data.recording import record_episode
from excavrl.envs import PenetrationConfig
from excavrl.learning import FinetuneConfig, IQLConfig, finetune, load_agent, load_policy, train_iql
from excavrl.pipeline.commands import set_torch_threads
from excavrl.pipeline.config import preset
from excavrl.pipeline.evaluate import eval_seeds
from excavrl.pipeline.jobs import episodes_of, online_collector
from excavrl.policies.baselines import make_policy
from excavrl.policies.rollout import run_episode
from excavrl.runtime.files import write_json_atomic
from excavrl.runtime.parallel import env_for
from excavrl.runtime.seeds import TELEOP_SEED_BASE

SCALES = {  # rounds, trials, actor LRs, updates per collected transition, horizon (agent steps; None: the env's)
    "tiny": (1, 1, (3e-5,), 0.1, 10),
    "full": (5, 5, (None, 3e-5), 1.0, None),
}
TERRAIN = "sand"


def environment(horizon_steps: int | None, bed_split: str):
    if horizon_steps is None:
        return env_for(TERRAIN, bed_split)
    config = PenetrationConfig(terrain=TERRAIN, horizon_steps=horizon_steps)
    return gym.make("excavrl/Penetration-v0", config=config, bed_split=bed_split)


def source_policy(scale: str, run: Path | None, work: Path, env) -> tuple[Path, list]:
    """(the offline IQL checkpoint, the episodes it was trained on)."""
    if scale == "full":
        cfg = preset("standard")
        seeds = {(TERRAIN, "scripted"): set(range(cfg.scripted_episodes)),
                 (TERRAIN, "teleop"): set(range(TELEOP_SEED_BASE, TELEOP_SEED_BASE + cfg.teleop_episodes))}
        return run / "policies" / "iql" / TERRAIN / "seed0", episodes_of(run, seeds, TERRAIN)
    demos = [record_episode(env, make_policy("scripted"), 0, source="scripted")]
    train_iql(demos, work / "iql", IQLConfig(steps=2, batch_size=32, hidden=(32, 32), log_every=1,
                                             checkpoint_every=0))
    return work / "iql", demos


def score(policy_dir: Path, trials: int, env) -> dict:
    policy = load_policy(policy_dir, terrain=TERRAIN)
    res = [run_episode(env, policy, s) for s in eval_seeds(trials)]
    return {"return_mean": float(np.mean([r.episode_return for r in res])),
            "success_rate": float(np.mean([r.success for r in res])),
            "mean_steps": float(np.mean([r.steps for r in res])), "trials": trials}


def main(scale: str, out: Path, run: Path | None = None) -> dict:
    if scale == "full" and run is None:
        raise SystemExit("--scale full needs --run RUN, the folder of `excavrl reproduce --preset standard`.")
    rounds, trials, actor_lrs, updates, horizon = SCALES[scale]
    train_env, eval_env = environment(horizon, "training"), environment(horizon, "evaluation")
    set_torch_threads()
    with tempfile.TemporaryDirectory() as tmp:
        source, offline = source_policy(scale, run, Path(tmp), train_env)
        rows = [{"policy": "offline IQL", "actor_lr": None, **score(source, trials, eval_env)}]
        for lr in actor_lrs:
            agent, encoders, _ = load_agent(source)
            dest = Path(tmp) / f"finetuned-{lr}"
            finetune(agent, online_collector(TERRAIN, 0, train_env), offline, TERRAIN, dest,
                     FinetuneConfig(rounds=rounds, seed=0, actor_lr=lr, updates_per_transition=updates),
                     encoders=encoders)
            rows.append({"policy": "fine-tuned", "actor_lr": agent.actor_lr, **score(dest, trials, eval_env)})
    report = {"scale": scale, "terrain": TERRAIN, "rounds": rounds, "run": None if run is None else str(run),
              "policies": rows}
    write_json_atomic(out / "finetune_actor_lr.json", report)
    for r in rows:
        lr = "" if r["actor_lr"] is None else f", actor LR {r['actor_lr']:g}"
        print(f"{r['policy'] + lr:32s} return {r['return_mean']:7.1f}  success {r['success_rate']:.2f}  "
              f"steps {r['mean_steps']:.1f}")
    return report


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="full")
    ap.add_argument("--run", type=Path, help="the standard preset's run folder (full scale)")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_suffix(""))
    a = ap.parse_args()
    main(a.scale, a.out, a.run)

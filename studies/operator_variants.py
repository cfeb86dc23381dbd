"""Simulated-operator variants against the scripted demonstrator, paired on the same beds.

    python studies/operator_variants.py --scale full --out studies/operator_variants \
        [--variant 'gentle={"comfort_force_N": [20, 40], "comfort_max_N": 45}' ...]

Each variant is `OperatorModel` fields overriding today's operator (lists for ranges;
'{}' is today's operator). Every variant and the scripted demonstrator run on the teleop
dataset's seeds (1 000 000 + i), as `excavrl data compare-sources` does for today's
operator; per terrain and variant: mean return, success and jam rates, and the return
difference to the scripted demonstrator paired by seed with its 95% bootstrap interval.
Writes OUT/operator_variants.json.
"""

from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

from excavrl.pipeline.evaluate import trial_metrics
from excavrl.policies.baselines import make_policy
from excavrl.policies.operator import OperatorModel, SimulatedOperator
from excavrl.policies.rollout import run_episode
from excavrl.report.stats import paired_difference
from excavrl.runtime.arguments import named_fields
from excavrl.runtime.files import write_json_atomic
from excavrl.runtime.parallel import default_workers, env_for, run_tasks
from excavrl.runtime.seeds import TELEOP_SEED_BASE

SCALES = {  # terrains, seeds per terrain, variants
    "tiny": (("sand",), 1, {"gentle": {"comfort_force_N": [20, 40], "comfort_max_N": 45}}),
    "full": (("sand", "wood_blocks", "red_mulch"), 24, {
        "today": {},
        "gentle": {"comfort_force_N": [20, 40], "comfort_max_N": 45},
        "skilled": {"skill_range": [0.5, 1.0]},
    }),
}


def operator(overrides: dict) -> SimulatedOperator:
    return SimulatedOperator(OperatorModel(**{k: tuple(v) if isinstance(v, list) else v
                                              for k, v in overrides.items()}))


def episode(task: tuple) -> dict:
    terrain, name, overrides, seed = task
    env = env_for(terrain)
    policy = make_policy("scripted") if name == "scripted" else operator(overrides)
    m = trial_metrics(run_episode(env, policy, seed), 1.0 / env.unwrapped.config.agent_rate_hz)
    return {"terrain": terrain, "variant": name, "overrides": overrides, **m}


def main(scale: str, out: Path, workers: int, variants: dict | None = None) -> dict:
    terrains, n, default_variants = SCALES[scale]
    variants = variants or default_variants
    for overrides in variants.values():
        operator(overrides)  # a bad field fails here, before any episode runs
    seeds = [TELEOP_SEED_BASE + i for i in range(n)]
    tasks = [(t, name, o, s) for t in terrains for name, o in {"scripted": {}, **variants}.items() for s in seeds]
    rows = run_tasks(episode, tasks, workers, "operator variants")
    cells = []
    for t in terrains:
        scripted = [r for r in rows if r["terrain"] == t and r["variant"] == "scripted"]
        for name, overrides in variants.items():
            mine = [r for r in rows if r["terrain"] == t and r["variant"] == name]
            d = paired_difference(mine, scripted)
            cells.append({"terrain": t, "variant": name, "overrides": overrides, "n": len(mine),
                          "return_mean": float(np.mean([r["return"] for r in mine])),
                          "success_rate": float(np.mean([r["success"] for r in mine])),
                          "jam_rate": float(np.mean([r["jammed"] for r in mine])),
                          "difference_to_scripted": d["mean"], "difference_ci95": [d["ci_low"], d["ci_high"]],
                          "better_on_seeds": d["a_better"]})
    report = {"scale": scale, "seeds": seeds, "cells": cells, "episodes": rows}
    write_json_atomic(out / "operator_variants.json", report)
    for c in cells:
        lo, hi = c["difference_ci95"]
        print(f"{c['terrain']:12s} {c['variant']:10s} return {c['return_mean']:7.1f}, teleop - scripted "
              f"{c['difference_to_scripted']:+.1f} [{lo:+.1f}, {hi:+.1f}] (better on {c['better_on_seeds']}/{c['n']}), "
              f"success {c['success_rate']:.2f}, jams {c['jam_rate']:.2f}")
    return report


def variant(text: str) -> tuple[str, dict]:
    try:
        return named_fields(text, "--variant", """'gentle={"comfort_max_N": 45}'""")
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="full")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_suffix(""))
    ap.add_argument("--workers", type=int, default=0, help="tasks at once (0: the CPUs this process may use)")
    ap.add_argument("--variant", type=variant, action="append", help="NAME=JSON of OperatorModel fields (repeatable)")
    a = ap.parse_args()
    main(a.scale, a.out, a.workers or default_workers(), dict(a.variant) if a.variant else None)

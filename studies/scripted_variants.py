"""Scripted-demonstrator variants against today's rules, paired on check-sim's seeds and beds.

    python studies/scripted_variants.py --scale full --out studies/scripted_variants \
        [--terrain sand --terrain marble_chips] [--variant 'no_stall={"stall_window_steps": 0}' ...]

Each variant is `ScriptedRules` fields overriding today's rules ('{}' is today's). Every
variant and today's rules run on the seeds `excavrl check-sim` gives the scripted
demonstrator (2000 + i, training beds), so a variant is paired with today's demonstrator
on the same bed and contact point; per terrain and variant: success and jam rates with
Wilson 95% intervals, mean steps, the mean return and its difference to today's paired by
seed (95% bootstrap interval). `--today-from` takes today's episodes from a check-sim
episode log instead of running them again (those of today's physics and rules only).
Episodes are logged to OUT/scripted_variants.json.episodes.jsonl
as they finish, and a rerun runs only what the log lacks (the study runs in pieces).

The bar a variant must clear to replace today's rules was set before any full run, from the
testbed issue's item 4: on every training terrain, success >= 0.8 and jam rate <= 0.1 over
check-sim's 20 seeds, with fragmented rocks still the hardest terrain by return. The stall
rule (demonstrator v3) cleared it against v2 (`docs/data.md`, "Scripted demonstrator v3";
`docs/results/scripted-variants/`). Demonstrator v4 (the stall mode latched, no voluntary
step up in it) was screened on other seeds (`--first-seed 2100`, other training beds) before
it met the bar on check-sim's (`docs/data.md`, "Scripted demonstrator v4";
`docs/results/scripted-variants-v4/`); its plan kept success and jams as the bar and only
reports the rocks' rank, which MuJoCo 4.1.0 had already changed for v3 (a demonstrator
chosen to restore it would be tuned to a claim). The default variant is today's rules
without the stall rule.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from excavrl.checks.check_sim import sim_key
from excavrl.envs import PenetrationConfig
from excavrl.envs.config import physics_key
from excavrl.pipeline.evaluate import trial_metrics
from excavrl.policies.baselines import Scripted, ScriptedRules
from excavrl.policies.rollout import run_episode
from excavrl.report.stats import paired_difference, wilson_ci
from excavrl.runtime.arguments import named_fields
from excavrl.runtime.episode_log import run_resumable
from excavrl.runtime.files import write_json_atomic
from excavrl.runtime.parallel import default_workers, env_for
from excavrl.terrains import HELD_OUT_TERRAINS, TRAINING_TERRAINS, get_terrain

CHECK_SIM_SCRIPTED_SEED = 2000  # excavrl check-sim's first scripted seed
SCALES = {  # terrains, seeds per terrain, variants
    "tiny": (("sand",), 1, {"no_stall": {"stall_window_steps": 0}}),
    "full": (TRAINING_TERRAINS + HELD_OUT_TERRAINS, 20, {"no_stall": {"stall_window_steps": 0}}),
}


def rules(overrides: dict) -> ScriptedRules:
    return ScriptedRules(**{k: tuple(v) if isinstance(v, list) else v for k, v in overrides.items()})


def _key(task: tuple) -> str:
    terrain, name, overrides, seed = task
    return f"{terrain}/{json.dumps(overrides, sort_keys=True)}/{seed}"


def episode(task: tuple) -> dict:
    terrain, name, overrides, seed = task
    env = env_for(terrain)
    m = trial_metrics(run_episode(env, Scripted(rules(overrides)), seed), 1.0 / env.unwrapped.config.agent_rate_hz)
    return {"task_key": _key(task), "terrain": terrain, "variant": name, "overrides": overrides,
            "physics": physics_key(terrain), "demonstrator": Scripted.version, **m}


def today_from_check_sim(path: Path, terrains, seeds) -> list[dict]:
    """Today's scripted episodes on these terrains and seeds from a check-sim episode log, as this
    study's rows (only those check-sim ran with today's physics and demonstrator version)."""
    rows = []
    for line in path.read_text().splitlines():
        r = json.loads(line)
        if (r.get("policy") == "scripted" and not r.get("fixed") and r["terrain"] in terrains
                and r["seed"] in seeds and r.get("sim_key") == sim_key(r["terrain"], "scripted")):
            task = (r["terrain"], "today", {}, r["seed"])
            rows.append({"task_key": _key(task), "terrain": r["terrain"], "variant": "today", "overrides": {},
                         "physics": physics_key(r["terrain"]), "demonstrator": Scripted.version,
                         "seed": r["seed"], "train_seed": None, "return": r["episode_return"],
                         "success": r["success"], "jammed": r["jammed"], "steps": r["steps"],
                         "duration_s": r["steps"] / PenetrationConfig().agent_rate_hz,
                         "mean_contact_force_N": r["mean_contact_force_N"],
                         "max_contact_force_N": r["max_contact_force_N"], "unstable": r["unstable"],
                         "bed": r["bed"], "from": str(path)})
    return rows


def _rate(flags) -> dict:
    k, n = int(np.sum(flags)), len(flags)
    return {"rate": k / n, "ci95": list(wilson_ci(k, n))}


def main(scale: str, out: Path, workers: int, terrains=None, variants: dict | None = None,
         today_from: Path | None = None, first_seed: int = CHECK_SIM_SCRIPTED_SEED) -> dict:
    default_terrains, n, default_variants = SCALES[scale]
    terrains = tuple(terrains or default_terrains)
    variants = variants or default_variants
    for overrides in variants.values():
        rules(overrides)  # a bad field or terrain fails here, before any episode runs
    for t in terrains:
        get_terrain(t)
    seeds = [first_seed + i for i in range(n)]
    everything = {"today": {}, **variants}
    tasks = [(t, name, o, s) for t in terrains for name, o in everything.items() for s in seeds]
    log = out / "scripted_variants.json.episodes.jsonl"
    out.mkdir(parents=True, exist_ok=True)
    if today_from is not None:
        known = set()
        if log.exists():
            known = {json.loads(line)["task_key"] for line in log.read_text().splitlines() if line.strip()}
        with log.open("a") as f:
            for row in today_from_check_sim(Path(today_from), terrains, set(seeds)):
                if row["task_key"] not in known:
                    f.write(json.dumps(row) + "\n")
    rows = run_resumable(episode, tasks, _key, log,
                         lambda row: row.get("physics") == physics_key(row["terrain"])
                         and row.get("demonstrator") == Scripted.version, workers, "scripted variants")
    cells = []
    for t in terrains:
        today = [r for r in rows if r["terrain"] == t and r["variant"] == "today"]
        for name, overrides in everything.items():
            mine = [r for r in rows if r["terrain"] == t and r["variant"] == name]
            d = paired_difference(mine, today)
            cells.append({"terrain": t, "variant": name, "overrides": overrides, "n": len(mine),
                          "success": _rate([r["success"] for r in mine]), "jam": _rate([r["jammed"] for r in mine]),
                          "mean_steps": float(np.mean([r["steps"] for r in mine])),
                          "return_mean": float(np.mean([r["return"] for r in mine])),
                          "mean_max_contact_force_N": float(np.mean([r["max_contact_force_N"] for r in mine])),
                          "difference_to_today": d["mean"], "difference_ci95": [d["ci_low"], d["ci_high"]],
                          "better_on_seeds": d["a_better"]})
    # The episodes themselves are in the log beside it (one copy, the one a rerun resumes from).
    report = {"scale": scale, "seeds": seeds, "terrains": list(terrains), "cells": cells, "episode_log": str(log)}
    write_json_atomic(out / "scripted_variants.json", report)
    for c in cells:
        lo, hi = c["difference_ci95"]
        s, j = c["success"], c["jam"]
        print(f"{c['terrain']:17s} {c['variant']:8s} success {s['rate']:.2f} [{s['ci95'][0]:.2f}, {s['ci95'][1]:.2f}]"
              f", jams {j['rate']:.2f}, steps {c['mean_steps']:5.1f}, return {c['return_mean']:7.1f}, "
              f"- today {c['difference_to_today']:+.1f} [{lo:+.1f}, {hi:+.1f}]")
    return report


def variant(text: str) -> tuple[str, dict]:
    try:
        return named_fields(text, "--variant", """'no_stall={"stall_window_steps": 0}'""", reserved=("today",))
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="full")
    ap.add_argument("--out", type=Path, default=Path(__file__).with_suffix(""))
    ap.add_argument("--workers", type=int, default=0, help="tasks at once (0: the CPUs this process may use)")
    ap.add_argument("--terrain", action="append", help="a terrain id (repeatable; default: the scale's)")
    ap.add_argument("--today-from", type=Path, help="a check-sim episode log (.episodes.jsonl) holding today's "
                                                    "scripted episodes on these seeds")
    ap.add_argument("--first-seed", type=int, default=CHECK_SIM_SCRIPTED_SEED,
                    help="the first of the seeds (default: check-sim's; others screen variants on other beds)")
    ap.add_argument("--variant", type=variant, action="append", help="NAME=JSON of ScriptedRules fields (repeatable)")
    a = ap.parse_args()
    main(a.scale, a.out, a.workers or default_workers(), a.terrain, dict(a.variant) if a.variant else None,
         a.today_from, a.first_seed)

"""Issue 4's reward-scale question at the paper's scale, on offline.py's and online.py's run folder.

The reference scales rewards by 1000 / (max - min trajectory return). One jammed
demonstration sets that range: sand's data (one jam) and the union the general policy
trains on get 1.03, the rigid terrains' data 6.5-12.0, and the advantage weights
exp(beta A) clip for 2-3% of a batch against 29-30%. Each variant retrains one kind of
policy with another `IQLConfig.reward_scaling`, everything else as in the paper preset
(same encoders, data, 20 000 updates, 3 training seeds), and evaluates it on the shared
evaluation seeds, paired with the reference-scale checkpoints' trials:

    sand_unjammed      sand's IQL, scale from the unjammed demos (12.6 instead of 1.03)
    pea_none           pea pebbles' IQL, scale 1 (instead of 11.4): a softer specialist
    general_unjammed   the general IQL, scale from the unjammed demos (6.3 instead of 1.03),
                       on every terrain including the held-out one

    python docs/results/paper-scale/scale.py RUN OUT --per-terrain docs/results/paper-scale/cells.json
        --online docs/results/paper-scale/online/cells.json [--variants ...] [--trials 10] [--summarize]

Checkpoints go to RUN/ablations/reward_scale/VARIANT/seedS. Each variant is trained, then
evaluated 3 trials per seed on its terrains, then the rest; OUT gets trials.jsonl (a rerun
resumes), cells.json, summary.json and table.md.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from offline import TABLE_HEADER, arguments, cell_trials, logged_trials, open_run, paired_row, table_row

from excavrl.learning.checkpoint import latest_checkpoint
from excavrl.learning.iql import dataset_reward_scale
from excavrl.pipeline.evaluate import eval_seeds, evaluate_cells
from excavrl.pipeline.jobs import run_train_job
from excavrl.pipeline.policies import checkpoint_spec
from excavrl.report.stats import cell_stats, paired_difference
from excavrl.runtime.parallel import run_tasks
from excavrl.runtime.provenance import versions, write_json_atomic

# variant -> (policy kind, its training terrain (None: all), reward_scaling, the reference method it pairs with)
VARIANTS = {
    "sand_unjammed": ("iql", "sand", "unjammed_range", "iql"),
    "pea_none": ("iql", "pea_pebbles", "none", "iql"),
    "general_unjammed": ("general", None, "unjammed_range", "general"),
}


def main() -> None:
    ap = arguments(__doc__)
    ap.add_argument("--per-terrain", required=True, help="offline.py's cells.json (per-terrain IQL and BC trials)")
    ap.add_argument("--online", required=True, help="online.py's cells.json (general and demonstrator trials)")
    ap.add_argument("--variants", default=",".join(VARIANTS), help="which variants, comma-separated, in order")
    args = ap.parse_args()
    variants = args.variants.split(",")
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        ap.error(f"unknown variant(s) {', '.join(unknown)}; valid: {', '.join(VARIANTS)}")
    out, pipe, z = open_run(args)
    c = pipe.cfg
    log = out / "trials.jsonl"

    def folder(variant: str, seed: int) -> Path:
        return pipe.out / "ablations" / "reward_scale" / variant / f"seed{seed}"

    def terrains_of(variant: str) -> tuple[str, ...]:
        terrain = VARIANTS[variant][1]
        return c.training_terrains + c.held_out_terrains if terrain is None else (terrain,)

    def cells(variant: str) -> dict:
        return {(t, variant, s): (t, checkpoint_spec(folder(variant, s), z[t]), s)
                for t in terrains_of(variant) for s in c.train_seeds}

    for v in [] if args.summarize else variants:
        kind, terrain, scaling, _ = VARIANTS[v]
        tasks = [dataclasses.replace(job, dest=str(folder(v, s)), settings={**job.settings, "reward_scaling": scaling})
                 for s in c.train_seeds if (job := pipe.train_task(kind, terrain, s))]
        run_tasks(run_train_job, tasks, args.workers, f"{v}: train", on_result=print, start_method="forkserver")
        for trials in dict.fromkeys((min(3, args.trials), args.trials)):
            evaluate_cells(cells(v), eval_seeds(trials), args.workers, f"{v}: {trials} trials", log=log)

    logged = logged_trials(log)
    reference = json.loads(Path(args.per_terrain).read_text())
    for t, row in json.loads(Path(args.online).read_text()).items():
        reference.setdefault(t, {}).update(row)
    table: dict = {}
    summary = {"config": c.to_dict(), "versions": versions(), "trials_per_cell_and_seed_asked": args.trials,
               "variants": {}, "cells": {}, "paired": {}}
    lines, shown = list(TABLE_HEADER), set()
    pair_lines = ["", "Paired by evaluation seed (the mean over training seeds on each seed, variant minus the "
                  "reference scale's policy, and minus BC; bootstrap over the evaluation seeds):", "",
                  "| terrain: variant - b | seeds | return: mean [95% CI] | median | variant better on |",
                  "|---|---:|---:|---:|---:|"]
    for v in VARIANTS:
        if not all(latest_checkpoint(folder(v, s)) is not None for s in c.train_seeds):
            continue
        kind, terrain, scaling, ref = VARIANTS[v]
        eps = [ep for t in ((terrain,) if terrain else c.training_terrains) for ep in pipe.episodes(t)]
        summary["variants"][v] = {"kind": kind, "reward_scaling": scaling,
                                  "reward_scale": dataset_reward_scale(eps, scaling),
                                  "reference_reward_scale": dataset_reward_scale(eps, "trajectory_range")}
        for (t, _, _), spec in cells(v).items():
            table.setdefault(t, {}).setdefault(v, []).extend(cell_trials(logged, spec, args.trials))
        for t in terrains_of(v):
            mine = table[t][v]
            for method, trials in ((v, mine), (ref, reference.get(t, {}).get(ref, [])),
                                   ("bc", reference.get(t, {}).get("bc", []))):
                if trials and (t, method) not in shown:
                    shown.add((t, method))
                    st = cell_stats(trials)
                    summary["cells"].setdefault(t, {})[method] = st
                    lines.append(table_row(t, method, st))
            for other in dict.fromkeys((ref, "bc")):
                p = paired_difference(mine, reference.get(t, {}).get(other, []))
                if p is not None:
                    summary["paired"][f"{t}: {v} - {other}"] = p
                    pair_lines.append(paired_row(f"{t}: {v} - {other}", p))
    write_json_atomic(out / "cells.json", table)
    write_json_atomic(out / "summary.json", summary)
    lines += pair_lines
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print(json.dumps(summary["variants"], indent=1))
    print("\n".join(lines))


if __name__ == "__main__":
    main()

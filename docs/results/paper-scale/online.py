"""Issue 4's online and general-policy claims at the paper's scale, on offline.py's run folder.

offline.py trained and evaluated the per-terrain IQL and BC policies; this script runs the
rest of the paper preset's learning on the same run folder, through the pipeline's own
jobs and folders (`Pipeline.train_task`, `Pipeline.finetune_task`, so `reproduce` later
finds them done): the data stage (it adds fragmented rocks' 10 scripted demos, its
z_demo; the encoders and offline policies do not depend on them), the general IQL policy
for the three training seeds, online fine-tuning of the per-terrain IQL policies on their
terrains and of the general policy on the held-out terrain (20 episodes each), and the
evaluation on the 10 shared evaluation seeds. Phases, most telling first, so a run cut
short still has its early claims complete:

    1. general IQL trained; evaluated on the held-out terrain (all trials)
    2. per-terrain IQL fine-tuned; iql_finetuned 3 trials per seed; general on the
       training terrains 3 trials per seed
    3. iql_finetuned, all trials
    4. the demonstrators (scripted, simulated teleop) on the training terrains and
       vertical downward on every terrain, on the same evaluation seeds (paired with the
       policies: on a particle terrain the bed moves a return more than methods differ)
    5. general fine-tuned on the held-out terrain; general_finetuned there, all trials
    6. general on the training terrains, all trials

    python docs/results/paper-scale/online.py RUN OUT --per-terrain docs/results/paper-scale/cells.json
        [--trials 10] [--workers 2] [--phases 1,2,3,4,5,6] [--summarize]

OUT gets trials.jsonl (every trial as it finishes; a rerun resumes), cells.json,
summary.json and table.md: per terrain every method with finished checkpoints, beside the
per-terrain IQL and BC of `--per-terrain` (offline.py's cells.json, the same evaluation
seeds and checkpoints) and the datasets' demonstrations; and paired by evaluation seed:
iql_finetuned - iql, general - iql, general_finetuned - general, and IQL (offline and
fine-tuned) minus each demonstrator.
"""

from __future__ import annotations

import json
from pathlib import Path

from offline import TABLE_HEADER, arguments, cell_trials, demo_stats, logged_trials, open_run, paired_row, table_row

from excavrl.learning.checkpoint import latest_checkpoint
from excavrl.pipeline.evaluate import eval_seeds, evaluate_cells
from excavrl.pipeline.jobs import run_finetune_job, run_train_job
from excavrl.pipeline.policies import checkpoint_spec
from excavrl.report.stats import cell_stats, paired_difference
from excavrl.runtime.parallel import run_tasks
from excavrl.runtime.provenance import versions, write_json_atomic


def main() -> None:
    ap = arguments(__doc__)
    ap.add_argument("--per-terrain", required=True, help="offline.py's cells.json (per-terrain IQL and BC trials)")
    ap.add_argument("--phases", default="1,2,3,4,5,6", help="which phases to run, comma-separated")
    args = ap.parse_args()
    out, pipe, z = open_run(args)
    c = pipe.cfg
    log = out / "trials.jsonl"
    all_terrains = c.training_terrains + c.held_out_terrains

    def folder(method: str, terrain: str, seed: int) -> Path:
        return pipe.policy_dir(method, None if method == "general" else terrain, seed)

    def cells(method: str, terrains) -> dict:
        return {(t, method, s): (t, checkpoint_spec(folder(method, t, s), z[t]), s)
                for t in terrains for s in c.train_seeds}

    def baselines() -> dict:
        runs = {(t, f"demos_{src}", None): (t, {"kind": "demonstrator", "name": src}, None)
                for t in c.training_terrains for src in ("scripted", "teleop")}
        runs.update({(t, "vertical_downward", None): (t, {"kind": "baseline", "name": "vertical_downward"}, None)
                     for t in all_terrains})
        return runs

    def evaluate(method: str, terrains, trials: int) -> None:
        evaluate_cells(cells(method, terrains), eval_seeds(trials), args.workers,
                       f"{method} on {', '.join(terrains)}, {trials} trials", log=log)

    def finetune(kind: str, terrains) -> None:
        jobs = [(t, s) for s in c.train_seeds for t in terrains]
        tasks = [pipe.finetune_task(kind, t, s) for t, s in jobs]
        run_tasks(run_finetune_job, tasks, args.workers, f"fine-tune {kind}", on_result=print,
                  start_method="forkserver")

    phases = set() if args.summarize else {int(p) for p in args.phases.split(",")}
    first = min(3, args.trials)
    if 1 in phases:
        tasks = [pipe.train_task("general", None, s) for s in c.train_seeds]
        run_tasks(run_train_job, tasks, args.workers, "general IQL", on_result=print, start_method="forkserver")
        evaluate("general", c.held_out_terrains, args.trials)
    if 2 in phases:
        finetune("iql", c.training_terrains)
        evaluate("iql_finetuned", c.training_terrains, first)
        evaluate("general", c.training_terrains, first)
    if 3 in phases:
        evaluate("iql_finetuned", c.training_terrains, args.trials)
    if 4 in phases:
        evaluate_cells(baselines(), eval_seeds(args.trials), args.workers, "demonstrators and vertical downward",
                       log=log)
    if 5 in phases:
        finetune("general", c.held_out_terrains)
        evaluate("general_finetuned", c.held_out_terrains, args.trials)
    if 6 in phases:
        evaluate("general", c.training_terrains, args.trials)

    def finished(method: str, t: str, s: int) -> bool:
        f = folder(method, t, s)
        return (f / "done.json").exists() if method.endswith("_finetuned") else latest_checkpoint(f) is not None

    wanted = baselines()
    for method, terrains in (("iql_finetuned", c.training_terrains), ("general", all_terrains),
                             ("general_finetuned", c.held_out_terrains)):
        ready = [t for t in terrains if all(finished(method, t, s) for s in c.train_seeds)]
        wanted.update(cells(method, ready))
    logged = logged_trials(log)
    table: dict = {t: {} for t in all_terrains}
    for (t, m, _), spec in wanted.items():
        trials = cell_trials(logged, spec, args.trials)
        if trials:
            table[t].setdefault(m, []).extend(trials)
    for t, row in json.loads(Path(args.per_terrain).read_text()).items():
        table.setdefault(t, {}).update({m: row[m] for m in ("iql", "bc") if m in row})
    write_json_atomic(out / "cells.json", table)

    summary = {"config": c.to_dict(), "versions": versions(), "trials_per_cell_and_seed_asked": args.trials,
               "z_demo": z, "per_terrain_cells": args.per_terrain, "cells": {}, "paired": {}}
    lines = list(TABLE_HEADER)
    order = ("iql", "iql_finetuned", "general", "general_finetuned", "bc", "demos_scripted", "demos_teleop",
             "vertical_downward")
    for t in all_terrains:
        rows = {m: cell_stats(table[t][m]) for m in order if table[t].get(m)}
        if t in c.training_terrains:
            for src in ("scripted", "teleop"):
                rows[f"demos_{src} (dataset)"] = demo_stats(pipe.episodes(t, src))
        summary["cells"][t] = rows
        lines += [table_row(t, m, st) for m, st in rows.items()]
    lines += ["", "Paired by evaluation seed (the mean over training seeds on each seed, a minus b; bootstrap over "
              "the evaluation seeds):", "", "| terrain: a - b | seeds | return: mean [95% CI] | median | a better on |",
              "|---|---:|---:|---:|---:|"]
    pairs = [(t, "iql_finetuned", "iql") for t in c.training_terrains]
    pairs += [(t, "general", "iql") for t in c.training_terrains]
    pairs += [(t, "general_finetuned", "general") for t in c.held_out_terrains]
    pairs += [(t, m, f"demos_{src}") for t in c.training_terrains for m in ("iql", "iql_finetuned")
              for src in ("scripted", "teleop")]
    for t, a, b in pairs:
        p = paired_difference(table[t].get(a, []), table[t].get(b, []))
        if p is None:
            continue
        summary["paired"][f"{t}: {a} - {b}"] = p
        lines.append(paired_row(f"{t}: {a} - {b}", p))
    write_json_atomic(out / "summary.json", summary)
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

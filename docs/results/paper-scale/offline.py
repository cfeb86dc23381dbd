"""Issue 4's offline claims on the paper-scale datasets, as a part of the paper preset run on its own.

The paper preset (`excavrl reproduce --preset paper`) needed about 5 hours on a 2-core
Intel Xeon @ 2.00 GHz with the previous physics (2026-12-16). This script runs its offline part on the same run folder: per-terrain IQL and BC for the
three training seeds with the paper preset's settings, in the pipeline's own folders and
through the pipeline's own training job (so `reproduce` later finds them done), then
evaluates both on the 10 shared evaluation seeds per terrain. Fine-tuning and the general
policy are left to the full preset.

    python docs/results/paper-scale/offline.py RUN OUT [--trials 10] [--workers 2]

RUN: a paper-preset run folder (the pipeline may stop once the training terrains' episodes
are in: the data stage is finished here without the held-out terrain's demos, which only
the general policy needs, and the encoders are trained as the pipeline would). OUT gets
trials.jsonl (every trial, appended as it finishes; rerunning resumes), cells.json,
summary.json (cell statistics beside the datasets' own demonstration statistics) and
table.md. The trainings are the pipeline's own jobs (`Pipeline.train_task`).
"""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path

import numpy as np

from excavrl.pipeline.config import preset
from excavrl.pipeline.evaluate import eval_seeds, evaluate_cells, trial_key
from excavrl.pipeline.jobs import run_train_job
from excavrl.pipeline.policies import checkpoint_spec
from excavrl.pipeline.reproduce import Pipeline
from excavrl.report.stats import cell_stats, paired_difference
from excavrl.runtime.episode_log import read_log
from excavrl.runtime.parallel import run_tasks
from excavrl.runtime.provenance import versions, write_json_atomic

METHODS = ("iql", "bc")


def demo_stats(episodes) -> dict:
    """The demonstrations' own averages, measured like a trial (duration at 10 Hz, |F_xz| per step)."""
    trials = [{"return": ep.episode_return, "jammed": ep.jammed, "success": ep.success, "train_seed": None,
               "duration_s": 0.1 * ep.length,
               "mean_contact_force_N": float(np.mean(np.hypot(ep.infos["wrench"][1:, 0], ep.infos["wrench"][1:, 1]))),
               "max_contact_force_N": float(ep.infos["max_contact_force_N"][-1])} for ep in episodes]
    return cell_stats(trials)


TABLE_HEADER = ("| terrain | method | n | return mean ± std | return IQM | success | jams | duration (s) | "
                "mean force (N) | max force (N) |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|")


def table_row(terrain: str, method: str, st: dict) -> str:
    """One row of TABLE_HEADER's table from `cell_stats` (or `demo_stats`)."""
    f = {k: "-" if v is None else f"{v:.{2 if k in ('duration_mean_s', 'success_rate') else 1}f}"
         for k, v in st.items() if isinstance(v, float | None)}
    return (f"| {terrain} | {method} | {st['n']} | {f['return_mean']} ± {f['return_std']} | {f['return_iqm']} | "
            f"{f['success_rate']} | {st['n_jammed']} | {f['duration_mean_s']} | {f['contact_force_mean_N']} | "
            f"{f['max_contact_force_max_N']} |")


def paired_row(terrain: str, p: dict) -> str:
    """One row of a paired comparison (`stats.paired_difference`)."""
    n = len(p["diff"])
    return (f"| {terrain} | {n} | {p['mean']:+.1f} [{p['ci_low']:+.1f}, {p['ci_high']:+.1f}] | {p['median']:+.1f} | "
            f"{p['a_better']} of {n} |")


def logged_trials(log: Path) -> dict[str, dict]:
    """The trials an evaluation log holds, by task key (torn lines skipped: `read_log`)."""
    return {key: {k: v for k, v in row.items() if k != "task_key"} for key, row in read_log(log).items()}


def cell_trials(logged: dict[str, dict], cell: tuple, trials: int) -> list[dict]:
    """The logged trials of one cell (terrain, policy spec, training seed) on the first `trials`
    evaluation seeds, in seed order, each marked with its training seed."""
    terrain, spec, train_seed = cell
    return [{**logged[key], "train_seed": train_seed} for seed in eval_seeds(trials)
            if (key := trial_key((terrain, spec, seed))) in logged]


def arguments(doc: str) -> argparse.ArgumentParser:
    """The command line this script and online.py share: RUN OUT and how to run."""
    ap = argparse.ArgumentParser(description=doc.splitlines()[0])
    ap.add_argument("run")
    ap.add_argument("out")
    ap.add_argument("--trials", type=int, default=10)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--summarize", action="store_true",
                    help="train and run nothing: summarize the trials the log holds so far (a run still going)")
    ap.add_argument("--preset", default="paper", help="the run's preset (tiny: to try this script in a minute)")
    return ap


def open_run(args, cfg=None) -> tuple[Path, Pipeline, dict[str, list[float]]]:
    """OUT (made), the pipeline on RUN with its data and encoders stages done (collected,
    or resumed: they set the run's seeds and hashes), and each terrain's test-time z_demo."""
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    pipe = Pipeline(cfg or preset(args.preset), Path(args.run), workers=args.workers)
    pipe.data()
    pipe.encoders()
    c = pipe.cfg
    return out, pipe, {t: pipe.z_demo(t) for t in c.training_terrains + c.held_out_terrains}


def main() -> None:
    args = arguments(__doc__).parse_args()
    out, pipe, z_demo = open_run(args, dataclasses.replace(preset(args.preset), held_out_terrains=()))
    c = pipe.cfg
    jobs = [(m, t, s) for m in METHODS for s in c.train_seeds for t in c.training_terrains]
    tasks = [pipe.train_task(m, t, s) for m, t, s in jobs]
    if not args.summarize:
        run_tasks(run_train_job, tasks, args.workers, "IQL and BC per terrain", on_result=print,
                  start_method="forkserver")

    cells = {}
    for t in c.training_terrains:
        for m in METHODS:
            for s in c.train_seeds:
                cells[(t, m, s)] = (t, checkpoint_spec(pipe.policy_dir(m, t, s), z_demo[t]), s)
    # A few trials first, then the rest: a run cut short leaves every cell with some trials.
    if args.summarize:
        logged = logged_trials(out / "trials.jsonl")
        trials = {k: cell_trials(logged, cell, args.trials) for k, cell in cells.items()}
    else:
        for n in sorted({min(3, args.trials), args.trials}):
            trials = evaluate_cells(cells, eval_seeds(n), args.workers, f"evaluate {n} trials per cell",
                                    log=out / "trials.jsonl")
    table: dict = {t: {} for t in c.training_terrains}
    for (t, m, _), tr in trials.items():
        table[t].setdefault(m, []).extend(tr)
    write_json_atomic(out / "cells.json", table)
    summary = {"config": c.to_dict(), "versions": versions(), "trials_per_cell_and_seed_asked": args.trials,
               "cells": {}}
    lines = list(TABLE_HEADER)
    for t in c.training_terrains:
        rows = {m: cell_stats(table[t][m]) for m in METHODS}
        for src in ("scripted", "teleop"):
            rows[f"demos_{src} (dataset)"] = demo_stats(pipe.episodes(t, src))
        summary["cells"][t] = rows
        lines += [table_row(t, m, st) for m, st in rows.items()]
    lines += ["", "Paired by evaluation seed (the mean over training seeds on each seed, IQL minus BC; "
              "bootstrap over the evaluation seeds):", "",
              "| terrain | seeds | IQL - BC return: mean [95% CI] | median | IQL better on |",
              "|---|---:|---:|---:|---:|"]
    summary["paired_iql_minus_bc"] = {}
    for t in c.training_terrains:
        p = paired_difference(table[t]["iql"], table[t]["bc"])
        if p is None:
            continue
        summary["paired_iql_minus_bc"][t] = {**{k: v for k, v in p.items() if k != "a_better"},
                                            "iql_better": p["a_better"]}
        lines.append(paired_row(t, p))
    write_json_atomic(out / "summary.json", summary)
    (out / "table.md").write_text("\n".join(lines) + "\n")
    print("\n".join(lines))


if __name__ == "__main__":
    main()

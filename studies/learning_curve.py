"""How many offline IQL updates are enough? Return on evaluation beds against the update count.

    python studies/learning_curve.py --scale full --workers 2 --out studies/learning_curve

One `excavrl reproduce` run per update count (`OUT/iql-<N>/`), each the paper preset
restricted to two training terrains (sand, and wood blocks, the fastest rigid terrain),
per-terrain IQL only, no held-out terrain, no filmstrips. The runs share one data stage
and one encoders stage: the later runs start from copies of the first run's (the stage
hashes check that their inputs are the same), so only the IQL policies and their
evaluation differ. The actor's cosine schedule runs over each run's own length (as in the
reference learner), so every count is a run of its own, not a checkpoint of a longer one.

full: 10k, 20k, 50k and 100k updates, training seeds 0-2, 10 trials per seed and cell on
the evaluation beds (30 per cell). tiny: the tiny preset's sand at 20 and 40 updates.

Each run resumes where it stopped (reproduce's stages and checkpoints), so the study can be
run in pieces; OUT/learning_curve.json is rewritten after every finished count, its verdict
read from the counts finished so far (`complete` says when that is all of them). Every
finished count also leaves a record small enough to commit, OUT/record/iql-<N>/ (its
results, configuration and encoder diagnostics): `--measured DIR` takes the counts recorded
in DIR instead of running them again, after checking that they were measured with this
configuration, the same training data and the same encoders to the last digit (encoders
retrained from the same data and seeds on one CPU model are; on another they are not).

The rule that reads the curve (`RULE`) was fixed before any full run (issue "evidence a
reviewer accepts", item 4).
"""

from __future__ import annotations

import argparse
import json
import shutil
from pathlib import Path

import numpy as np

from excavrl.pipeline.config import load_config, preset_path
from excavrl.pipeline.reproduce import Pipeline
from excavrl.report.stats import cell_stats, paired_difference
from excavrl.runtime.files import write_json_atomic

# scale -> (preset, overrides, update counts)
SCALES = {
    "full": ("paper", {"training_terrains": ["sand", "wood_blocks"], "held_out_terrains": [], "train_seeds": [0, 1, 2],
                       "eval_trials": 10, "methods": ["iql"], "filmstrips": False},
             (10_000, 20_000, 50_000, 100_000)),
    "tiny": ("tiny", {"held_out_terrains": [], "methods": ["iql"], "filmstrips": False, "ablations": []}, (20, 40)),
}
RULE = ("A count N is enough when, on every terrain, no larger measured count beats it by a paired IQM "
        "difference (the same evaluation seeds) whose 95% interval lies above zero; the paper preset uses the "
        "smallest enough count. When every count below the largest is beaten, the curve is still rising at its "
        "largest count and no count is enough (null); a count whose intervals cannot be computed (under 2 "
        "evaluation seeds) is not enough either.")
SHARED_STAGES = ("data", "encoders")  # what every count's run computes alike
RECORD_FILES = {"results.json": "results.json", "config.json": "config.json",
                "encoders/diagnostics.json": "encoder-diagnostics.json"}  # run file -> record file


def config_for(scale: str, steps: int, ablations: list[str] | None):
    """The ReproduceConfig of one point of the curve."""
    name, overrides, _ = SCALES[scale]
    fields = {**overrides, "iql_steps": steps}
    if ablations is not None:
        fields["ablations"] = ablations
    return load_config(preset_path(name), [f"{k}={json.dumps(v)}" for k, v in fields.items()])


def share_stages(first: Path, run: Path) -> None:
    """Start `run` from `first`'s data and encoders (nothing already in `run` is replaced)."""
    for stage in SHARED_STAGES:
        marker = first / "stages" / f"{stage}.json"
        if not marker.exists() or (run / "stages" / f"{stage}.json").exists():
            continue
        if (first / stage).exists():
            shutil.copytree(first / stage, run / stage, dirs_exist_ok=False)
        (run / "stages").mkdir(parents=True, exist_ok=True)
        shutil.copy2(marker, run / "stages" / f"{stage}.json")


def write_record(run: Path, dest: Path) -> None:
    """Copy what the curve reads from a finished count's run to `dest` (a few hundred kB)."""
    dest.mkdir(parents=True, exist_ok=True)
    for src, name in RECORD_FILES.items():
        shutil.copy2(run / src, dest / name)


def comparable_config(config: dict) -> dict:
    """A run's configuration without what may differ between counts of one curve (the update
    count, and where the shipped demonstrations were read from: the data's hash checks those)."""
    return {k: v for k, v in config.items() if k not in ("iql_steps", "demonstrations_from")}


def load_measured(folder: Path, configs: dict) -> dict[int, dict]:
    """The counts of `configs` recorded in folder/iql-<N>: {N: {"results", "encoders"}}, each
    checked to be that count's configuration."""
    measured = {}
    for n, cfg in configs.items():
        rec = folder / f"iql-{n}"
        if not (rec / "results.json").exists():
            continue
        missing = [name for name in RECORD_FILES.values() if not (rec / name).exists()]
        if missing:
            raise SystemExit(f"--measured {folder}: {rec} lacks {', '.join(missing)}; record a count with "
                             "the study itself (OUT/record/iql-<N>/), or remove the folder to run that count.")
        results = json.loads((rec / "results.json").read_text())
        want = comparable_config(json.loads(json.dumps(cfg.to_dict())))  # tuples as the record's lists
        got = comparable_config(results["config"])
        if got != want or results["config"]["iql_steps"] != n:
            diff = sorted(k for k in set(want) | set(got) if want.get(k) != got.get(k))
            raise SystemExit(f"--measured {folder}: iql-{n} was run with another configuration "
                             f"(differs in {', '.join(diff) or 'iql_steps'}); run that count again without it.")
        measured[n] = {"results": results, "encoders": json.loads((rec / "encoder-diagnostics.json").read_text())}
    return measured


def check_same_inputs(measured: dict[int, dict], results: dict, encoders: dict) -> None:
    """Refuse recorded counts whose training data or encoders are not those of the run made here."""
    for n, rec in sorted(measured.items()):
        data_then = rec["results"]["stage_hashes"]["training_data"]
        if data_then != results["stage_hashes"]["training_data"]:
            raise SystemExit(f"--measured: iql-{n} was trained on other data (hash {data_then}, here "
                             f"{results['stage_hashes']['training_data']}); rerun the whole curve without --measured.")
        if rec["encoders"]["reconstruction"] != encoders["reconstruction"]:
            raise SystemExit(f"--measured: iql-{n}'s encoders differ from the ones trained here (reconstruction "
                             f"{rec['encoders']['reconstruction']} against {encoders['reconstruction']}): "
                             "another CPU model or code version; rerun the whole curve without --measured.")


def curve_rows(results: dict[int, dict], methods: list[str]) -> list[dict]:
    """One row per (terrain, method, update count): the cell's statistics and per-seed means."""
    rows = []
    for steps, res in sorted(results.items()):
        for terrain, cells in res["cells"].items():
            for method in methods:
                trials = cells.get(method, {}).get("trials", [])
                if not trials:
                    continue
                s = cell_stats(trials)
                by_seed = {}
                for t in trials:
                    by_seed.setdefault(t["train_seed"], []).append(t["return"])
                rows.append({"terrain": terrain, "method": method, "iql_steps": steps, "n": s["n"],
                             "return_mean": s["return_mean"], "return_std": s["return_std"],
                             "return_iqm": s["return_iqm"], "return_iqm_ci": [s["return_iqm_ci_low"],
                                                                               s["return_iqm_ci_high"]],
                             "success_rate": s["success_rate"], "n_jammed": s["n_jammed"],
                             "seed_means": {str(k): float(np.mean(v)) for k, v in sorted(by_seed.items())}})
    return rows


def verdict(results: dict[int, dict], method: str = "iql") -> dict:
    """`RULE` over the counts in `results`: per pair (N, larger N') the paired IQM difference
    N' - N, and the smallest N that no larger count beats on any terrain."""
    counts = sorted(results)
    terrains = sorted({t for r in results.values() for t in r["cells"]})
    pairs, beaten, undecided = [], set(), set()
    for i, n in enumerate(counts):
        for m in counts[i + 1:]:
            for terrain in terrains:
                a = results[m]["cells"].get(terrain, {}).get(method, {}).get("trials", [])
                b = results[n]["cells"].get(terrain, {}).get(method, {}).get("trials", [])
                if not a or not b:
                    continue
                d = paired_difference(a, b)
                if d is None:
                    continue
                low, high = (None if not np.isfinite(v) else v for v in (d["iqm_ci_low"], d["iqm_ci_high"]))
                pairs.append({"terrain": terrain, "longer": m, "shorter": n, "iqm": d["iqm"],
                              "iqm_ci": [low, high], "n_seeds": len(d["seeds"])})
                if low is None:
                    undecided.add(n)  # too few evaluation seeds for an interval
                elif low > 0:
                    beaten.add(n)
    enough = [n for n in counts[:-1] if n not in beaten | undecided]
    return {"pairs": pairs, "enough": enough[0] if enough else None, "rule": RULE}


def figure(rows: list[dict], path: Path) -> None:
    """One panel per terrain: the cell's IQM and its 95% interval against the update count, each
    training seed's mean return as a thin line."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    terrains = sorted({r["terrain"] for r in rows})
    fig, axes = plt.subplots(1, len(terrains), figsize=(4.2 * len(terrains), 3.7), squeeze=False)
    for ax, terrain in zip(axes[0], terrains, strict=True):
        for method in sorted({r["method"] for r in rows}):
            mine = sorted((r for r in rows if r["terrain"] == terrain and r["method"] == method),
                          key=lambda r: r["iql_steps"])
            x = [r["iql_steps"] for r in mine]
            y = np.array([r["return_iqm"] for r in mine])
            low, high = (np.array([np.nan if r["return_iqm_ci"][i] is None else r["return_iqm_ci"][i] for r in mine])
                         for i in (0, 1))
            line = ax.errorbar(x, y, yerr=[y - low, high - y], marker="o", capsize=4,
                               label=f"{method} (IQM, 95% CI)")[0]
            for i, seed in enumerate(sorted({s for r in mine for s in r["seed_means"]})):
                ax.plot(x, [r["seed_means"].get(seed, np.nan) for r in mine], color=line.get_color(),
                        linewidth=0.7, alpha=0.6, marker=".", label="one training seed's mean" if i == 0 else None)
        ax.set_xscale("log")
        ax.set_title(terrain.replace("_", " "))
        ax.set_xlabel("offline IQL updates")
        ax.set_ylabel("return")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=len(labels), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.08, 1, 1))
    fig.savefig(path, dpi=120)
    plt.close(fig)


def write_report(out: Path, scale: str, counts, methods: list[str], results: dict[int, dict]) -> None:
    """OUT/learning_curve.json and its figure from the counts finished so far."""
    rows = curve_rows(results, methods)
    write_json_atomic(out / "learning_curve.json",
                      {"scale": scale, "counts": list(counts), "finished": sorted(results),
                       # the verdict reads the finished counts only: final once every count is
                       "complete": sorted(results) == sorted(counts),
                       "methods": methods, "rows": rows, "verdict": verdict(results),
                       # each count's code and package versions (counts read with --measured keep theirs)
                       "versions": {str(n): results[n]["versions"] for n in sorted(results)}})
    figure(rows, out / "learning_curve.png")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="tiny")
    ap.add_argument("--steps", help="comma list of update counts (default: the scale's)")
    ap.add_argument("--ablations", help="comma list of ablations trained and evaluated beside IQL at every count "
                                        "(e.g. iql_no_encoders; default: none)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reuse-other-code", action="store_true",
                    help="keep stages computed by another code version (reproduce's option): the counts then "
                         "share the first count's encoders even after the code changed")
    ap.add_argument("--measured", help="a folder of recorded counts (iql-<N>/ as the study writes under "
                                       "OUT/record/): those counts are read, not run again")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: write the report from the --measured counts alone (a partial curve)")
    ap.add_argument("--out", default=str(Path(__file__).with_suffix("")))
    args = ap.parse_args()
    counts = SCALES[args.scale][2]
    if args.steps:
        try:
            counts = tuple(sorted({int(s) for s in args.steps.split(",")}))
        except ValueError:
            ap.error(f"--steps {args.steps!r}: give whole numbers separated by commas, e.g. 10000,20000")
        if min(counts) < 1:
            ap.error(f"--steps {args.steps!r}: every count must be at least 1")
    if args.workers < 1:
        ap.error(f"--workers {args.workers}: give 1 or more")
    if args.report_only and not args.measured:
        ap.error("--report-only writes the report of recorded counts: give them with --measured DIR")
    ablations = args.ablations.split(",") if args.ablations else None
    out = Path(args.out)
    configs = {n: config_for(args.scale, n, ablations) for n in counts}  # every config checked before any run
    methods = ["iql", *(ablations or [])]
    measured = load_measured(Path(args.measured), configs) if args.measured else {}
    results = {n: rec["results"] for n, rec in measured.items()}
    to_run = [] if args.report_only else [n for n in counts if n not in measured]
    for n in to_run:
        run = out / f"iql-{n}"
        if n != to_run[0]:
            share_stages(out / f"iql-{to_run[0]}", run)
        print(f"learning curve: {n} updates in {run}", flush=True)
        Pipeline(configs[n], run, args.workers, log=lambda m: print(f"  {m}", flush=True),
                 reuse_other_code=args.reuse_other_code).run()
        results[n] = json.loads((run / "results.json").read_text())
        if n == to_run[0]:
            check_same_inputs(measured, results[n], json.loads((run / "encoders" / "diagnostics.json").read_text()))
        write_record(run, out / "record" / f"iql-{n}")
        write_report(out, args.scale, counts, methods, results)
    if not to_run:
        if not results:
            raise SystemExit(f"--measured {args.measured}: no recorded count (iql-<N>/results.json) of {list(counts)}.")
        write_report(out, args.scale, counts, methods, results)
    print(f"wrote {out / 'learning_curve.json'}")


if __name__ == "__main__":
    main()

"""Does another demo encoder serve the general policy better? Each variant's general policy
against a reference encoder's, paired by evaluation seed.

    python studies/encoder_variants.py --scale full --workers 2 \
        --variant 'action_response_16={"z_demo_dim": 16, "demo_decoder": "action_response"}' \
        --reference docs/results/ablations-10k/results.json

One `excavrl reproduce` run per variant (`OUT/<name>/`): the general policy (one IQL
policy for every training terrain, z_demo telling them apart) beside the same weights with
z_demo at the prior's mean (`general_zero_z_demo`) and with the other training terrain's
z_demo (`general_other_z_demo`, full scale), nothing else. A variant is
ReproduceConfig's encoder fields (`z_demo_dim`, `demo_decoder`) as JSON. The reference is
the same configuration with the preset's own encoders: a finished run's results.json
(`--reference`; its training data, seeds, update counts and trials must be this
configuration's, which is checked) or, without one, a run here (`OUT/reference/`). The
runs share the first run's data stage.

full: the paper preset on sand and wood blocks (the shipped demonstrations), encoders 2000
steps, IQL 10,000 updates (the ablations' and the learning curve's 10k configuration),
training seeds 0-2, 10 trials per seed and cell on the evaluation beds (30 per cell). tiny:
the tiny preset's sand, no held-out terrain.

The reading (`RULE`) was fixed before any full run (issue "evidence a reviewer accepts",
item 3). Writes OUT/encoder_variants.json.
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

# scale -> (preset, overrides, the default variants)
SCALES = {
    "full": ("paper", {"training_terrains": ["sand", "wood_blocks"], "held_out_terrains": [], "train_seeds": [0, 1, 2],
                       "iql_steps": 10_000, "eval_trials": 10, "methods": ["general"],
                       "ablations": ["general_zero_z_demo", "general_other_z_demo"], "filmstrips": False},
             {"action_response_16": {"z_demo_dim": 16, "demo_decoder": "action_response"}}),
    "tiny": ("tiny", {"held_out_terrains": [], "methods": ["general"], "ablations": ["general_zero_z_demo"],
                      "filmstrips": False},
             {"action_response_3": {"z_demo_dim": 3, "demo_decoder": "action_response"}}),
}
ENCODER_FIELDS = ("z_demo_dim", "demo_decoder")
BEFORE_FIELDS = {"z_demo_dim": 5, "demo_decoder": "next_context"}  # what a config without the fields ran
# The configuration a reference must share with the variants' runs (its encoder fields aside).
SAME = ("training_terrains", "scripted_episodes", "teleop_episodes", "demo_k", "train_seeds", "encoder_steps",
        "iql_steps", "eval_trials", "data_seed", "torch_threads")
ABLATED = {"general_zero_z_demo": "zeroed z_demo", "general_other_z_demo": "other terrain's z_demo"}
METHODS = ("general", *ABLATED)
RULE = ("Per terrain, the paired IQM difference variant - reference of the general policy's return over the "
        "evaluation seeds (each seed's mean over the training seeds), with its stratified bootstrap 95% interval: "
        "above zero, the variant's z_demo serves the general policy better on that terrain; below zero, worse; "
        "spanning zero, no difference the run resolves. Within each run, general - general_zero_z_demo says the "
        "same of z_demo against no z_demo, and general - general_other_z_demo of the terrain's own z_demo against "
        "another training terrain's (above zero: the policy acts on the terrain z_demo names). Jams are counted "
        "beside and judged apart. The product's demo encoder "
        "becomes a variant only if no terrain reads 'worse' here and its products-of-10 probe "
        "(studies/zdemo_target.py) is at least 0.81 on each of 3 seeds (the product's 0.73 plus twice the probe's "
        "resolution of about 0.04).")


def config_for(scale: str, fields: dict):
    name, overrides, _ = SCALES[scale]
    return load_config(preset_path(name), [f"{k}={json.dumps(v)}" for k, v in {**overrides, **fields}.items()])


def parse_variant(text: str) -> tuple[str, dict]:
    """NAME=JSON of encoder fields; an unknown field or a bad value fails here, before any run."""
    name, sep, body = text.partition("=")
    if not sep or not name.strip():
        raise ValueError(f"--variant {text!r}: write NAME='{{\"z_demo_dim\": 16}}'.")
    try:
        fields = json.loads(body)
    except json.JSONDecodeError as exc:
        raise ValueError(f"--variant {text!r}: the fields are not JSON ({exc}).") from None
    if not isinstance(fields, dict) or set(fields) - set(ENCODER_FIELDS):
        raise ValueError(f"--variant {text!r}: give a JSON object of {', '.join(ENCODER_FIELDS)}.")
    return name.strip(), fields


def check_reference(reference: dict, config: dict, run: dict | None = None) -> None:
    """Refuse a reference that trained or evaluated otherwise than the variants' `config`
    (before any run), or on other training data than the finished `run`."""
    got = reference["config"]
    differ = [k for k in SAME if list_or_value(config.get(k)) != list_or_value(got.get(k))]
    if run is not None and reference["stage_hashes"].get("training_data") != run["stage_hashes"]["training_data"]:
        differ.append("training data")
    if missing := [m for m in config["ablations"] if not any(m in cells for cells in reference["cells"].values())]:
        differ += [f"its {m} trials" for m in missing]
    if differ:
        raise ValueError(f"it differs from this study's runs in {', '.join(differ)}; give a run of "
                         "the same configuration with the reference encoders, or leave --reference out.")


def list_or_value(v):
    return list(v) if isinstance(v, tuple | list) else v


def cell_rows(name: str, res: dict) -> list[dict]:
    rows = []
    for terrain, cells in sorted(res["cells"].items()):
        for method in METHODS:
            trials = cells.get(method, {}).get("trials", [])
            if trials:
                s = cell_stats(trials)
                rows.append({"variant": name, "terrain": terrain, "method": method, "n": s["n"],
                             "return_mean": s["return_mean"], "return_std": s["return_std"],
                             "return_iqm": s["return_iqm"], "return_iqm_ci": [s["return_iqm_ci_low"],
                                                                               s["return_iqm_ci_high"]],
                             "success_rate": s["success_rate"], "n_jammed": s["n_jammed"]})
    return rows


def difference(a: list, b: list) -> dict | None:
    d = paired_difference(a, b) if a and b else None
    if d is None:
        return None
    low, high = (None if not np.isfinite(v) else v for v in (d["iqm_ci_low"], d["iqm_ci_high"]))
    reading = ("not resolved" if low is None or low <= 0 <= high else "better" if low > 0 else "worse")
    return {"iqm": d["iqm"], "iqm_ci": [low, high], "n_seeds": len(d["seeds"]), "reading": reading}


def differences(results: dict[str, dict]) -> list[dict]:
    """Each variant's general against the reference's, and each run's general against its z_demo ablations."""
    ref = results["reference"]["cells"]
    out = []
    for name, res in results.items():
        for terrain, cells in sorted(res["cells"].items()):
            general = cells.get("general", {}).get("trials", [])
            if name != "reference":
                d = difference(general, ref.get(terrain, {}).get("general", {}).get("trials", []))
                out.append({"variant": name, "terrain": terrain, "compared": "variant - reference", "difference": d})
            for method, what in ABLATED.items():
                if method in cells:
                    d = difference(general, cells[method]["trials"])
                    out.append({"variant": name, "terrain": terrain, "compared": f"general - {what}", "difference": d})
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scale", choices=sorted(SCALES), default="tiny")
    ap.add_argument("--variant", action="append", default=[], help="NAME=JSON of encoder fields (repeatable; "
                                                                    "default: the scale's)")
    ap.add_argument("--reference", help="results.json of a finished run of this configuration with the preset's "
                                        "encoders (default: run it here)")
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--reuse-other-code", action="store_true",
                    help="keep stages another code version computed (reproduce's option), e.g. a variant's "
                         "encoders and policies when only an ablation was added")
    ap.add_argument("--out", default=str(Path(__file__).with_suffix("")))
    args = ap.parse_args()
    if args.workers < 1:
        ap.error(f"--workers {args.workers}: give 1 or more")
    try:
        variants = dict(parse_variant(v) for v in args.variant) or SCALES[args.scale][2]
        configs = {name: config_for(args.scale, fields) for name, fields in variants.items()}
        reference = json.loads(Path(args.reference).read_text()) if args.reference else None
    except (ValueError, OSError) as exc:
        ap.error(str(exc))
    if reference is None:
        configs = {"reference": config_for(args.scale, {}), **configs}
    else:
        try:
            check_reference(reference, next(iter(configs.values())).to_dict())
        except (ValueError, KeyError) as exc:
            ap.error(f"--reference {args.reference}: {exc}")
    out = Path(args.out)
    results, first = {}, out / next(iter(configs))
    for name, cfg in configs.items():
        run = out / name
        if run != first and (first / "stages" / "data.json").exists() and not (run / "stages" / "data.json").exists():
            shutil.copytree(first / "data", run / "data")  # the shared data stage (the stage hash checks it)
            (run / "stages").mkdir(parents=True, exist_ok=True)
            shutil.copy2(first / "stages" / "data.json", run / "stages" / "data.json")
        print(f"encoder variants: {name} in {run}", flush=True)
        Pipeline(cfg, run, args.workers, log=lambda m: print(f"  {m}", flush=True),
                 reuse_other_code=args.reuse_other_code).run()
        results[name] = json.loads((run / "results.json").read_text())
    if reference is not None:
        try:
            check_reference(reference, next(iter(configs.values())).to_dict(), next(iter(results.values())))
        except ValueError as exc:
            ap.error(f"--reference {args.reference}: {exc}")
        results = {"reference": reference, **results}
    rows = [r for name, res in results.items() for r in cell_rows(name, res)]
    diffs = differences(results)
    write_json_atomic(out / "encoder_variants.json",
                      {"scale": args.scale, "variants": variants, "reference": args.reference or str(out / "reference"),
                       "reference_encoder": {k: results["reference"]["config"].get(k, v)
                                            for k, v in BEFORE_FIELDS.items()},
                      "rule": RULE, "cells": rows, "differences": diffs,
                       "versions": results[next(iter(configs))]["versions"]})
    for d in diffs:
        v = d["difference"]
        print(f"{d['terrain']:12s} {d['variant']:20s} {d['compared']:32s} "
              + ("-" if v is None else f"{v['iqm']:+.1f} [{v['iqm_ci'][0]}, {v['iqm_ci'][1]}] {v['reading']}"))
    print(f"wrote {out / 'encoder_variants.json'}")


if __name__ == "__main__":
    main()

"""The reproduction report: `write_report(out_dir)` turns `<out_dir>/results.json` into tables, figures,
report.md and a self-contained report.html, and checks the paper's claims one by one.

results.json (written by the pipeline; `validate_results` checks exactly this, every key
required, extra keys allowed and ignored):

    {
      "preset": str,                          # "quick", "paper", ...
      "config": {...},                        # the exact pipeline config, any JSON object
      "versions": {...},                      # package versions, git commit (runtime.provenance.versions())
      "terrains": {"training": [str, ...],    # e.g. sand, pea_pebbles, marble_chips, red_mulch, wood_blocks
                   "held_out": [str, ...]},   # e.g. fragmented_rocks
      "methods": [str, ...],                  # vertical_downward, fixed_action, demos_scripted, demos_teleop, bc, iql,
                                              # iql_finetuned, general, general_finetuned
      "cells": {terrain: {method: {           # terrain in terrains, method in methods; a method may be
          "n": int,                           # absent for a terrain (bc on fragmented_rocks); n == len(trials)
          "trials": [{"seed": int,            # evaluation seed (bed and first contact)
                      "train_seed": int|null, # training seed of the policy; null for baselines and demos
                      "return": float, "success": bool, "jammed": bool,
                      "steps": int,           # agent steps
                      "duration_s": float, "mean_contact_force_N": float, "max_contact_force_N": float}, ...]}}},
      "training_curves": {name: path},        # name e.g. "iql/sand/seed0"; path of a CSV relative to out_dir
                                              # with a 'step' column and loss columns (q_loss, v_loss, ...)
      "z_demo": {"points": [[float, ...], ...],   # one z_demo per demo subset, all of one length (5 in
                 "terrains": [str, ...],          # the paper's config); the terrain of each point
                 "probe_accuracy": float|null,    # terrain classification accuracy from z_demo of one demo
                 "products_probe_accuracy": float|null,  # optional: from products of products_k demos
                 "products_k": int|null} | null,         # (what the policy sees)
      "filmstrips": {terrain: {method: path}},    # PNGs relative to out_dir (vertical_downward, iql)
      "wall_time_s": {stage: float},          # this run's time per stage
      "resumed_stages": [str, ...],           # optional: stages that kept an earlier run's finished work
      "skipped_stages": [str, ...],           # optional: stages an earlier run had done (wall_time_s is its)
      "peak_rss_MB": float|null,              # the run's processes (pipeline and workers) together, PSS, MB
      "stage_code": {stage: {"source_hash": str, "commit": str|null, "dirty": bool|null} | null},
                                              # optional: the code version each stage was computed by
      "hardware": {...}                       # optional: the CPU it ran on (runtime.provenance.hardware())
    }

Numbers must be finite; forces and durations >= 0. Missing *inputs* (an empty
training_curves, z_demo null, a picture or CSV not on disk, a method absent on a terrain)
are not errors: that figure or cell is skipped and the reason recorded under "skipped".

Outputs in out_dir: table2.md/.csv, table3.md/.csv, figures/*.png, report.md,
report.html, report.json (cell statistics, claims, skipped). Every file is written to a
temporary name and renamed, so no half-written file is ever read as a result; a figure
skipped this time has its older PNG removed, so no stale picture is presented either.
How each number is computed: docs/report.md and `excavrl.report.stats`.
"""

from __future__ import annotations

import base64
import html
import json
import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ..runtime.files import write_atomic
from . import figures as fg
from .stats import (
    BOOT_SEED,
    N_BOOT,
    all_cell_stats,
    jamming_free_difference,
    paired_difference,
    pooled_trials,
    wilson_ci,
)
from .tables import METHOD_LABELS, METHODS, table2, table3, table4, write_table

RESULTS_FILE = "results.json"
FIGURES_DIR = "figures"
RIGID_TERRAINS = ("pea_pebbles", "marble_chips", "red_mulch", "wood_blocks", "fragmented_rocks")
JAM_RATE_JAMS = 0.8  # claim 1: vertical downward "jams" on a terrain at this jam rate or above
MOST = 0.8  # claims 1 and 3: the fraction of terrains that must agree (4 of 5)
FINETUNE_FRACTION = 0.6  # claim 4: fine-tuning must improve this fraction of the terrains (3 of 5)
# Claim 5: a policy "serves" a terrain with no jam and a success rate at least the better
# demonstration source's there, capped at this: the policy must do as well as the best data
# it learnt from; a fixed 0.8 is out of reach where the demonstrators reach 0.3-0.6.
SERVES_MIN_SUCCESS = 0.8
DEMOS = fg.DEMOS
JAM_FREE_POLICIES = ("iql", "iql_finetuned")  # claim 6: the learned policies compared with the demonstrations

# Decided before any run was judged by them (docs/report.md, 'The claims and their verdicts'):
MIN_PAIRED_SEEDS = 5  # a paired comparison on fewer evaluation seeds decides nothing
MIN_RATE_TRIALS = 10  # "no jam" needs at least this many trials (the paper's trials per cell)

HOLDS = "holds"
FAILS = "does not hold"
INCONCLUSIVE = "inconclusive"  # the interval spans the decision, or too few trials
NOT_MEASURED = "not measured"
VERDICTS = (HOLDS, FAILS, INCONCLUSIVE, NOT_MEASURED)

# One comparison's outcome (per terrain): won, lost, undecided by the data, or not run.
WIN, LOSS, OPEN = "win", "loss", "open"

TRIAL_FIELDS = {"seed": "int", "train_seed": "int|null", "return": "number", "success": "bool", "jammed": "bool",
                "steps": "int", "duration_s": "number>=0", "mean_contact_force_N": "number>=0",
                "max_contact_force_N": "number>=0"}


class ResultsError(ValueError):
    """results.json is missing a key or holds a value of the wrong kind; the message names the key."""


# ---------------------------------------------------------------- loading and validation

def _is(kind: str, v) -> bool:
    number = isinstance(v, int | float) and not isinstance(v, bool) and math.isfinite(v)
    return {"str": isinstance(v, str), "dict": isinstance(v, dict), "list": isinstance(v, list),
            "bool": isinstance(v, bool), "int": isinstance(v, int) and not isinstance(v, bool),
            "int|null": v is None or (isinstance(v, int) and not isinstance(v, bool)),
            "number": number, "number>=0": number and v >= 0, "number|null": v is None or number}[kind]


class _Checker:
    def __init__(self, source: str):
        self.source = source

    def fail(self, message: str):
        raise ResultsError(f"{self.source}: {message}. The schema is in the docstring of "
                           "excavrl.report.report; rerun the pipeline to rewrite the file.")

    def get(self, obj: dict, key: str, where: str, kind: str):
        name = f"{where}.{key}" if where else key
        if key not in obj:
            self.fail(f"missing key '{name}' (expected {kind})")
        value = obj[key]
        if not _is(kind, value):
            self.fail(f"'{name}' must be {kind}, got {json.dumps(value)[:80]} ({type(value).__name__})")
        return value

    def items(self, values: list, where: str, kind: str) -> list:
        for i, v in enumerate(values):
            if not _is(kind, v):
                self.fail(f"'{where}[{i}]' must be {kind}, got {json.dumps(v)[:80]}")
        return values

    def mapping(self, obj: dict, where: str, kind: str) -> dict:
        for k, v in obj.items():
            if not _is(kind, v):
                self.fail(f"'{where}.{k}' must be {kind}, got {json.dumps(v)[:80]}")
        return obj


def validate_results(results: object, source: str = RESULTS_FILE) -> dict:
    """Check `results` against the schema above; returns it unchanged, or raises ResultsError naming the key."""
    c = _Checker(source)
    if not isinstance(results, dict):
        c.fail(f"the top level must be a JSON object, got {type(results).__name__}")
    c.get(results, "preset", "", "str")
    c.get(results, "config", "", "dict")
    c.get(results, "versions", "", "dict")
    terrains = c.get(results, "terrains", "", "dict")
    training = c.items(c.get(terrains, "training", "terrains", "list"), "terrains.training", "str")
    held_out = c.items(c.get(terrains, "held_out", "terrains", "list"), "terrains.held_out", "str")
    if not training:
        c.fail("'terrains.training' is empty: at least one training terrain is needed")
    methods = c.items(c.get(results, "methods", "", "list"), "methods", "str")
    for terrain, cell_methods in c.get(results, "cells", "", "dict").items():
        if terrain not in training and terrain not in held_out:
            c.fail(f"'cells.{terrain}': terrain not listed in terrains.training or terrains.held_out "
                   f"({', '.join(training + held_out)})")
        if not isinstance(cell_methods, dict):
            c.fail(f"'cells.{terrain}' must be dict (method -> cell), got {type(cell_methods).__name__}")
        for method, cell in cell_methods.items():
            where = f"cells.{terrain}.{method}"
            if method not in methods:
                c.fail(f"'{where}': method not listed in 'methods' ({', '.join(methods)})")
            if not isinstance(cell, dict):
                c.fail(f"'{where}' must be dict with n and trials, got {type(cell).__name__}")
            n = c.get(cell, "n", where, "int")
            trials = c.get(cell, "trials", where, "list")
            if n != len(trials):
                c.fail(f"'{where}.n' is {n} but {where}.trials holds {len(trials)} trials")
            for i, trial in enumerate(trials):
                if not isinstance(trial, dict):
                    c.fail(f"'{where}.trials[{i}]' must be dict, got {type(trial).__name__}")
                for key, kind in TRIAL_FIELDS.items():
                    c.get(trial, key, f"{where}.trials[{i}]", kind)
    c.mapping(c.get(results, "training_curves", "", "dict"), "training_curves", "str")
    if "z_demo" not in results:
        c.fail("missing key 'z_demo' (expected dict or null)")
    z = results["z_demo"]
    if z is not None:
        if not isinstance(z, dict):
            c.fail(f"'z_demo' must be dict or null, got {type(z).__name__}")
        points = c.get(z, "points", "z_demo", "list")
        for i, p in enumerate(points):
            if not isinstance(p, list) or not p:
                c.fail(f"'z_demo.points[{i}]' must be a non-empty list of numbers")
            c.items(p, f"z_demo.points[{i}]", "number")
            if len(p) != len(points[0]):
                c.fail(f"'z_demo.points[{i}]' has {len(p)} numbers, points[0] has {len(points[0])}")
        zt = c.items(c.get(z, "terrains", "z_demo", "list"), "z_demo.terrains", "str")
        if len(zt) != len(points):
            c.fail(f"'z_demo.terrains' has {len(zt)} names for {len(points)} points: one per point is needed")
        c.get(z, "probe_accuracy", "z_demo", "number|null")
        for key in ("products_probe_accuracy", "products_k"):  # optional: results of earlier runs lack them
            if key in z:
                c.get(z, key, "z_demo", "number|null")
    for terrain, by_method in c.get(results, "filmstrips", "", "dict").items():
        if not isinstance(by_method, dict):
            c.fail(f"'filmstrips.{terrain}' must be dict (method -> path), got {type(by_method).__name__}")
        c.mapping(by_method, f"filmstrips.{terrain}", "str")
    c.mapping(c.get(results, "wall_time_s", "", "dict"), "wall_time_s", "number")
    for key in ("resumed_stages", "skipped_stages"):  # optional: results of earlier runs lack them
        if key in results:
            c.items(c.get(results, key, "", "list"), key, "str")
    c.get(results, "peak_rss_MB", "", "number|null")
    return results


def load_results(out_dir: str | Path) -> dict:
    """`<out_dir>/results.json`, validated (ResultsError if malformed, FileNotFoundError if absent)."""
    path = Path(out_dir) / RESULTS_FILE
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no results file. Run the pipeline with this --out folder first.")
    try:
        results = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ResultsError(f"{path}: not valid JSON ({exc}); rerun the pipeline to rewrite it.") from exc
    return validate_results(results, str(path))


# ---------------------------------------------------------------- claims

def _count_verdict(outcomes: Sequence[str | None], need: int) -> str:
    """Verdict of "at least `need` of these comparisons are won": holds with `need` wins;
    does not hold when even every undecided and unmeasured one won could not reach `need`;
    not measured when only unmeasured ones could; inconclusive otherwise."""
    wins, undecided = outcomes.count(WIN), outcomes.count(OPEN)
    unmeasured = sum(o is None for o in outcomes)
    if wins >= need and outcomes:
        return HOLDS
    if wins + undecided + unmeasured < need:
        return FAILS
    if wins + undecided < need or not outcomes:
        return NOT_MEASURED
    return INCONCLUSIVE


def _combine(verdicts: Sequence[str]) -> str:
    """All of several sub-claims: the weakest verdict wins (fails, not measured, inconclusive, holds)."""
    for v in (FAILS, NOT_MEASURED, INCONCLUSIVE):
        if v in verdicts or (v == NOT_MEASURED and not verdicts):
            return v
    return HOLDS


def _cell(stats: dict, terrain: str, method: str) -> dict | None:
    s = stats.get(terrain, {}).get(method)
    return s if s is not None and s["n"] > 0 else None


def _frac(s: dict, rate: str) -> str:
    return f"{round(s[rate] * s['n'])}/{s['n']}"


def _rate_at_least(k: int, n: int, bar: float) -> str:
    """A rate of k in n judged against `bar` by its 95% Wilson interval: won when the whole
    interval is at or above the bar, lost when it is all below, undecided otherwise."""
    low, high = wilson_ci(k, n)
    return WIN if low >= bar else LOSS if high < bar else OPEN


def _paired_outcome(p: dict | None) -> str | None:
    """a better than b (a paired difference a - b > 0) on one terrain: won when the 95%
    interval of the IQM of the per-seed differences lies above 0, lost when below,
    undecided when it spans 0 or fewer than MIN_PAIRED_SEEDS seeds were shared."""
    if p is None:
        return None
    if len(p["seeds"]) < MIN_PAIRED_SEEDS:
        return OPEN
    return WIN if p["iqm_ci_low"] > 0 else LOSS if p["iqm_ci_high"] < 0 else OPEN


def _paired_text(p: dict, digits: int = 2) -> str:
    return (f"paired IQM {p['iqm']:+.{digits}f} [{p['iqm_ci_low']:+.{digits}f}, {p['iqm_ci_high']:+.{digits}f}] "
            f"over {len(p['seeds'])} seeds")


def _compare_returns(results: dict, stats: dict, terrains: Sequence[str], a: str, b: str) -> tuple[list, list[str]]:
    """Per terrain: is method a's return above b's, judged on the paired difference (both ran
    on the same evaluation seeds and beds)? With the text; jams are counted beside it."""
    outcomes, parts = [], []
    for t in terrains:
        sa, sb = _cell(stats, t, a), _cell(stats, t, b)
        if sa is None or sb is None:
            outcomes.append(None)
            parts.append(f"{t} not measured")
            continue
        cells = results["cells"][t]
        p = paired_difference(cells[a]["trials"], cells[b]["trials"])
        o = _paired_outcome(p)
        outcomes.append(o)
        parts.append(f"{t} {a} {sa['return_mean']:.2f} vs {b} {sb['return_mean']:.2f} (means), "
                     + ("no shared seed" if p is None else _paired_text(p)) + f": {o or 'not measured'}; "
                     f"jams {a} {sa['n_jammed']}/{sa['n']}, {b} {sb['n_jammed']}/{sb['n']}")
    return outcomes, parts


def claim_beats_fixed_action(results: dict, stats: dict) -> dict:
    training = results["terrains"]["training"]
    need = math.ceil(MOST * len(training))
    outcomes, parts = _compare_returns(results, stats, training, "iql", "fixed_action")
    return {"id": 0, "claim": f"The learned policies (IQL) beat the best fixed action (one action held for the "
            f"whole episode, searched on training beds) on >= {need} of {len(training)} training terrains (return).",
            "paper": "Not in the paper: the baseline that shows what the primitives earn without feedback.",
            "measured": f"IQL above the best fixed action on {outcomes.count(WIN)} of {len(training)} (paired): "
            + "; ".join(parts) + ".", "verdict": _count_verdict(outcomes, need)}


def claim_vertical_jams(results: dict, stats: dict) -> dict:
    terrains = [*results["terrains"]["training"], *results["terrains"]["held_out"]]
    rigid = [t for t in RIGID_TERRAINS if t in terrains]
    need = math.ceil(MOST * len(rigid))
    outcomes, parts = [], []
    for t in rigid:
        s = _cell(stats, t, "vertical_downward")
        outcomes.append(None if s is None else _rate_at_least(s["n_jammed"], s["n"], JAM_RATE_JAMS))
        parts.append(f"{t} {'not measured' if s is None else _frac(s, 'jam_rate') + ': ' + outcomes[-1]}")
    sand = _cell(stats, "sand", "vertical_downward")
    n_jam = outcomes.count(WIN)
    measured = (f"jam rate >= {JAM_RATE_JAMS:g} (95% interval) on {n_jam} of {len(rigid)} rigid terrains "
                f"(need {need}): "
                + "; ".join(parts) + ". Sand (separately): "
                + ("not measured" if sand is None else f"{_frac(sand, 'jam_rate')} jammed") + ".")
    return {"id": 1, "claim": f"Vertical downward jams on the rigid-object terrains (jam rate >= {JAM_RATE_JAMS:g}"
            f" on >= {need} of the {len(rigid)} rigid terrains; sand reported separately).",
            "paper": "Table 2: 'Jamming' on all 6 terrains; text: 5 of 6 terrains jam (not sand).",
            "measured": measured, "verdict": _count_verdict(outcomes, need) if rigid else NOT_MEASURED}


def claim_iql_beats_bc(results: dict, stats: dict) -> dict:
    training = results["terrains"]["training"]
    outcomes, parts = _compare_returns(results, stats, training, "iql", "bc")
    return {"id": 2, "claim": f"Offline RL (IQL) beats BC on all {len(training)} training terrains (return).",
            "paper": "Table 2: IQL above BC on all 5 terrains.",
            "measured": f"IQL above BC on {outcomes.count(WIN)} of {len(training)} (paired): " + "; ".join(parts) + ".",
            "verdict": _count_verdict(outcomes, len(training))}


def claim_faster_gentler(results: dict, stats: dict) -> dict:
    training = results["terrains"]["training"]
    need = math.ceil(MOST * len(training))
    verdicts, parts = [], []
    for demo in DEMOS:
        for key, skip_jammed, what in (("duration_s", True, "faster"), ("mean_contact_force_N", False, "lower force")):
            # lower is better: the demo's value minus the policy's, paired by evaluation seed
            outcomes = []
            for t in training:
                cells = results["cells"].get(t, {})
                if _cell(stats, t, demo) is None or _cell(stats, t, "iql") is None:
                    outcomes.append(None)
                    continue
                outcomes.append(_paired_outcome(paired_difference(cells[demo]["trials"], cells["iql"]["trials"],
                                                                  key=key, skip_jammed=skip_jammed)))
            verdicts.append(_count_verdict(outcomes, need))
            lost = [t for t, o in zip(training, outcomes, strict=True) if o == LOSS]
            undecided = [t for t, o in zip(training, outcomes, strict=True) if o == OPEN]
            parts.append(f"{what} than {demo} on {outcomes.count(WIN)}/{sum(o is not None for o in outcomes)} measured"
                         + (f", slower/harder on {', '.join(lost)}" if lost else "")
                         + (f", undecided on {', '.join(undecided)}" if undecided else ""))
    return {"id": 3, "claim": "Learned policies (IQL) penetrate faster and with smaller mean contact force than "
            f"the demonstrations (scripted and teleop), on >= {need} of {len(training)} training terrains each "
            "(paired by evaluation seed; duration over non-jammed trials).",
            "paper": "Fig. 'average penetration duration and contact force': RL faster and gentler than the "
            "demonstrations, with exceptions (fine-tuned RL force on wood blocks).",
            "measured": "IQL " + "; ".join(parts) + ".", "verdict": _combine(verdicts)}


def claim_finetuning(results: dict, stats: dict) -> dict:
    training = results["terrains"]["training"]
    need = math.ceil(FINETUNE_FRACTION * len(training))
    outcomes, parts = _compare_returns(results, stats, training, "iql_finetuned", "iql")
    return {"id": 4, "claim": f"Fine-tuning improves IQL on >= {need} of {len(training)} training terrains "
            "(return).", "paper": "Table 2: 3 of 5 improved (sand, pea pebbles, marble chips).",
            "measured": f"improved on {outcomes.count(WIN)} of {len(training)} (paired): " + "; ".join(parts) + ".",
            "verdict": _count_verdict(outcomes, need)}


def _serve_bar(stats: dict, terrain: str) -> tuple[float, str]:
    """Claim 5's success bar on a training terrain: the better demonstration source's success
    rate there (evaluated on the same seeds), at most SERVES_MIN_SUCCESS; with the reason."""
    demo = {d: _cell(stats, terrain, d) for d in DEMOS}
    rates = {d: c["success_rate"] for d, c in demo.items() if c is not None}
    if not rates:
        return SERVES_MIN_SUCCESS, f"bar {SERVES_MIN_SUCCESS:g} (no demonstrations evaluated)"
    best = max(rates, key=rates.get)
    bar = min(SERVES_MIN_SUCCESS, rates[best])
    return bar, f"bar {bar:.2f} ({best} {rates[best]:.2f})"


def claim_general(results: dict, stats: dict) -> dict:
    training, held_out = results["terrains"]["training"], results["terrains"]["held_out"]
    serve, unseen, parts = [], [], []
    for t in [*training, *held_out]:
        s = _cell(stats, t, "general")
        no_jam = None if s is None else (LOSS if s["n_jammed"] else WIN if s["n"] >= MIN_RATE_TRIALS else OPEN)
        bar_text = ""
        if t in training:
            bar, bar_text = _serve_bar(stats, t)
            success = None if s is None else _rate_at_least(round(s["success_rate"] * s["n"]), s["n"], bar)
            serve.append(None if s is None else LOSS if LOSS in (no_jam, success)
                         else WIN if no_jam == success == WIN else OPEN)
            o = serve[-1]
        else:
            unseen.append(no_jam)
            o = no_jam
        parts.append(f"{t}{' (unseen)' if t in held_out else ''} " + (
            "not measured" if s is None else
            f"success {_frac(s, 'success_rate')}{', ' + bar_text if bar_text else ''}, "
            f"jammed {_frac(s, 'jam_rate')}: {o}"))
    verdict = _combine([_count_verdict(serve, len(serve)),
                        _count_verdict(unseen, len(unseen)) if unseen else NOT_MEASURED])
    return {"id": 5, "claim": "One general policy serves all training terrains (no jam, and a success rate at "
            "least the better demonstration source's there, at most "
            f"{SERVES_MIN_SUCCESS:g}, by its 95% interval) and handles the unseen terrain(s) without "
            f"jamming (no jam in >= {MIN_RATE_TRIALS} trials).",
            "paper": "Table 3: the general policy succeeds on all 5 training terrains and on fragmented rocks "
            "without jamming.", "measured": "General policy: " + "; ".join(parts) + ".", "verdict": verdict}


def claim_jamming_free(results: dict, stats: dict) -> dict:
    cells, training = results["cells"], results["terrains"]["training"]
    outcomes, parts = [], []
    for policy in JAM_FREE_POLICIES:
        for demo in DEMOS:
            both = [t for t in training if policy in cells.get(t, {}) and demo in cells.get(t, {})]
            p, d = pooled_trials(cells, both, policy), pooled_trials(cells, both, demo)
            if not p or not d:
                outcomes.append(None)
                parts.append(f"{policy} vs {demo}: not measured")
                continue
            # The curves only change at observed maximum forces: checking there checks every limit.
            head = f"{policy} vs {demo} (pooled over {len(both)} terrains, {len(p)} and {len(d)} trials): "
            if min(len(p), len(d)) < MIN_RATE_TRIALS:  # decided before any resampling
                outcomes.append(OPEN)
                parts.append(head + f"under {MIN_RATE_TRIALS} trials a side: {OPEN}")
                continue
            grid = np.unique([t["max_contact_force_N"] for t in p + d])
            diff, band = jamming_free_difference(p, d, grid)
            below, above = diff + band < 0, diff - band > 0
            worst, best = int(np.argmin(diff)), int(np.argmax(diff))
            outcomes.append(LOSS if below.any() else WIN if above.any() else OPEN)
            if below.any():
                found = (f"below at {int(below.sum())} limits (worst {diff[worst]:+.2f} ± {band:.2f} "
                         f"at {grid[worst]:.1f} N)")
            elif above.any():
                found = f"nowhere below, above at {int(above.sum())} limits (largest {diff[best]:+.2f} ± {band:.2f})"
            else:
                found = f"within ± {band:.2f} of the demonstrations' everywhere"
            parts.append(head + f"{found}: {outcomes[-1]}")
    return {"id": 6, "claim": "The jamming-free rate of the learned policies (IQL, fine-tuned IQL) is at or above "
            "the demonstrations' at every force limit, and above at some (pooled over the training terrains; "
            "95% simultaneous bootstrap band of the difference).",
            "paper": "Fig. 'jamming-free rate vs maximum contact force allowed': RL policies above demonstrations.",
            "measured": "; ".join(parts) + ".", "verdict": _count_verdict(outcomes, len(outcomes))}


CLAIMS: tuple[Callable[[dict, dict], dict], ...] = (claim_beats_fixed_action, claim_vertical_jams, claim_iql_beats_bc,
                                                     claim_faster_gentler,
                                                     claim_finetuning, claim_general, claim_jamming_free)


# What each verdict rests on, in one line for the reader of the claims table: what was
# calibrated and against what, what the primitives build in, which thresholds are the
# project's and not the paper's (docs/report.md, 'What each verdict rests on').
RESTS_ON = {
    0: "The constant action was searched on training beds only (a grid over v_z, F_lim_z and a sweep or "
       "rotation; its budget is in the fixed_action stage's record); sweep and rotate oscillate between "
       "their limits on their own, so part of any policy's return is the primitives'. The count (4 of 5 "
       "at the paper's scale) is the project's.",
    1: "The 100 N halt was set from the robot's reflex (30 N above Table 1's largest limit) before any "
       "plunge was measured; beds leave >= 1 median particle of dynamic material under the target "
       "(check-sim). The 0.8 jam-rate bar and the count (4 of 5 at the paper's scale) are the project's "
       "reading of the paper's 'Jamming'.",
    2: "Both learn from the same datasets (training beds) and run on the same evaluation seeds and beds, "
       "never used for training; IQL's settings are the reference implementation's locomotion values "
       "(expectile 0.7, beta 3), with fewer updates (docs/learning.md).",
    3: "penetrate lifts at F_lim_z <= 70 N (Table 1), under the 100 N halt, so part of the gentleness is "
       "built into the primitives; the demonstrations are rerun on the evaluation seeds. The count (4 of 5 "
       "at the paper's scale) is the project's.",
    4: "Fine-tuning collects its episodes on training beds and is evaluated on evaluation beds; "
       "the count (3 of 5) is the paper's own.",
    5: "The success bar follows the demonstrators on each terrain (at most 0.8, the project's); 'no jam' "
       "on the unseen terrain needs >= 10 trials (the paper's trials per cell).",
    6: "Pooled over the training terrains where both were evaluated, compared at every observed maximum "
       "force with one 95% band for the whole curve; >= 10 trials a side is the project's.",
}


def evaluate_claims(results: dict, stats: dict) -> list[dict]:
    """The paper's six claims and claim 0 (the fixed-action baseline), each {"id", "claim", "paper",
    "measured", "verdict", "rests_on"};
    verdict one of VERDICTS: "holds", "does not hold", "inconclusive", "not measured"."""
    return [{**c, "rests_on": RESTS_ON[c["id"]]} for c in (claim(results, stats) for claim in CLAIMS)]


# ---------------------------------------------------------------- figures

FIGURES = {  # file -> caption
    "duration_force.png": "Average penetration duration (non-jammed trials) and mean contact force per terrain, "
                          "demonstrations vs RL policies; whiskers: 95% bootstrap interval of the mean.",
    "jamming_free_rate.png": "Jamming-free rate versus the maximum contact force allowed, with 95% bootstrap "
                             "bands over trials (pooled panel).",
    "training_curves.png": "Training losses, one panel per method, loss and terrain; one line per training seed.",
    "z_demo.png": "z_demo of each demonstration subset, first two principal components, by terrain.",
    "z_demo_separation.png": "Each demo's z_demo distance to the nearest other training terrain's centroid (and to "
                             "its own), in units of the training clusters' spread: the held-out terrain lies "
                             "apart when its distances are well above 1.",
    "filmstrips.png": "Vertical downward vs learned policy (IQL), one row per terrain.",
}


def _make_figures(results: dict, stats: dict, out_dir: Path, skipped: dict) -> dict[str, Path]:
    fig_dir = out_dir / FIGURES_DIR
    fig_dir.mkdir(parents=True, exist_ok=True)
    notes: dict[str, list[str]] = {"training_curves.png": [], "filmstrips.png": []}
    makers = {
        "duration_force.png": lambda p: fg.duration_force(results, stats, p),
        "jamming_free_rate.png": lambda p: fg.jamming_free(results, stats, p),
        "training_curves.png": lambda p: fg.training_curves(results, out_dir, p, notes["training_curves.png"]),
        "z_demo.png": lambda p: fg.z_demo_projection(results, p),
        "z_demo_separation.png": lambda p: fg.z_demo_separation(results, p),
        "filmstrips.png": lambda p: fg.filmstrips(results, out_dir, p, notes["filmstrips.png"]),
    }
    made = {}
    for name, make in makers.items():
        path = fig_dir / name
        try:
            made[name] = make(path)
        except fg.FigureSkipped as exc:
            skipped[f"figures/{name}"] = str(exc)
        except Exception as exc:  # noqa: BLE001 - one bad input must not cost the whole report
            skipped[f"figures/{name}"] = f"failed: {type(exc).__name__}: {exc}"
        if name not in made:
            path.unlink(missing_ok=True)  # never leave an older run's picture beside this run's report
        for i, note in enumerate(notes.get(name, [])):
            skipped[f"figures/{name}#{i + 1}"] = note
    return made


# ---------------------------------------------------------------- rendering

def _json_block(obj) -> str:
    return json.dumps(obj, indent=2, sort_keys=True, default=str)


def _wall_rows(results: dict) -> list[tuple[str, str]]:
    """One row per stage (with the share of CPU time the host stole, where measured), then the total."""
    wall = results["wall_time_s"]
    share = results.get("cpu_share_by_stage") or {}
    stages = {k: v for k, v in wall.items() if not k.startswith("total")}

    def stolen(stage: str) -> str:
        f = (share.get(stage) or {}).get("steal_fraction")
        return "" if f is None else f"; {f:.0%} of CPU time stolen by the host"

    resumed, skipped = set(results.get("resumed_stages") or ()), set(results.get("skipped_stages") or ())

    def origin(stage: str) -> str:
        if stage in skipped:
            return "; done by an earlier run, its time as recorded then" + ("; it had resumed" if stage in resumed
                                                                              else "")
        return "; resumed: the work an earlier run finished is kept and not counted" if stage in resumed else ""

    rows = [(stage, f"{s:.1f} s ({s / 60:.1f} min){stolen(stage)}{origin(stage)}") for stage, s in stages.items()]
    total = wall.get("total_before_report", sum(stages.values()))
    if skipped & set(stages):  # this run's total would leave out the skipped stages
        total, note = sum(stages.values()), f"; the stages' records summed (this run: {total:.1f} s)"
    else:
        note = ""
    if resumed & set(stages):
        note += f"; {len(resumed & set(stages))} stage(s) resumed, their earlier work not counted"
    rows.append(("total (stages before the report)", f"{total:.1f} s ({total / 60:.1f} min){note}"))
    rss = results["peak_rss_MB"]
    rows.append(("peak memory (the run's processes together, PSS)", "not measured" if rss is None else f"{rss:.0f} MB"))
    return rows


def beds_summary(results: dict) -> str:
    """Which beds the run's evaluations drew from, or that the run did not record it."""
    beds = results.get("beds")
    if not beds:
        return "Beds: not recorded (a run from before training and evaluation beds were separate)."
    n = beds.get("per_split", {})
    return (f"Beds: every evaluation ran on {beds['evaluation']} beds ({n.get('evaluation', '?')} per terrain), "
            f"none of which produced demonstrations, fine-tuning episodes or the fixed-action search (those drew "
            f"from the {n.get('training', '?')} {beds['demonstrations']} beds).")


def methods_summary(results: dict) -> str:
    """Which methods the run evaluated, when its config left some out (their claims: not measured)."""
    ran = set(results["methods"])
    left_out = [m for m in METHODS if m not in ran]
    if not left_out:
        return ""
    return (f"Methods: this run evaluated {', '.join(METHOD_LABELS.get(m, m) for m in METHODS if m in ran)} "
            f"only (the config's `methods`); it left out {', '.join(METHOD_LABELS.get(m, m) for m in left_out)}, "
            "so the claims that need them are not measured.")


def code_summary(results: dict) -> str:
    """Every distinct code version behind the report's numbers, with the stages each computed."""
    stages = results.get("stage_code")
    if not stages:
        return f"Code: git commit {results['versions'].get('git_commit')} (stage versions not recorded)."
    groups: dict[str, list[str]] = {}
    names: dict[str, str] = {}
    for stage, code in stages.items():
        key = (code or {}).get("source_hash") or "unrecorded"
        groups.setdefault(key, []).append(stage)
        if code:
            commit = (code.get("commit") or "no git")[:12]
            names[key] = f"{commit}{' with uncommitted changes' if code.get('dirty') else ''} (source {key})"
        else:
            names[key] = "a version not recorded"
    parts = [f"{names[k]}: {', '.join(v)}" for k, v in groups.items()]
    head = "Code behind these numbers: " if len(groups) == 1 else \
        f"**{len(groups)} code versions** computed these numbers (kept with --reuse-other-code): "
    return head + "; ".join(parts) + "."


def _claim_counts(claims: list[dict]) -> str:
    n = {v: sum(c["verdict"] == v for c in claims) for v in VERDICTS}
    return (f"{n[HOLDS]} of {len(claims)} claims hold, {n[FAILS]} do not, {n[INCONCLUSIVE]} inconclusive (the data "
            f"cannot decide), {n[NOT_MEASURED]} not measured.")


def _md_escape(s: str) -> str:
    return s.replace("|", "\\|")


def render_markdown(results: dict, tables: list, claims: list[dict], figures: dict[str, Path],
                    skipped: dict) -> str:
    v = results["versions"]
    methods = [line, ""] if (line := methods_summary(results)) else []
    out = [f"# excavrl reproduction report: preset `{results['preset']}`", "",
           f"Git commit `{v.get('git_commit')}`; terrains: training {', '.join(results['terrains']['training'])}; "
           f"held out {', '.join(results['terrains']['held_out']) or 'none'}. How each number is computed: "
           "docs/report.md.", "", beds_summary(results), "", *methods, code_summary(results), "",
           "## The paper's claims", "", _claim_counts(claims), "",
           "| # | Claim | Paper | This run | Verdict | Rests on |", "|---|---|---|---|---|---|"]
    out += [f"| {c['id']} | {_md_escape(c['claim'])} | {_md_escape(c['paper'])} | {_md_escape(c['measured'])} | "
            f"**{c['verdict']}** | {_md_escape(c['rests_on'])} |" for c in claims]
    out += [""]
    for t in tables:
        out += [t.markdown(), ""]
    out += ["## Figures", ""]
    for name, caption in FIGURES.items():
        if name in figures:
            out += [f"![{caption}]({FIGURES_DIR}/{name})", "", f"*{caption}*", ""]
        else:
            out += [f"*{name}: skipped ({skipped.get(f'figures/{name}', 'not made')}).*", ""]
    out += ["## Wall time", "", "| stage | time |", "|---|---:|"]
    out += [f"| {k} | {val} |" for k, val in _wall_rows(results)]
    out += ["", "## Skipped", ""]
    out += [f"- `{k}`: {val}" for k, val in skipped.items()] or ["Nothing was skipped."]
    out += ["", "## Versions", "", "```json", _json_block(_versions(results)), "```", "",
            "## Configuration", "", "```json", _json_block(results["config"]), "```", ""]
    return "\n".join(out)


def _versions(results: dict) -> dict:
    """The versions, and the hardware where recorded: the same code and packages on another CPU
    may train other weights (its vector extensions order the float sums)."""
    return {**results["versions"], **({"hardware": results["hardware"]} if "hardware" in results else {})}


_CSS = """body{font-family:system-ui,sans-serif;max-width:1300px;margin:2em auto;padding:0 1em;color:#222}
table{border-collapse:collapse;margin:0.6em 0;font-size:13px}th,td{border:1px solid #ccc;padding:3px 7px}
td{text-align:right}td.metric,td.text{text-align:left}tr.first td,tr.first th{border-top:2px solid #888}
thead th{background:#f2f2f2}.note{font-size:12px;color:#555;margin:0.2em 0}img{max-width:100%}
.v-holds{background:#dff3df}.v-fails{background:#f8dcdc}.v-none{background:#eee}pre{background:#f7f7f7;
padding:0.6em;overflow-x:auto;font-size:12px}figure{margin:1.2em 0}figcaption{font-size:13px;color:#444}"""


def _verdict_class(v: str) -> str:
    return "v-holds" if v == HOLDS else "v-fails" if v == FAILS else "v-none"


def render_html(results: dict, tables: list, claims: list[dict], figures: dict[str, Path], skipped: dict) -> str:
    """One self-contained page: inline CSS, images as base64 data URIs, no script, no external reference."""
    e = html.escape
    v = results["versions"]
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           f"<title>excavrl report: {e(results['preset'])}</title>", f"<style>{_CSS}</style></head><body>",
           f"<h1>excavrl reproduction report: preset <code>{e(results['preset'])}</code></h1>",
           f"<p>Git commit <code>{e(str(v.get('git_commit')))}</code>; training terrains "
           f"{e(', '.join(results['terrains']['training']))}; held out "
           f"{e(', '.join(results['terrains']['held_out']) or 'none')}.</p>",
           f"<p>{e(beds_summary(results))}</p>",
           *([f"<p>{e(line)}</p>"] if (line := methods_summary(results)) else []),
           f"<p>{e(code_summary(results).replace('**', ''))}</p>",
           "<h2>The paper's claims</h2>", f"<p>{e(_claim_counts(claims))}</p>",
           "<table><thead><tr><th>#</th><th>Claim</th><th>Paper</th><th>This run</th><th>Verdict</th>"
           "<th>Rests on</th></tr></thead><tbody>"]
    out += [f'<tr><td>{c["id"]}</td><td class="text">{e(c["claim"])}</td><td class="text">{e(c["paper"])}</td>'
            f'<td class="text">{e(c["measured"])}</td><td class="text {_verdict_class(c["verdict"])}">'
            f'<b>{e(c["verdict"])}</b></td><td class="text">{e(c["rests_on"])}</td></tr>' for c in claims]
    out += ["</tbody></table>"]
    out += [t.html() for t in tables]
    out += ["<h2>Figures</h2>"]
    for name, caption in FIGURES.items():
        if name in figures:
            data = base64.b64encode(Path(figures[name]).read_bytes()).decode("ascii")
            out.append(f'<figure><img alt="{e(name)}" src="data:image/png;base64,{data}">'
                       f"<figcaption>{e(caption)}</figcaption></figure>")
        else:
            out.append(f"<p class=\"note\">{e(name)}: skipped ({e(skipped.get(f'figures/{name}', 'not made'))}).</p>")
    out += ["<h2>Wall time</h2>", "<table><tbody>"]
    out += [f'<tr><td class="text">{e(k)}</td><td>{e(val)}</td></tr>' for k, val in _wall_rows(results)]
    out += ["</tbody></table>", "<h2>Skipped</h2>"]
    out += ["<ul>" + "".join(f"<li><code>{e(k)}</code>: {e(val)}</li>" for k, val in skipped.items()) + "</ul>"
            if skipped else "<p>Nothing was skipped.</p>"]
    out += ["<h2>Versions</h2>", f"<pre>{e(_json_block(_versions(results)))}</pre>",
            "<h2>Configuration</h2>", f"<pre>{e(_json_block(results['config']))}</pre>", "</body></html>", ""]
    return "\n".join(out)


# ---------------------------------------------------------------- the entry point

def write_report(out_dir: str | Path, *, n_boot: int = N_BOOT, seed: int = BOOT_SEED,
                 progress: Callable[[str], None] | None = None) -> dict:
    """Read `<out_dir>/results.json`; write the tables, figures, report.md, report.html and report.json.

    Returns {"files": [paths written, as str], "claims": [evaluate_claims' records],
    "skipped": {what: why}}. Raises ResultsError (names the bad key) for a malformed
    results.json; missing inputs only add to "skipped". `progress(message)` is called
    before each stage (a few seconds in all).
    """
    out_dir = Path(out_dir)
    say = progress or (lambda _msg: None)
    results = load_results(out_dir)
    say("cell statistics")
    stats = all_cell_stats(results["cells"], n_boot=n_boot, seed=seed)
    skipped: dict[str, str] = {}
    for t in [*results["terrains"]["training"], *results["terrains"]["held_out"]]:
        missing = [m for m in results["methods"] if m not in results["cells"].get(t, {})]
        if missing:
            skipped[f"cells.{t}"] = f"no trials for {', '.join(missing)}"
    say("tables")
    tables = [t for t in (table2(results, stats), table3(results, stats), table4(results, stats)) if t is not None]
    files = [p for t in tables for p in write_table(t, out_dir)]
    say("figures")
    figures = _make_figures(results, stats, out_dir, skipped)
    files += list(figures.values())
    say("claims")
    claims = evaluate_claims(results, stats)
    say("report")
    files.append(write_atomic(out_dir / "report.json", json.dumps(
        {"preset": results["preset"], "claims": claims, "skipped": skipped, "stats": stats,
         "bootstrap": {"n_boot": n_boot, "seed": seed}}, indent=2) + "\n"))
    files.append(write_atomic(out_dir / "report.md", render_markdown(results, tables, claims, figures, skipped)))
    files.append(write_atomic(out_dir / "report.html", render_html(results, tables, claims, figures, skipped)))
    return {"files": [str(p) for p in files], "claims": claims, "skipped": skipped}

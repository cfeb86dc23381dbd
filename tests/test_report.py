"""Report: statistics, tables, figures, claims and the files of write_report, on synthetic results.json files.

The synthetic results give each method exact return / duration / force means (a fixed
random shape rescaled to the requested mean and std), so each claim can be made to hold
or fail on purpose.
"""

from __future__ import annotations

import base64
import copy
import csv
import json
import re
from pathlib import Path

import numpy as np
import pytest

from excavrl.report import figures as fg
from excavrl.report.report import (
    FAILS,
    HOLDS,
    INCONCLUSIVE,
    MIN_PAIRED_SEEDS,
    NOT_MEASURED,
    ResultsError,
    evaluate_claims,
    load_results,
    validate_results,
    write_report,
)
from excavrl.report.stats import (
    all_cell_stats,
    bootstrap_ci,
    cell_stats,
    iqm,
    iqm_ci,
    jamming_free_difference,
    jamming_free_rate,
    paired_difference,
)
from excavrl.report.tables import table2

TRAINING = ["sand", "pea_pebbles", "marble_chips", "red_mulch", "wood_blocks"]
HELD_OUT = ["fragmented_rocks"]
METHODS = ["vertical_downward", "fixed_action", "demos_scripted", "demos_teleop", "bc", "iql", "iql_finetuned",
           "general", "general_finetuned"]
LEARNED = {"bc", "iql", "iql_finetuned", "general", "general_finetuned"}  # trained: 2 train seeds
ON_HELD_OUT = {"vertical_downward", "general", "general_finetuned"}
N_BOOT = 200  # enough for the tests, and quick

# Per method: return mean, return std, jam probability, duration (s), mean force (N), max force (N).
# With these every claim holds: IQL beats BC by far, fine-tuning helps, policies are faster, gentler, jam-free.
GOOD = {
    "vertical_downward": dict(ret=-300.0, ret_sd=20.0, jam=1.0, dur=2.0, force=120.0, fmax=300.0),
    "fixed_action": dict(ret=-45.0, ret_sd=5.0, jam=0.0, dur=6.5, force=32.0, fmax=48.0),
    "demos_scripted": dict(ret=-60.0, ret_sd=10.0, jam=0.1, dur=8.0, force=40.0, fmax=60.0),
    "demos_teleop": dict(ret=-55.0, ret_sd=10.0, jam=0.1, dur=7.0, force=38.0, fmax=58.0),
    "bc": dict(ret=-50.0, ret_sd=3.0, jam=0.0, dur=6.0, force=35.0, fmax=50.0),
    "iql": dict(ret=-30.0, ret_sd=3.0, jam=0.0, dur=4.0, force=25.0, fmax=35.0),
    "iql_finetuned": dict(ret=-25.0, ret_sd=3.0, jam=0.0, dur=3.5, force=24.0, fmax=33.0),
    "general": dict(ret=-32.0, ret_sd=3.0, jam=0.0, dur=4.2, force=26.0, fmax=36.0),
    "general_finetuned": dict(ret=-28.0, ret_sd=3.0, jam=0.0, dur=3.8, force=25.0, fmax=34.0),
}


def _exact(rng, n: int, mean: float, sd: float) -> np.ndarray:
    """n values with exactly this mean and (population) std."""
    z = rng.standard_normal(n)
    z = (z - z.mean()) / (z.std() or 1.0)
    return mean + sd * z


def make_trials(rng, p: dict, n: int, train_seeds: list) -> list[dict]:
    ret = _exact(rng, n, p["ret"], p["ret_sd"])
    dur = np.abs(_exact(rng, n, p["dur"], 0.1 * p["dur"]))
    force = np.abs(_exact(rng, n, p["force"], 0.1 * p["force"]))
    fmax = np.abs(_exact(rng, n, p["fmax"], 0.1 * p["fmax"]))
    n_jam = round(p["jam"] * n)
    return [{"seed": 5_000_000 + i, "train_seed": train_seeds[i % len(train_seeds)], "return": float(ret[i]),
             "success": i >= n_jam, "jammed": i < n_jam, "steps": int(dur[i] * 10), "duration_s": float(dur[i]),
             "mean_contact_force_N": float(force[i]), "max_contact_force_N": float(fmax[i])}
            for i in range(n)]


def make_results(overrides: dict | None = None, n: int = 20, seed: int = 0) -> dict:
    """20 trials a cell: enough for a rate of 20/20 to clear 0.8 by its 95% interval (10/10 does not)."""
    """A full results.json payload; overrides[(terrain or None, method)] = {field: value} patch the profiles."""
    overrides = overrides or {}
    rng = np.random.default_rng(seed)
    cells = {}
    for terrain in TRAINING + HELD_OUT:
        cells[terrain] = {}
        for m in METHODS:
            if terrain in HELD_OUT and m not in ON_HELD_OUT:
                continue
            p = {**GOOD[m], **overrides.get((None, m), {}), **overrides.get((terrain, m), {})}
            if terrain == "sand" and m == "vertical_downward" and (terrain, m) not in overrides:
                p["jam"] = 0.0  # sand does not jam (the paper's text)
            seeds = [0, 1] if m in LEARNED else [None]
            trials = make_trials(rng, p, n, seeds)
            cells[terrain][m] = {"n": len(trials), "trials": trials}
    return {"preset": "test", "config": {"trials": n, "note": "synthetic"},
            "versions": {"excavrl": "0.0", "git_commit": "abc123", "numpy": np.__version__},
            "terrains": {"training": list(TRAINING), "held_out": list(HELD_OUT)}, "methods": list(METHODS),
            "cells": cells, "training_curves": {}, "z_demo": None, "filmstrips": {},
            "wall_time_s": {"collect": 12.0, "train": 30.5}, "peak_rss_MB": 512.0}


def _png(path, colour) -> None:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(3, 1))
    FigureCanvasAgg(fig)
    fig.add_subplot().imshow(np.full((10, 30, 3), colour, dtype=float))
    fig.savefig(path)


def with_inputs(results: dict, out_dir) -> dict:
    """Add two tiny training-curve CSVs, z_demo points and filmstrip PNGs to `results`, files under out_dir."""
    (out_dir / "curves").mkdir(parents=True)
    rng = np.random.default_rng(1)
    for name in ("iql_sand_seed0", "bc_sand_seed0"):
        with open(out_dir / "curves" / f"{name}.csv", "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(["step", "q_loss", "v_loss", "actor_loss"] if name.startswith("iql") else ["step", "bc_loss"])
            for step in range(0, 200, 10):
                loss = 1.0 / (1 + step / 50) + 0.05 * rng.random(3)
                w.writerow([step, *loss] if name.startswith("iql") else [step, loss[0]])
    results["training_curves"] = {"iql/sand/seed0": "curves/iql_sand_seed0.csv",
                                  "bc/sand/seed0": "curves/bc_sand_seed0.csv"}
    z_terrains = [t for t in TRAINING for _ in range(4)]
    centres = {t: rng.normal(size=5) * 3 for t in TRAINING}
    results["z_demo"] = {"points": [list(centres[t] + 0.3 * rng.normal(size=5)) for t in z_terrains],
                         "terrains": z_terrains, "probe_accuracy": 0.95, "products_probe_accuracy": 0.99,
                         "products_k": 10}
    (out_dir / "film").mkdir()
    results["filmstrips"] = {}
    for t in ("sand", "marble_chips"):
        results["filmstrips"][t] = {}
        for m, colour in (("vertical_downward", (0.8, 0.2, 0.2)), ("iql", (0.2, 0.2, 0.8))):
            _png(out_dir / "film" / f"{t}_{m}.png", colour)
            results["filmstrips"][t][m] = f"film/{t}_{m}.png"
    return results


def _write(out_dir, results: dict) -> None:
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(results))


def _claims(results: dict) -> dict[int, dict]:
    validate_results(results)
    stats = all_cell_stats(results["cells"], n_boot=N_BOOT)
    return {c["id"]: c for c in evaluate_claims(results, stats)}


# ---------------------------------------------------------------- the files


def test_report_writes_every_file_and_each_parses(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    _write(out, with_inputs(make_results(), out))
    report = write_report(out, n_boot=N_BOOT)
    names = {p.rsplit("/", 1)[-1] for p in report["files"]}
    figures = {"duration_force.png", "jamming_free_rate.png", "training_curves.png", "z_demo.png",
               "z_demo_separation.png", "filmstrips.png"}
    assert {"table2.md", "table2.csv", "table3.md", "table3.csv", "report.md", "report.html", "report.json"} <= names
    assert figures <= names, report["skipped"]
    for p in report["files"]:
        assert Path(p).is_file(), p
    for name in figures:
        assert (out / "figures" / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    with open(out / "table2.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    # Table 2 methods present: 7 on each training terrain, vertical_downward alone on fragmented_rocks.
    assert len(rows) == 7 * len(TRAINING) + 1
    iql_sand = next(r for r in rows if r["terrain"] == "sand" and r["method"] == "iql")
    assert float(iql_sand["return_mean"]) == pytest.approx(-30.0)
    assert float(iql_sand["paper_return_mean"]) == pytest.approx(-39.23)
    assert float(iql_sand["return_ci_low"]) <= -30.0 <= float(iql_sand["return_ci_high"])
    with open(out / "table3.csv", newline="") as f:
        rows3 = list(csv.DictReader(f))
    assert {r["method"] for r in rows3 if r["terrain"] == "fragmented_rocks"} == {"vertical_downward", "general",
                                                                                  "general_finetuned"}

    md2 = (out / "table2.md").read_text()
    assert ("| Terrain | Metric | Vertically downward | Best fixed action | Demos: scripted | Demos: teleop | "
            "Behavioral cloning |") in md2
    assert "return (mean ± std)" in md2 and "-30.00 ± 3.00" in md2
    assert "General policy π̄" in (out / "table3.md").read_text()
    report_md = (out / "report.md").read_text()
    assert "## The paper's claims" in report_md and "| Terrain | Metric |" in report_md
    assert "figures/jamming_free_rate.png" in report_md

    page = (out / "report.html").read_text()
    images = re.findall(r'src="data:image/png;base64,([A-Za-z0-9+/=]+)"', page)
    assert len(images) == len(figures)
    assert all(base64.b64decode(img)[:8] == b"\x89PNG\r\n\x1a\n" for img in images)
    assert not re.search(r'(?:src|href)\s*=\s*"(?!data:)', page), "external reference in report.html"
    assert "<script" not in page and "<link" not in page and "http://" not in page and "https://" not in page
    assert "<table>" in page and "Offline RL π_j (IQL)" in page and "abc123" in page

    saved = json.loads((out / "report.json").read_text())
    assert [c["verdict"] for c in saved["claims"]] == [c["verdict"] for c in report["claims"]]
    assert not list(out.rglob("*.tmp")), "a temporary file was left behind"


# ---------------------------------------------------------------- claims follow the data


def test_all_claims_hold_on_good_data():
    claims = _claims(make_results())
    assert all(c["verdict"] == HOLDS for c in claims.values()), {i: c["measured"] for i, c in claims.items()}
    assert "Sand (separately): 0/20 jammed" in claims[1]["measured"]
    assert "jams iql 0/20, bc 0/20" in claims[2]["measured"]


@pytest.mark.parametrize("claim, overrides", [
    # 1: vertical downward jams on only 3 of the 5 rigid terrains (4 needed)
    (1, {("red_mulch", "vertical_downward"): {"jam": 0.0}, ("wood_blocks", "vertical_downward"): {"jam": 0.5}}),
    # 2: BC beats IQL on one terrain
    (2, {("marble_chips", "bc"): {"ret": -20.0}}),
    # 3: IQL slower than the scripted demos on 2 of 5 terrains (4 needed)
    (3, {("sand", "iql"): {"dur": 9.0}, ("wood_blocks", "iql"): {"dur": 9.0}}),
    # 3: IQL pushes harder than the teleop demos everywhere
    (3, {(None, "iql"): {"force": 45.0}}),
    # 4: fine-tuning hurts on 3 of 5 terrains (3 improvements needed)
    (4, {(t, "iql_finetuned"): {"ret": -40.0} for t in ("sand", "red_mulch", "wood_blocks")}),
    # 5: the general policy jams once on the unseen terrain
    (5, {("fragmented_rocks", "general"): {"jam": 0.1}}),
    # 5: the general policy rarely succeeds on a training terrain (jams there)
    (5, {("pea_pebbles", "general"): {"jam": 0.5}}),
    # 6: IQL's maximum forces are above the demonstrations'
    (6, {(None, "iql"): {"fmax": 80.0}}),
    # 0: the best fixed action beats IQL on 2 of 5 terrains (4 needed)
    (0, {(t, "fixed_action"): {"ret": -20.0} for t in ("sand", "wood_blocks")}),
])
def test_a_claim_fails_when_the_data_contradict_it(claim, overrides):
    claims = _claims(make_results(overrides))
    assert claims[claim]["verdict"] == FAILS, claims[claim]["measured"]
    others = {0, 1, 2, 3, 4, 5, 6} - {claim} - ({6} if claim == 3 else set())  # IQL's force also moves claim 6
    assert all(claims[i]["verdict"].startswith("holds") for i in others), {i: claims[i]["verdict"] for i in others}


def test_claim_6_is_undecided_on_few_trials_or_within_its_band():
    few = _claims(make_results(n=1))  # 5 terrains x 1-2 trials pooled: under 10 a side for the demonstrations
    assert few[6]["verdict"] == INCONCLUSIVE and "under 10 trials a side" in few[6]["measured"]
    # IQL pushes as hard as the demonstrations: the curves agree within the band, nothing to decide.
    same = _claims(make_results({(None, m): {"fmax": GOOD["demos_scripted"]["fmax"]}
                                 for m in ("iql", "iql_finetuned")}))
    assert same[6]["verdict"] != FAILS, same[6]["measured"]


def test_the_jamming_free_band_covers_the_true_difference_and_narrows_with_trials():
    rng = np.random.default_rng(3)

    def trials(n, mean):
        return [{"max_contact_force_N": float(f), "jammed": False, "terrain": "t"} for f in rng.normal(mean, 5, n)]

    grid = np.linspace(30, 70, 41)
    diff, band = jamming_free_difference(trials(200, 50), trials(200, 50), grid)
    assert np.all(np.abs(diff) <= band)  # the same distribution: zero inside the band everywhere
    _, wide = jamming_free_difference(trials(10, 50), trials(10, 50), grid)
    assert wide > 2 * band
    diff, band = jamming_free_difference(trials(200, 45), trials(200, 55), grid)
    assert (diff - band > 0).any() and not (diff + band < 0).any()  # lower forces: clearly above, never below


def test_claim_thresholds_at_the_boundary():
    # Vertical downward jams on exactly 4 of 5 rigid terrains: holds; fine-tuning improves exactly 3 of 5: holds.
    claims = _claims(make_results({("red_mulch", "vertical_downward"): {"jam": 0.0},
                                   **{(t, "iql_finetuned"): {"ret": -40.0} for t in ("red_mulch", "wood_blocks")}}))
    assert claims[1]["verdict"] == HOLDS
    assert claims[4]["verdict"] == HOLDS
    assert "improved on 3 of 5" in claims[4]["measured"]


def test_every_claim_says_what_its_verdict_rests_on(tmp_path):
    claims = _claims(make_results())
    assert all(len(c["rests_on"]) > 40 for c in claims.values())
    assert "100 N halt" in claims[1]["rests_on"] and "F_lim_z" in claims[3]["rests_on"]


def test_claim_5s_success_bar_follows_the_demonstrators():
    # The demonstrators reach 10/20 on wood blocks: a general policy at 12/20 serves it (bar 0.5, Wilson
    # [0.39, 0.78] spans the bar: undecided), at 20/20 it does; with a fixed 0.8 12/20 would fail.
    over = {("wood_blocks", d): {"jam": 0.5} for d in ("demos_scripted", "demos_teleop")}
    over[("wood_blocks", "general")] = {"jam": 0.0}
    results = make_results(over)
    for i, tr in enumerate(results["cells"]["wood_blocks"]["general"]["trials"]):
        tr["success"] = i >= 8  # 12 of 20, no jam
    claim = _claims(results)[5]
    assert "bar 0.50" in claim["measured"] and claim["verdict"] == INCONCLUSIVE, claim["measured"]


def test_close_means_are_inconclusive():
    # IQL 1 point above BC with std 10: the means are ordered, the paired interval spans 0.
    claims = _claims(make_results({(None, "bc"): {"ret": -31.0, "ret_sd": 10.0},
                                   (None, "iql"): {"ret": -30.0, "ret_sd": 10.0}}))
    assert claims[2]["verdict"] == INCONCLUSIVE, claims[2]["measured"]


def test_too_few_trials_decide_nothing():
    # 3 trials a cell: every comparison has too few paired seeds, every rate too wide an interval.
    claims = _claims(make_results(n=3))
    assert 3 < MIN_PAIRED_SEEDS
    for i in (0, 1, 2, 3, 4, 5):
        assert claims[i]["verdict"] == INCONCLUSIVE, (i, claims[i]["measured"])
    # 10 plunges all jammed: 10/10 cannot rule out a jam rate under 0.8 (Wilson [0.72, 1]).
    assert _claims(make_results(n=10))[1]["verdict"] == INCONCLUSIVE


def test_one_jammed_trial_cannot_swing_a_return_claim():
    # IQL 20 above BC on every seed, but one IQL trial on sand jammed at -2600: the mean
    # difference there turns negative, the IQM of the paired differences does not.
    results = make_results()
    trial = results["cells"]["sand"]["iql"]["trials"][0]
    trial.update({"return": -2600.0, "jammed": True, "success": False})
    claims = _claims(results)
    cells = results["cells"]["sand"]
    assert paired_difference(cells["iql"]["trials"], cells["bc"]["trials"])["mean"] < 0
    assert claims[2]["verdict"] == HOLDS, claims[2]["measured"]
    assert "jams iql 1/20, bc 0/20" in claims[2]["measured"]


def test_claims_not_measured_without_their_methods():
    results = make_results()
    for terrain in results["cells"].values():
        terrain.pop("bc", None)
        terrain.pop("general", None)
    results["methods"] = [m for m in METHODS if m not in ("bc", "general")]
    claims = _claims(results)
    assert claims[2]["verdict"] == NOT_MEASURED
    assert claims[5]["verdict"] == NOT_MEASURED
    assert claims[1]["verdict"] == HOLDS


def test_a_run_of_some_methods_says_which_and_measures_only_their_claims(tmp_path):
    results = make_results()
    kept = ("vertical_downward", "bc", "iql")
    results["cells"] = {t: {m: c for m, c in row.items() if m in kept} for t, row in results["cells"].items()}
    results["methods"] = list(kept)
    _write(tmp_path, results)
    report = write_report(tmp_path, n_boot=N_BOOT)
    verdicts = {c["id"]: c["verdict"] for c in report["claims"]}
    assert verdicts[1] == HOLDS and verdicts[2] == HOLDS
    assert {verdicts[i] for i in (0, 3, 4, 5, 6)} == {NOT_MEASURED}
    text = (tmp_path / "report.md").read_text()
    assert "this run evaluated Vertically downward, Behavioral cloning, Offline RL π_j (IQL) only" in text
    assert "left out Best fixed action" in text and "Methods: this run" in (tmp_path / "report.html").read_text()
    _write(tmp_path, make_results())  # every method: no such line
    write_report(tmp_path, n_boot=N_BOOT)
    assert "Methods: this run" not in (tmp_path / "report.md").read_text()


def test_a_partly_measured_claim_is_not_measured_unless_already_decided():
    results = make_results()
    del results["cells"]["sand"]["bc"]  # 4 of 5 terrains measured, IQL wins on each: "all 5" undecided
    assert _claims(results)[2]["verdict"] == NOT_MEASURED
    results = make_results({("pea_pebbles", "bc"): {"ret": -10.0}})
    del results["cells"]["sand"]["bc"]  # one loss already decides "all 5"
    assert _claims(results)[2]["verdict"] == FAILS


# ---------------------------------------------------------------- statistics


def test_bootstrap_ci_contains_the_mean_and_narrows_with_more_data():
    rng = np.random.default_rng(3)

    def sample(n_seeds, n_trials):
        offsets = rng.normal(0.0, 2.0, n_seeds)
        values = np.concatenate([o + rng.normal(-30.0, 5.0, n_trials) for o in offsets])
        return values, np.repeat(np.arange(n_seeds), n_trials)

    small_x, small_g = sample(2, 5)
    big_x, big_g = sample(8, 40)
    lo_s, hi_s, method = bootstrap_ci(small_x, small_g)
    lo_b, hi_b, _ = bootstrap_ci(big_x, big_g)
    assert lo_s <= small_x.mean() <= hi_s
    assert lo_b <= big_x.mean() <= hi_b
    assert hi_b - lo_b < 0.5 * (hi_s - lo_s)
    assert "2 training seeds" in method
    assert bootstrap_ci(small_x, small_g) == (lo_s, hi_s, method)  # fixed RNG seed: reproducible


def test_bootstrap_resamples_seeds_so_seed_spread_widens_the_interval():
    # Two training seeds 20 apart, tiny spread within each: only resampling seeds sees the seed-to-seed spread.
    rng = np.random.default_rng(4)
    x = np.concatenate([rng.normal(-20, 0.5, 10), rng.normal(-40, 0.5, 10)])
    groups = [0] * 10 + [1] * 10
    lo_g, hi_g, _ = bootstrap_ci(x, groups)
    lo_t, hi_t, method_t = bootstrap_ci(x, None)
    assert hi_g - lo_g > 1.5 * (hi_t - lo_t)
    assert method_t == "bootstrap over trials (no training seed)"
    lo_1, hi_1, method_1 = bootstrap_ci(x, [7] * 20)
    assert (lo_1, hi_1) == (lo_t, hi_t) and "1 training seed" in method_1
    assert np.isnan(bootstrap_ci([1.0])[0])


def test_iqm_interval_contains_the_iqm_and_ignores_one_outlier():
    rng = np.random.default_rng(7)
    x = rng.normal(-30.0, 3.0, 30)
    groups = [i % 3 for i in range(30)]
    lo, hi = iqm_ci(x, groups)
    assert lo <= iqm(x) <= hi and hi - lo < 5.0
    outlier = x.copy()
    outlier[0] = -2600.0
    lo_o, hi_o = iqm_ci(outlier, groups)
    assert lo_o > -40.0 and abs(iqm(outlier) - iqm(x)) < 1.0
    assert bootstrap_ci(outlier, groups)[0] < -100.0  # the mean's interval is dragged far down
    assert np.isnan(iqm_ci([1.0])[0])


def _trials_on_beds(bed_effect, gain, train_seeds):
    """One trial per (evaluation seed, training seed): the seed's bed effect plus the method's gain."""
    return [{"seed": 5_000_000 + i, "train_seed": ts, "return": float(b + gain + 0.1 * ts)}
            for i, b in enumerate(bed_effect) for ts in train_seeds]


def test_paired_difference_sees_a_consistent_gain_the_cells_intervals_hide():
    beds = np.random.default_rng(5).normal(-50.0, 20.0, 10)  # the bed moves a return by ~20
    a, b = _trials_on_beds(beds, 2.0, [0, 1, 2]), _trials_on_beds(beds, 0.0, [0, 1, 2])
    p = paired_difference(a, b)
    assert p["seeds"] == list(range(5_000_000, 5_000_010)) and p["a_better"] == 10
    assert p["mean"] == pytest.approx(2.0) and p["ci_low"] > 1.9 and p["ci_high"] < 2.1
    lo_a, _, _ = bootstrap_ci([t["return"] for t in a], [t["train_seed"] for t in a])
    _, hi_b, _ = bootstrap_ci([t["return"] for t in b], [t["train_seed"] for t in b])
    assert lo_a < hi_b  # unpaired, the two cells' intervals overlap
    # Only the seeds both ran are paired; none shared: None.
    assert paired_difference(a, b[3:])["seeds"] == list(range(5_000_001, 5_000_010))
    assert paired_difference(a[:3], b[3:]) is None
    assert np.isnan(paired_difference(a[:3], b[:3])["ci_low"])  # one seed: no interval


def test_return_claims_use_the_paired_interval():
    results = make_results()
    beds = np.random.default_rng(6).normal(-40.0, 20.0, 20)
    for t in TRAINING:  # IQL 2 points above BC on every bed, the bed's spread 20
        for m, gain in (("iql", 2.0), ("bc", 0.0)):
            results["cells"][t][m]["trials"] = [{**tr, "return": r["return"]} for tr, r in
                                                zip(results["cells"][t][m]["trials"],
                                                    _trials_on_beds(beds, gain, [0]), strict=True)]
    claim = _claims(results)[2]
    assert claim["verdict"] == HOLDS, claim["measured"]
    assert "paired IQM +2.00 [+2.00, +2.00] over 20 seeds" in claim["measured"]


def test_cell_stats_hand_computed():
    trials = [{"seed": i, "train_seed": 0, "return": r, "success": not j, "jammed": j, "steps": 10,
               "duration_s": d, "mean_contact_force_N": f, "max_contact_force_N": fm}
              for i, (r, j, d, f, fm) in enumerate([(-10.0, False, 2.0, 10.0, 20.0), (-20.0, False, 4.0, 20.0, 30.0),
                                                     (-90.0, True, 0.5, 60.0, 200.0), (-40.0, False, 6.0, 30.0, 40.0)])]
    s = cell_stats(trials, n_boot=100)
    assert s["return_mean"] == pytest.approx(-40.0)
    assert s["return_std"] == pytest.approx(np.std([-10, -20, -90, -40]))
    assert s["jam_rate"] == 0.25 and s["success_rate"] == 0.75 and s["n_jammed"] == 1
    assert s["duration_n"] == 3 and s["duration_mean_s"] == pytest.approx(4.0)  # the jammed 0.5 s left out
    assert s["contact_force_mean_N"] == pytest.approx(30.0)  # all trials
    assert s["max_contact_forces_N"] == [20.0, 30.0, 200.0, 40.0]
    assert s["return_iqm"] == pytest.approx(-30.0)  # middle two of -90, -40, -20, -10
    assert iqm(np.arange(8.0)) == pytest.approx(3.5)
    assert "1 training seed" in s["return_ci_method"]


def test_jamming_free_rate_is_monotone_and_hand_computed():
    trials = [{"max_contact_force_N": f, "jammed": j}
              for f, j in [(10.0, False), (20.0, False), (30.0, True), (40.0, False)]]
    assert list(jamming_free_rate(trials, [5, 10, 25, 35, 50])) == [0.0, 0.25, 0.5, 0.5, 0.75]
    rng = np.random.default_rng(5)
    many = [{"max_contact_force_N": float(f), "jammed": bool(j)}
            for f, j in zip(rng.gamma(3, 15, 300), rng.random(300) < 0.2, strict=True)]
    grid = np.linspace(0, 400, 500)
    curve = jamming_free_rate(many, grid)
    assert np.all(np.diff(curve) >= 0)
    assert curve[0] == 0.0 and curve[-1] == pytest.approx(1 - np.mean([t["jammed"] for t in many]))


def test_smoothing_has_no_lag_and_skips_nans():
    y = np.arange(100.0)
    assert np.allclose(fg.smooth(y, 5)[2:-2], y[2:-2])  # a centred average of a line is the line
    noisy = np.where(np.arange(100) % 2 == 0, 1.0, -1.0)
    assert np.abs(fg.smooth(noisy, 10)[10:-10]).max() <= 0.1
    with_nan = y.copy()
    with_nan[50] = np.nan
    assert np.isfinite(fg.smooth(with_nan, 5)).all()
    assert np.array_equal(fg.smooth(y, 1), y)


def test_pca_of_points_on_a_line_has_one_component():
    t = np.linspace(-1, 1, 20)
    points = np.outer(t, [1.0, 2.0, 0.5, -1.0, 3.0]) + 4.0
    proj, frac = fg.pca_2d(points)
    assert frac[0] == pytest.approx(1.0) and frac[1] == pytest.approx(0.0, abs=1e-12)
    assert np.allclose(np.abs(proj[:, 0]), np.abs(t) * np.linalg.norm([1.0, 2.0, 0.5, -1.0, 3.0]))


def test_terrain_separation_tells_a_held_out_cluster_apart_from_one_inside_a_training_cluster():
    rng = np.random.default_rng(0)
    a, b = rng.normal([0, 0], 0.1, (30, 2)), rng.normal([1, 0], 0.1, (30, 2))
    apart, inside = rng.normal([0, 3], 0.1, (10, 2)), rng.normal([1, 0], 0.1, (10, 2))
    points = np.concatenate([a, b, apart])
    names = ["a"] * 30 + ["b"] * 30 + ["new"] * 10
    sep = fg.terrain_separation(points, names, ["a", "b"])
    spread = np.sqrt(np.mean(np.concatenate([np.sum((a - a.mean(0)) ** 2, 1), np.sum((b - b.mean(0)) ** 2, 1)])))
    assert np.median(sep["new"]["nearest_other"]) == pytest.approx(3.0 / spread, rel=0.1)  # ~20 spreads away
    assert sep["new"]["own"] is None and not sep["new"]["training"]
    assert np.median(sep["a"]["own"]) < 1.5 < np.median(sep["a"]["nearest_other"])  # a sits in its own cluster
    assert set(sep["a"]["nearest_terrain"]) == {"b"}
    sep = fg.terrain_separation(np.concatenate([a, b, inside]), names, ["a", "b"])
    assert np.median(sep["new"]["nearest_other"]) < 1.5 and set(sep["new"]["nearest_terrain"]) == {"b"}
    with pytest.raises(ValueError, match="training terrain"):
        fg.terrain_separation(apart, ["new"] * 10, ["a"])


def test_table_marks_absent_cells_and_mostly_jammed_returns():
    results = make_results()
    table = table2(results, all_cell_stats(results["cells"], n_boot=N_BOOT))
    block = dict(table.blocks)["Fragmented rocks"]
    assert block[0][1].endswith("†")  # vertical downward mostly jammed
    assert block[0][4] == "–"  # BC: no dataset on the held-out terrain
    assert "0/20" in dict(table.blocks)["Sand"][-1][1]  # vertical downward does not jam on sand


def test_every_method_and_ablation_has_a_column_label():
    """A table column headed by a config name instead of words is a column a reader cannot read."""
    from excavrl.learning.ablations import ABLATIONS
    from excavrl.report.tables import METHOD_LABELS, METHODS

    unlabelled = [m for m in (*METHODS, *ABLATIONS) if m not in METHOD_LABELS]
    assert not unlabelled, f"no METHOD_LABELS entry for {unlabelled}"


# ---------------------------------------------------------------- missing inputs and malformed files


def test_missing_inputs_are_skipped_not_crashed(tmp_path):
    out = tmp_path / "run"
    out.mkdir()
    results = with_inputs(make_results(), out)
    _write(out, results)
    write_report(out, n_boot=N_BOOT)
    assert (out / "figures" / "z_demo.png").is_file()
    (out / "film" / "sand_iql.png").unlink()  # one picture gone: the strip is still made, with a note
    (out / "film" / "marble_chips_iql.png").write_bytes(b"not a png")  # one picture corrupt: likewise
    (out / "curves" / "broken.csv").write_text("epoch,q_loss\n1,2\n")  # no 'step' column
    results["training_curves"] = {"iql/sand/seed0": "curves/does_not_exist.csv", "iql/x/seed0": "curves/broken.csv"}
    results["z_demo"] = None
    for terrain in results["cells"].values():
        terrain.pop("demos_teleop", None)
    _write(out, results)
    report = write_report(out, n_boot=N_BOOT)
    skipped = report["skipped"]
    assert "figures/training_curves.png" in skipped and "figures/z_demo.png" in skipped
    notes = [v for k, v in skipped.items() if k.startswith("figures/filmstrips.png#")]
    assert any("sand/iql" in v for v in notes) and any("marble_chips/iql" in v for v in notes)
    assert "demos_teleop" in skipped["cells.sand"]
    assert not (out / "figures" / "z_demo.png").exists(), "a stale figure from the previous run was left"
    assert (out / "figures" / "filmstrips.png").is_file()
    assert "z_demo.png: skipped" in (out / "report.md").read_text()
    assert {c["id"] for c in report["claims"]} == {0, 1, 2, 3, 4, 5, 6}

    # Nothing but the cells: every optional figure skipped, tables and report still written.
    bare = make_results()
    bare["cells"] = {"sand": {"iql": bare["cells"]["sand"]["iql"]}}
    _write(tmp_path / "bare", bare)
    report = write_report(tmp_path / "bare", n_boot=N_BOOT)
    assert "figures/duration_force.png" in report["skipped"] and "figures/filmstrips.png" in report["skipped"]
    assert (tmp_path / "bare" / "report.html").is_file() and (tmp_path / "bare" / "table2.csv").is_file()
    assert all(c["verdict"] == NOT_MEASURED for c in report["claims"] if c["id"] != 6)


def _drop(results: dict, path: list):
    obj = results
    for key in path[:-1]:
        obj = obj[key]
    del obj[path[-1]]


@pytest.mark.parametrize("path, named", [
    (["preset"], "'preset'"),
    (["terrains", "held_out"], "'terrains.held_out'"),
    (["cells", "sand", "iql", "trials", 3, "max_contact_force_N"], "'cells.sand.iql.trials[3].max_contact_force_N'"),
    (["cells", "wood_blocks", "bc", "n"], "'cells.wood_blocks.bc.n'"),
    (["z_demo"], "'z_demo'"),
    (["peak_rss_MB"], "'peak_rss_MB'"),
])
def test_malformed_results_name_the_missing_key(tmp_path, path, named):
    results = make_results()
    _drop(results, path)
    _write(tmp_path, results)
    with pytest.raises(ResultsError, match=re.escape(f"missing key {named}")):
        write_report(tmp_path, n_boot=N_BOOT)


def test_malformed_values_are_named():
    good = make_results()
    cases = [
        (lambda r: r["cells"]["sand"]["iql"].__setitem__("n", 99), "'cells.sand.iql.n' is 99"),
        (lambda r: r["cells"]["sand"]["iql"]["trials"][0].__setitem__("return", float("nan")),
         "'cells.sand.iql.trials[0].return' must be number"),
        (lambda r: r["cells"]["sand"]["iql"]["trials"][0].__setitem__("jammed", 1),
         "'cells.sand.iql.trials[0].jammed' must be bool"),
        (lambda r: r["cells"].__setitem__("moon_dust", {}), "'cells.moon_dust': terrain not listed"),
        (lambda r: r["cells"]["sand"].__setitem__("ppo", r["cells"]["sand"]["iql"]), "'cells.sand.ppo': method"),
        (lambda r: r.__setitem__("z_demo", {"points": [[1.0, 2.0], [1.0]], "terrains": ["sand", "sand"],
                                            "probe_accuracy": None}), "'z_demo.points[1]' has 1 numbers"),
        (lambda r: r.__setitem__("z_demo", {"points": [[1.0], [2.0]], "terrains": ["sand", "sand"],
                                            "probe_accuracy": None, "products_probe_accuracy": "high"}),
         "'z_demo.products_probe_accuracy' must be number|null"),
        (lambda r: r.__setitem__("resumed_stages", ["policies", 3]), "'resumed_stages[1]' must be str"),
    ]
    for mutate, message in cases:
        results = copy.deepcopy(good)
        mutate(results)
        with pytest.raises(ResultsError, match=re.escape(message)):
            validate_results(results)


def test_no_results_file_and_bad_json(tmp_path):
    with pytest.raises(FileNotFoundError, match="results.json"):
        load_results(tmp_path)
    (tmp_path / "results.json").write_text("{not json")
    with pytest.raises(ResultsError, match="not valid JSON"):
        load_results(tmp_path)


def test_wall_time_total_counts_each_stage_once_and_shows_steal():
    from excavrl.report.report import _wall_rows

    results = {"wall_time_s": {"data": 10.0, "train": 20.0, "total_before_report": 31.0, "total": 35.0},
               "cpu_share_by_stage": {"data": {"steal_fraction": 0.25}, "train": None}, "peak_rss_MB": None}
    rows = dict(_wall_rows(results))
    assert rows["total (stages before the report)"].startswith("31.0 s")  # not the sum of the totals too
    assert "25% of CPU time stolen" in rows["data"] and "stolen" not in rows["train"]
    assert "total" not in rows and rows["peak memory (the run's processes together, PSS)"] == "not measured"
    assert "resumed" not in rows["data"] + rows["total (stages before the report)"]
    rows = dict(_wall_rows({**results, "resumed_stages": ["train"]}))
    assert "resumed" in rows["train"] and "resumed" not in rows["data"]
    assert "1 stage(s) resumed" in rows["total (stages before the report)"]
    rows = dict(_wall_rows({**results, "skipped_stages": ["data", "train"], "resumed_stages": ["train"]}))
    total = rows["total (stages before the report)"]
    assert total.startswith("30.0 s") and "this run: 31.0 s" in total  # a rerun's own seconds would say ~0
    assert "earlier run" in rows["data"] and "it had resumed" in rows["train"]


def test_ablations_get_their_own_table_with_paired_differences():
    from excavrl.report.tables import table4

    results = make_results()
    assert table4(results, all_cell_stats(results["cells"], n_boot=N_BOOT)) is None
    rng = np.random.default_rng(9)
    for t in TRAINING:  # IQL without encoders: 10 points below IQL
        results["cells"][t]["iql_no_encoders"] = {"n": 20, "trials": make_trials(rng, {**GOOD["iql"], "ret": -40.0},
                                                                              20, [0, 1])}
    results["methods"] = [*METHODS, "iql_no_encoders"]
    table = table4(results, all_cell_stats(results["cells"], n_boot=N_BOOT))
    assert table.header[2:] == ("Offline RL π_j (IQL)", "π_j without encoders")
    assert any(n.startswith("Offline RL π_j (IQL) − iql_no_encoders on Sand: paired IQM +1") for n in table.notes)


def test_the_header_says_which_beds_the_evaluations_ran_on(tmp_path):
    from excavrl.report.report import beds_summary

    assert "not recorded" in beds_summary(make_results())
    results = make_results()
    results["beds"] = {"demonstrations": "training", "evaluation": "evaluation",
                       "per_split": {"training": 64, "evaluation": 64}}
    text = beds_summary(results)
    assert "every evaluation ran on evaluation beds (64 per terrain)" in text and "training beds" in text
    out = tmp_path / "run"
    out.mkdir()
    _write(out, results)
    write_report(out, n_boot=N_BOOT)
    assert text in (out / "report.md").read_text()


def test_python_m_excavrl_report_rewrites_a_runs_report(tmp_path, capsys):
    from excavrl.report.__main__ import main

    out = tmp_path / "run"
    out.mkdir()
    _write(out, make_results())
    assert main([str(out)]) == 0
    printed = capsys.readouterr().out
    assert "claim 1:" in printed and str(out / "report.html") in printed
    assert main([]) == 2  # no folder: the usage

"""The reproduction pipeline: stage skipping by input hash, and the tiny preset end to end with a resume."""

import csv
import dataclasses
import json
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from excavrl.pipeline.config import ReproduceConfig, preset
from excavrl.pipeline.reproduce import Pipeline


def _pipe(tmp_path, log):
    return Pipeline(preset("tiny"), tmp_path, workers=1, log=log.append)


def test_stage_runs_once_per_input_hash_and_clears_other_outputs(tmp_path):
    log, calls = [], []
    pipe = _pipe(tmp_path, log)

    def fn(folder):
        calls.append(folder)
        (folder / "out.txt").write_text("x")
        return {"n": len(calls)}

    pipe._stage("demo", {"a": 1}, fn)
    pipe._stage("demo", {"a": 1}, fn)
    assert len(calls) == 1 and any("up to date" in m for m in log)
    (tmp_path / "demo" / "stale.txt").write_text("from a=1")
    pipe._stage("demo", {"a": 2}, fn)
    assert len(calls) == 2
    assert not (tmp_path / "demo" / "stale.txt").exists()  # never mixed with outputs of other inputs


def test_a_finished_stage_whose_read_outputs_are_damaged_runs_again(tmp_path):
    # Later stages read cells.json (and the encoders): a damaged or missing one is not trusted
    # because the stage's marker says done; it is kept aside and the stage runs again.
    log, calls = [], []
    pipe = _pipe(tmp_path, log)

    def fn(folder):
        calls.append(folder)
        (folder / "cells.json").write_text(json.dumps({"n": len(calls)}))
        return {}

    pipe._stage("evaluate", {"a": 1}, fn, intact=("cells.json",))
    (tmp_path / "evaluate" / "cells.json").write_bytes(b'{"n": 1')  # truncated
    with pytest.warns(UserWarning, match="cells.json"):
        pipe._stage("evaluate", {"a": 1}, fn, intact=("cells.json",))
    assert len(calls) == 2 and json.loads((tmp_path / "evaluate" / "cells.json").read_text()) == {"n": 2}
    assert (tmp_path / "evaluate" / "cells.json.corrupt").read_bytes() == b'{"n": 1'
    (tmp_path / "evaluate" / "cells.json").unlink()
    pipe._stage("evaluate", {"a": 1}, fn, intact=("cells.json",))
    assert len(calls) == 3 and any("cells.json is missing" in m for m in log)
    pipe._stage("evaluate", {"a": 1}, fn, intact=("cells.json",))
    assert len(calls) == 3  # intact again: skipped

def test_a_stage_computed_by_other_code_runs_again_unless_kept(tmp_path, monkeypatch):
    from excavrl.pipeline import reproduce
    from excavrl.report.report import code_summary

    log, calls = [], []

    def fn(folder):
        calls.append(folder)
        return {}

    mine = {"source_hash": "aaaa", "commit": "c0ffee", "dirty": False}
    monkeypatch.setattr(reproduce, "code_version", lambda: mine)
    record = _pipe(tmp_path, log)._stage("demo", {"a": 1}, fn)
    assert record["code"] == mine and len(calls) == 1
    other = {"source_hash": "bbbb", "commit": "decade", "dirty": True}
    monkeypatch.setattr(reproduce, "code_version", lambda: other)
    _pipe(tmp_path, log)._stage("demo", {"a": 1}, fn)
    assert len(calls) == 2  # other code: computed again
    # Kept on request: a stage another code version computed the ordinary way (its code pinned);
    # a stage first run under the option is recorded without the pin and kept from then on.
    kept = Pipeline(preset("tiny"), tmp_path, workers=1, log=log.append, reuse_other_code=True)
    monkeypatch.setattr(reproduce, "code_version", lambda: mine)
    kept._stage("demo", {"a": 1}, fn)
    assert len(calls) == 2 and "computed by other code (bbbb)" in log[-1]
    kept._stage("later", {"demo": kept.hashes["demo"]}, fn)
    kept._stage("later", {"demo": kept.hashes["demo"]}, fn)
    assert len(calls) == 3 and "computed by other code" not in log[-1]
    monkeypatch.setattr(reproduce, "code_version", lambda: other)
    kept._stage("later", {"demo": kept.hashes["demo"]}, fn)
    assert len(calls) == 3 and "computed by other code (aaaa)" in log[-1]
    kept._stage("demo", {"a": 2}, fn)  # other inputs: computed again, whatever the option
    assert len(calls) == 4
    # A chain computed the ordinary way by other code is kept whole: the later stage's key
    # carries the earlier one's recorded hash.
    fresh = tmp_path / "fresh"
    pinned = Pipeline(preset("tiny"), fresh, workers=1, log=log.append)
    pinned._stage("demo", {"a": 1}, fn)
    pinned._stage("later", {"demo": pinned.hashes["demo"]}, fn)
    assert len(calls) == 6
    monkeypatch.setattr(reproduce, "code_version", lambda: mine)
    keep = Pipeline(preset("tiny"), fresh, workers=1, log=log.append, reuse_other_code=True)
    keep._stage("demo", {"a": 1}, fn)
    keep._stage("later", {"demo": keep.hashes["demo"]}, fn)
    assert len(calls) == 6 and "computed by other code (bbbb)" in log[-1]
    two = code_summary({"versions": {}, "stage_code": {"data": mine, "demo": other}})
    assert "2 code versions" in two and "decade with uncommitted changes" in two and "c0ffee" in two


def test_a_stage_that_keeps_an_interrupted_runs_work_says_it_resumed(tmp_path):
    log = []
    pipe = _pipe(tmp_path, log)

    def interrupted(folder):
        (folder / "job0.json").write_text("finished before the kill")
        raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        pipe._stage("demo", {"a": 1}, interrupted)
    record = pipe._stage("demo", {"a": 1}, lambda folder: {})
    assert record["resumed"] is True and pipe.records["demo"]["resumed"] and "stage demo: resuming" in log
    assert json.loads((tmp_path / "stages" / "demo.json").read_text())["resumed"] is True
    assert pipe._stage("fresh", {"a": 1}, lambda folder: {})["resumed"] is False
    assert pipe.skipped == set()
    pipe._stage("demo", {"a": 1}, lambda folder: {})
    assert pipe.skipped == {"demo"} and pipe.records["demo"]["resumed"]  # done before: its record says it resumed
    assert record["peak_rss_MB"] > 10 and pipe.records["demo"]["peak_rss_MB"] == record["peak_rss_MB"]  # for the report
    pipe._stage("demo", {"a": 2}, lambda folder: {})  # other inputs: the old work is cleared, not resumed
    assert pipe.records["demo"]["resumed"] is False


def test_a_run_folder_of_another_preset_is_refused_untouched(tmp_path):
    held = json.dumps({"config": preset("quick").to_dict(), "versions": {}})
    (tmp_path / "config.json").write_text(held)
    (tmp_path / "stages").mkdir()
    (tmp_path / "stages" / "data.json").write_text("{}")
    with pytest.raises(ValueError, match="holds a run of the 'quick' preset.*new folder"):
        _pipe(tmp_path, []).run()
    assert (tmp_path / "config.json").read_text() == held
    assert sorted(p.name for p in tmp_path.rglob("*")) == ["config.json", "data.json", "stages"]
    (tmp_path / "config.json").write_text("[1, 2]")
    with pytest.raises(ValueError, match="not a reproduction's config.json"):
        _pipe(tmp_path, []).run()


def test_config_errors_name_the_field():
    with pytest.raises(ValueError, match="demo_k"):
        ReproduceConfig("x", ("sand",), (), scripted_episodes=2, teleop_episodes=0, demo_k=3, train_seeds=(0,),
                        encoder_steps=1, iql_steps=1, bc_steps=1, finetune_rounds=1, eval_trials=1)
    with pytest.raises(ValueError, match="both a training and a held-out"):
        ReproduceConfig("x", ("sand",), ("sand",), scripted_episodes=2, teleop_episodes=0, demo_k=1,
                        train_seeds=(0,), encoder_steps=1, iql_steps=1, bc_steps=1, finetune_rounds=1, eval_trials=1)
    with pytest.raises(ValueError, match="unknown method.*'sac'.*valid: vertical_downward"):
        dataclasses.replace(preset("tiny"), methods=("iql", "sac"))
    with pytest.raises(ValueError, match="methods=\\[\\]: empty"):
        dataclasses.replace(preset("tiny"), methods=())
    with pytest.raises(ValueError, match="demo_decoder='next'.*valid: next_context, action_response"):
        dataclasses.replace(preset("tiny"), demo_decoder="next")
    with pytest.raises(ValueError, match="z_demo_dim=0 must be >= 1"):
        dataclasses.replace(preset("tiny"), z_demo_dim=0)


def test_a_config_file_names_demonstrations_relative_to_its_folder(tmp_path):
    from excavrl.pipeline.config import load_config, preset_path

    (tmp_path / "cfg").mkdir()
    text = preset_path("tiny").read_text() + 'demonstrations_from = "../shipped"\n'
    (tmp_path / "cfg" / "run.toml").write_text(text)
    assert load_config(tmp_path / "cfg" / "run.toml").demonstrations_from == str((tmp_path / "shipped").resolve())
    assert Path(preset("quick").demonstrations_from, "staging").is_dir()  # the shipped datasets, in the checkout


def test_only_the_work_the_evaluated_methods_need_is_done(tmp_path, monkeypatch):
    """methods=(plunge, BC, IQL): no general policy, no fine-tuning, no fixed-action search, and
    only those cells are evaluated."""
    import excavrl.pipeline.evaluate as ev
    import excavrl.pipeline.fixed_action as fa
    from excavrl.pipeline import policies, reproduce

    cfg = dataclasses.replace(preset("tiny"), training_terrains=("sand", "wood_blocks"),
                              held_out_terrains=("red_mulch",), methods=("vertical_downward", "bc", "iql"),
                              ablations=())
    jobs, cells = [], {}
    monkeypatch.setattr(reproduce, "run_tasks", lambda fn, tasks, *a, **k: jobs.append(list(tasks)) or [])
    monkeypatch.setattr(fa, "search", lambda *a, **k: pytest.fail("the fixed-action search ran"))
    monkeypatch.setattr(ev, "evaluate_cells", lambda runs, *a, **k: cells.update(runs) or {})
    monkeypatch.setattr(reproduce.Pipeline, "z_demo", lambda self, terrain: [0.0])
    monkeypatch.setattr(policies, "checkpoint_spec", lambda path, z: {"kind": "checkpoint", "path": str(path)})
    pipe = Pipeline(cfg, tmp_path, workers=1, log=lambda m: None)
    pipe.hashes.update(encoders="e", data="d")
    pipe._seeds = {}
    pipe.policies(), pipe.ablations(), pipe.finetune(), pipe.fixed_action(), pipe.evaluate()
    trained = sorted((Path(j.dest).relative_to(tmp_path).parts[1:3]) for j in jobs[0])
    assert trained == [("bc", "sand"), ("bc", "wood_blocks"), ("iql", "sand"), ("iql", "wood_blocks")]
    assert not any(jobs[1:]), "fine-tuning or an ablation ran jobs"
    assert sorted(cells) == sorted([(t, m, s) for t in ("sand", "wood_blocks") for m, s in
                                    (("vertical_downward", None), ("bc", 0), ("iql", 0))]
                                   + [("red_mulch", "vertical_downward", None)])


def test_tiny_pipeline_end_to_end_resumes_after_an_interruption(tmp_path):
    import torch

    torch.set_num_threads(1)
    log = []
    pipe = _pipe(tmp_path, log)

    def interrupted(folder):
        raise KeyboardInterrupt

    pipe.evaluate = lambda: pipe._stage("evaluate", {"finetune": pipe.hashes["finetune"]}, interrupted)
    with pytest.raises(KeyboardInterrupt):
        pipe.run()
    assert not (tmp_path / "results.json").exists()
    log2 = []
    report = _pipe(tmp_path, log2).run()
    for stage in ("data", "fixed_action", "encoders", "policies", "ablations", "finetune"):
        assert any(f"stage {stage}: up to date" in m for m in log2), stage
    assert any("stage evaluate: running" in m for m in log2)
    results = json.loads((tmp_path / "results.json").read_text())
    assert results["skipped_stages"] == ["ablations", "data", "encoders", "finetune", "fixed_action", "policies"]
    # The best fixed action runs on the training terrain only, searched on training beds.
    assert "fixed_action" in results["cells"]["sand"] and "fixed_action" not in results["cells"]["wood_blocks"]
    # The ablation (IQL without encoders) trained and evaluated beside IQL, in Table 4.
    assert "iql_no_encoders" in results["cells"]["sand"] and (tmp_path / "table4.md").is_file()
    assert set(results["cells"]) == {"sand", "wood_blocks"}
    assert results["cells"]["sand"]["iql"]["n"] == 1 and "general_finetuned" in results["cells"]["wood_blocks"]
    # The cells `evaluated_cells` names (what `--summarize` expects) are the ones evaluated.
    evaluated = {(t, m) for t, m, _ in _pipe(tmp_path, []).evaluated_cells()}
    assert evaluated == {(t, m) for t, row in results["cells"].items() for m in row}
    # Every method of a terrain, the demonstrators included, runs on the same evaluation seeds (paired).
    seeds = {m: [t["seed"] for t in cell["trials"]] for m, cell in results["cells"]["sand"].items()}
    assert {"vertical_downward", "fixed_action", "demos_scripted", "demos_teleop", "bc", "iql"} <= set(seeds)
    assert len({tuple(v) for v in seeds.values()}) == 1, seeds
    # No evaluation runs on a bed that made training data or fine-tuning episodes.
    from excavrl.data.store import staged_episodes
    from excavrl.envs import PenetrationConfig

    cfg = PenetrationConfig()
    evaluation_beds, training_beds = set(cfg.bed_range("evaluation")), set(cfg.bed_range("training"))
    for terrain, cell in results["cells"].items():
        for method, trials in cell.items():
            assert {t["bed"] for t in trials["trials"]} <= evaluation_beds, (terrain, method)
    demos = [ep for t in ("sand", "wood_blocks") for ep in staged_episodes(tmp_path / "data", t, "scripted")]
    assert demos and {ep.meta["bed"] for ep in demos} <= training_beds
    for name in ("table2.csv", "table3.csv"):
        rows = list(csv.DictReader(open(tmp_path / name)))
        assert rows and "return_mean" in rows[0]
    # The filmstrips show the first evaluation trial of the plunge and the row's policy on each
    # terrain, rendered from the states those trials recorded.
    assert len(list((tmp_path / "evaluate" / "states").glob("*.npz"))) == 4
    assert set(results["filmstrips"]) == {"sand", "wood_blocks"}
    html = (tmp_path / "report.html").read_text()
    assert "data:image/png;base64," in html and len(report["claims"]) == 7
    assert "every evaluation ran on evaluation beds" in html and "Code behind these numbers" in html
    assert results["stage_code"]["fixed_action"]["source_hash"] == results["stage_code"]["evaluate"]["source_hash"]
    assert (tmp_path / "report.md").read_text().count("|") > 20


def test_evaluate_cells_returns_each_cells_trials_in_seed_order(monkeypatch):
    from excavrl.pipeline import evaluate as ev

    ran = []

    def fake_trial(task):
        terrain, spec, seed = task
        ran.append(task)
        return {"terrain": terrain, "seed": seed, "policy": spec["name"], "train_seed": None}

    settled = []
    monkeypatch.setattr(ev, "_trial", fake_trial)
    monkeypatch.setattr(ev, "prepare_beds",
                        lambda episodes, workers, split, **k: settled.append((sorted(episodes), split)))
    cells = {("sand", "a", 0): ("sand", {"name": "a"}, 0), ("wood_blocks", "b", 1): ("wood_blocks", {"name": "b"}, 1)}
    out = ev.evaluate_cells(cells, [7, 8, 9], workers=1)
    assert len(ran) == 6  # one queue for every trial of every cell
    # Before any trial, the beds of every trial are asked for, on the evaluation split.
    assert settled == [(sorted((t, s) for t in ("sand", "wood_blocks") for s in (7, 8, 9)), "evaluation")]
    assert [t["seed"] for t in out[("sand", "a", 0)]] == [7, 8, 9]
    assert {t["policy"] for t in out[("wood_blocks", "b", 1)]} == {"b"}
    assert {t["train_seed"] for t in out[("wood_blocks", "b", 1)]} == {1}
    assert ev.evaluate("sand", {"name": "a"}, [3], workers=1, train_seed=2)[0] == {
        "terrain": "sand", "seed": 3, "policy": "a", "train_seed": 2}


def test_evaluate_cells_with_a_log_runs_only_the_trials_it_lacks(monkeypatch, tmp_path):
    from excavrl.pipeline import evaluate as ev

    ran = []

    def fake_trial(task):
        terrain, spec, seed = task
        ran.append(seed)
        return {"terrain": terrain, "seed": seed, "return": -float(seed), "train_seed": None}

    monkeypatch.setattr(ev, "_trial", fake_trial)
    log = tmp_path / "trials.jsonl"
    cells = {"a": ("sand", {"kind": "checkpoint", "path": "p", "z_demo": [0.5]}, 0)}
    first = ev.evaluate_cells(cells, [7, 8], workers=1, log=log)
    with log.open("a") as f:
        f.write('{"task_key": "torn')  # a kill mid-write
    out = ev.evaluate_cells(cells, [7, 8, 9], workers=1, log=log)
    assert ran == [7, 8, 9]  # the two logged trials did not run again
    assert out["a"][:2] == first["a"] and [t["seed"] for t in out["a"]] == [7, 8, 9]
    assert "task_key" not in out["a"][0] and out["a"][2]["train_seed"] == 0
    other = {"a": ("sand", {"kind": "checkpoint", "path": "p", "z_demo": [0.6]}, 0)}  # another policy: runs anew
    ev.evaluate_cells(other, [7], workers=1, log=log)
    assert ran == [7, 8, 9, 7]


def test_an_evaluation_trial_records_the_filmstrip_states_the_picture_is_rendered_from(tmp_path):
    """The filmstrip of an evaluation trial, rendered from the states that trial recorded, is
    the filmstrip of simulating that trial again (on its evaluation bed); recording changes
    nothing in the trial, and a file of another trial or a damaged one is not used."""
    import imageio.v3 as iio

    from excavrl.pipeline import evaluate as ev
    from excavrl.pipeline.policies import build_policy
    from excavrl.policies.render import render_episode, render_states

    spec = {"kind": "baseline", "name": "vertical_downward"}
    task = ("sand", spec, ev.eval_seeds(1)[0])
    path = ev.states_file(tmp_path, "sand", "vertical_downward", task)
    assert ev._trial((*task, str(path))) == ev._trial(task)
    states = ev.load_states(path, task)
    assert states is not None and len(states) == 6
    assert ev.load_states(path, ("sand", spec, task[2] + 1)) is None  # another trial's file
    render_states("sand", states, str(tmp_path / "recorded.png"), task[2], size=(60, 80), bed_split="evaluation")
    render_episode("sand", build_policy(spec), str(tmp_path / "simulated.png"), task[2], size=(60, 80),
                   bed_split="evaluation")
    assert np.array_equal(iio.imread(tmp_path / "recorded.png"), iio.imread(tmp_path / "simulated.png"))
    with pytest.raises(ValueError, match="do not fit"):
        render_states("sand", states[:, :-1], str(tmp_path / "x.png"), task[2], size=(60, 80))
    path.write_bytes(path.read_bytes()[:100])  # torn
    assert ev.load_states(path, task) is None


def test_another_held_out_terrain_reruns_finetuning_but_not_the_encoders_or_policies(tmp_path, monkeypatch):
    import dataclasses

    import excavrl.data.collect as collect
    import excavrl.learning as learning
    from excavrl.pipeline import reproduce

    # The stages' work stubbed out: only which stages run is under test.
    monkeypatch.setattr(collect, "collect", lambda reqs, folder, workers: {})
    monkeypatch.setattr(collect, "remove_stale", lambda reqs, folder: [])
    monkeypatch.setattr(learning, "train_encoders", lambda *a, **k: None)
    monkeypatch.setattr(reproduce, "run_tasks", lambda *a, **k: [])
    monkeypatch.setattr(reproduce.Pipeline, "_damaged_outputs", staticmethod(lambda folder, intact: []))  # none made

    def skipped(held_out):
        log = []
        pipe = Pipeline(dataclasses.replace(preset("tiny"), held_out_terrains=held_out), tmp_path, workers=1,
                        log=log.append)
        pipe.data(), pipe.encoders(), pipe.policies(), pipe.finetune()
        return {m.split(":")[0].removeprefix("stage ") for m in log if "up to date" in m}

    assert skipped(("wood_blocks",)) == set()
    assert skipped(("wood_blocks",)) == {"data", "encoders", "policies", "finetune"}
    assert skipped(("wood_blocks", "red_mulch")) == {"encoders", "policies"}  # its demos: new z_demo, fine-tuning


def test_the_ablations_stage_trains_each_variant_for_every_seed(tmp_path, monkeypatch):
    import dataclasses

    from excavrl.pipeline import reproduce

    cfg = dataclasses.replace(preset("tiny"), training_terrains=("sand", "wood_blocks"), held_out_terrains=(),
                              train_seeds=(0, 1), ablations=("iql_no_encoders", "general_unjammed_scale"))
    jobs = []
    monkeypatch.setattr(reproduce, "run_tasks", lambda fn, tasks, *a, **k: jobs.extend(tasks) or [])
    pipe = Pipeline(cfg, tmp_path, workers=1, log=lambda m: None)
    pipe.hashes["encoders"] = "e"
    pipe._seeds = {}
    pipe.ablations()
    by = {(Path(j.dest).relative_to(tmp_path).parts[1:3], j.seed): j for j in jobs}
    assert len(jobs) == 2 * 2 + 1 * 2  # per-terrain variant on 2 terrains, general variant once, 2 seeds each
    sand = by[(("iql_no_encoders", "sand"), 1)]
    assert sand.kind == "iql" and not sand.encoders and sand.terrains == ("sand",)
    general = by[(("general_unjammed_scale", "all"), 0)]
    assert general.encoders and general.settings["reward_scaling"] == "unjammed_range"
    assert general.terrains == ("sand", "wood_blocks")
    with pytest.raises(ValueError, match="Unknown ablation 'no_such'.*iql_no_encoders"):
        dataclasses.replace(cfg, ablations=("no_such",))


def test_the_z_demo_ablations_run_the_general_policys_own_weights_with_zero_or_another_terrains_z_demo(
        tmp_path, monkeypatch):
    import excavrl.pipeline.evaluate as ev
    from excavrl.pipeline import policies, reproduce

    cfg = dataclasses.replace(preset("tiny"), training_terrains=("sand", "wood_blocks"),
                              held_out_terrains=("red_mulch",), methods=("general",),
                              ablations=("general_zero_z_demo", "general_other_z_demo"), filmstrips=False)
    jobs, cells = [], {}
    own = {"sand": [0.5, -0.5], "wood_blocks": [1.0, 2.0], "red_mulch": [3.0, 3.0]}
    monkeypatch.setattr(reproduce, "run_tasks", lambda fn, tasks, *a, **k: jobs.append(list(tasks)) or [])
    monkeypatch.setattr(ev, "evaluate_cells", lambda runs, *a, **k: cells.update(runs) or {})
    monkeypatch.setattr(reproduce.Pipeline, "z_demo", lambda self, terrain: own[terrain])
    monkeypatch.setattr(policies, "checkpoint_spec", lambda path, z: {"path": str(path), "z_demo": z})
    pipe = Pipeline(cfg, tmp_path, workers=1, log=lambda m: None)
    pipe.hashes.update(encoders="e", data="d")
    pipe._seeds = {}
    pipe.policies(), pipe.ablations(), pipe.finetune(), pipe.fixed_action(), pipe.evaluate()
    assert [Path(j.dest).relative_to(tmp_path).parts[1] for j in jobs[0]] == ["general"]
    assert not any(jobs[1:]), "the ablation trained weights of its own"
    donor = {"sand": "wood_blocks", "wood_blocks": "sand", "red_mulch": "sand"}  # held out: the first's
    for terrain in ("sand", "wood_blocks", "red_mulch"):
        full, zero, other = (cells[(terrain, m, 0)][1] for m in ("general", "general_zero_z_demo",
                                                                  "general_other_z_demo"))
        assert zero["path"] == other["path"] == full["path"] and full["z_demo"] == own[terrain]
        assert zero["z_demo"] == [0.0, 0.0] and other["z_demo"] == own[donor[terrain]]
    with pytest.raises(ValueError, match="methods must include 'general'"):
        dataclasses.replace(cfg, methods=("iql",))
    with pytest.raises(ValueError, match="general_other_z_demo.*two or more training terrains"):
        dataclasses.replace(cfg, training_terrains=("sand",))


def test_a_finished_finetuning_job_is_kept_and_a_changed_one_runs_again(tmp_path):
    from excavrl.pipeline.jobs import FinetuneJob, finetune_record, run_finetune_job
    from excavrl.runtime.files import write_json_atomic

    def job(out, rounds):
        return FinetuneJob(str(out), {("sand", "scripted"): {2, 1}}, "iql", str(out / "policies/iql/sand/seed0"),
                            "sand", ("sand",), False, str(out / "finetune/iql_finetuned/sand/seed0"), 0, rounds, 1)

    done = job(tmp_path, 3)
    write_json_atomic(tmp_path / "finetune/iql_finetuned/sand/seed0/done.json", {"job": finetune_record(done)})
    assert "done before, kept" in run_finetune_job(done)
    moved = tmp_path / "moved"
    moved.mkdir()
    (tmp_path / "finetune").rename(moved / "finetune")
    assert "done before, kept" in run_finetune_job(job(moved, 3))  # paths are recorded relative to the run
    with pytest.raises(Exception, match="seed0"):  # 4 rounds: not the job that finished; it loads its source
        run_finetune_job(job(moved, 4))
    assert not (moved / "finetune/iql_finetuned/sand/seed0/done.json").exists()


def test_checkpoint_spec_keys_trials_to_the_weights(tmp_path):
    import torch

    from excavrl.learning.checkpoint import CheckpointError, save_run_checkpoint, step_dir
    from excavrl.pipeline.policies import checkpoint_spec

    with pytest.raises(CheckpointError, match="no checkpoint here"):
        checkpoint_spec(tmp_path, None)
    save_run_checkpoint(tmp_path, 1, {"w": torch.zeros(3)}, {"algo": "bc"})
    first = checkpoint_spec(tmp_path, [0.5])
    assert first["kind"] == "checkpoint" and first["z_demo"] == [0.5]
    assert checkpoint_spec(step_dir(tmp_path, 1), [0.5])["weights"] == first["weights"]
    save_run_checkpoint(tmp_path, 2, {"w": torch.ones(3)}, {"algo": "bc"})  # newer weights: another policy
    assert checkpoint_spec(tmp_path, [0.5])["weights"] != first["weights"]


def test_evaluate_cells_starts_the_first_trials_of_every_cell_before_the_rest(monkeypatch):
    from excavrl.pipeline import evaluate as ev

    ran = []

    def fake_trial(task):
        terrain, spec, seed = task
        ran.append((spec["name"], seed))
        return {"terrain": terrain, "seed": seed, "policy": spec["name"], "train_seed": None}

    monkeypatch.setattr(ev, "_trial", fake_trial)
    cells = {"a": ("sand", {"name": "a"}, 0), "b": ("sand", {"name": "b"}, 0)}
    out = ev.evaluate_cells(cells, [7, 8, 9], workers=1, first=1)
    assert ran == [("a", 7), ("b", 7), ("a", 8), ("a", 9), ("b", 8), ("b", 9)]
    assert [t["seed"] for t in out["a"]] == [7, 8, 9] and {t["policy"] for t in out["b"]} == {"b"}
    assert out == ev.evaluate_cells(cells, [7, 8, 9], workers=1)  # the order changes nothing else


def test_summarize_evaluation_places_logged_trials_in_their_cells_while_a_run_evaluates(tmp_path):
    import dataclasses

    import torch
    from typer.testing import CliRunner

    from excavrl.cli import app
    from excavrl.learning.checkpoint import save_run_checkpoint
    from excavrl.pipeline.evaluate import eval_seeds, trial_key
    from excavrl.pipeline.policies import checkpoint_spec
    from excavrl.pipeline.reproduce import summarize_evaluation

    cfg = dataclasses.replace(preset("tiny"), eval_trials=2)
    (tmp_path / "config.json").write_text(json.dumps({"config": cfg.to_dict(), "versions": {}}))
    iql = tmp_path / "policies" / "iql" / "sand" / "seed0"
    save_run_checkpoint(iql, 1, {"w": torch.zeros(2)}, {"algo": "iql"})
    old = checkpoint_spec(iql, [0.5])
    save_run_checkpoint(iql, 2, {"w": torch.ones(2)}, {"algo": "iql"})  # retrained: old trials no longer count
    spec = checkpoint_spec(iql, [0.5])
    vd = {"kind": "baseline", "name": "vertical_downward"}
    s0, s1 = eval_seeds(2)

    def trial(terrain, spec, seed, ret):
        return {"task_key": trial_key((terrain, spec, seed)), "terrain": terrain, "seed": seed, "train_seed": None,
                "return": ret, "success": True, "jammed": False, "steps": 10, "duration_s": 1.0,
                "mean_contact_force_N": 5.0, "max_contact_force_N": 9.0, "unstable": False}

    rows = [trial("sand", vd, s0, -1.0), trial("sand", vd, s1, -3.0), trial("sand", spec, s0, -2.0),
            trial("sand", old, s1, -50.0), trial("sand", spec, s1 + 100, -60.0),  # stale weights; not an eval seed
            trial("wood_blocks", {"kind": "demonstrator", "name": "scripted"}, s0, -4.0)]
    (tmp_path / "evaluate").mkdir()
    (tmp_path / "evaluate" / "trials.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows) + '{"torn')
    summary = summarize_evaluation(tmp_path)
    cells = summary["cells"]
    assert cells["sand"]["vertical_downward"]["n"] == 2 and cells["sand"]["vertical_downward"]["return_mean"] == -2.0
    assert cells["sand"]["iql"]["n"] == 1 and cells["sand"]["iql"]["return_mean"] == -2.0
    assert cells["wood_blocks"]["demos_scripted"]["n"] == 1
    assert list(cells["sand"]) == ["vertical_downward", "iql"]  # in the tables' method order
    # tiny: sand (vd, fixed action, 2 demonstrators, 5 learned methods and the ablation x 1 seed)
    # + wood blocks (vd, general x2), 2 trials each
    assert summary["trials"] == 4 and summary["trials_expected"] == 2 * (10 + 3)
    result = CliRunner().invoke(app, ["reproduce", "--summarize", "--out", str(tmp_path)])
    assert result.exit_code == 0, result.output
    assert "4 of 26 trials" in " ".join(result.output.split())
    assert json.loads((tmp_path / "evaluation_summary.json").read_text())["trials"] == 4
    with pytest.raises(ValueError, match="no reproduction's config.json"):
        summarize_evaluation(tmp_path / "evaluate")


def test_evaluation_beds_settle_in_the_background_only_with_a_free_core(tmp_path, monkeypatch):
    from excavrl.pipeline import reproduce as rp
    from excavrl.pipeline.evaluate import eval_seeds

    asked, started = [], []

    class FakeProcess:
        def __init__(self, target, args, daemon):
            started.append((target, args, daemon))

        def start(self):
            pass

    monkeypatch.setattr(rp, "uncached_strips", lambda eps, split: asked.append((sorted(eps), split)) or [("wood", 3)])
    monkeypatch.setattr(rp.multiprocessing, "get_context", lambda method: SimpleNamespace(Process=FakeProcess))
    cfg = dataclasses.replace(preset("tiny"), training_terrains=["sand", "wood_blocks"],
                              held_out_terrains=["fragmented_rocks"], eval_trials=2)
    assert Pipeline(cfg, tmp_path, workers=1, log=lambda m: None)._settle_evaluation_beds_meanwhile() is None
    assert asked == [] and started == []  # one worker: no second core to use
    assert Pipeline(cfg, tmp_path, workers=2, log=lambda m: None)._settle_evaluation_beds_meanwhile() is not None
    want = sorted((t, s) for t in ("sand", "wood_blocks", "fragmented_rocks") for s in eval_seeds(2))
    assert asked == [(want, "evaluation")]  # every evaluated terrain's trials, on evaluation beds
    assert started == [(rp.settle_strips, ([("wood", 3)],), True)]
    monkeypatch.setattr(rp, "uncached_strips", lambda eps, split: [])
    assert Pipeline(cfg, tmp_path, workers=2, log=lambda m: None)._settle_evaluation_beds_meanwhile() is None


def test_the_encoders_train_beside_the_fixed_action_search_to_the_same_bytes(tmp_path):
    """On two workers the encoders train in a process of their own while the search runs on the
    other worker; on one, one after the other. The same encoders and search either way, and each
    stage's record holds its own maps only (the cost model reads them)."""
    stages = {}
    for workers in (1, 2):
        out = tmp_path / f"w{workers}"
        pipe = Pipeline(preset("tiny"), out, workers=workers, log=lambda m: None)
        pipe.data()
        pipe._encoders_beside_fixed_action()
        stages[workers] = {n: json.loads((out / "stages" / f"{n}.json").read_text()) for n in ("encoders",
                                                                                               "fixed_action")}
    for rel in ("encoders/encoders/model.safetensors", "encoders/diagnostics.json", "fixed_action/episodes.jsonl"):
        assert (tmp_path / "w1" / rel).read_bytes() == (tmp_path / "w2" / rel).read_bytes(), rel
    assert stages[1]["fixed_action"]["outputs"] == stages[2]["fixed_action"]["outputs"]
    assert [m["description"] for m in stages[2]["encoders"]["maps"]] == ["encoders"]  # in a worker process
    assert stages[2]["encoders"]["maps"][0]["task_cpu_s"][0] > 0
    assert [m["description"] for m in stages[2]["fixed_action"]["maps"]] == ["fixed-action search"]
    assert stages[2]["fixed_action"]["maps"][0]["workers"] == 1  # the worker the encoders leave
    assert stages[1]["encoders"]["maps"] == []  # in the driver

"""Reproductions as config files: the shipped presets, overrides, user terrains in every process."""
import json
import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from excavrl.cli import app
from excavrl.pipeline.config import (
    PRESETS_DIR,
    TERRAINS_ENV,
    load_config,
    parse_override,
    preset,
    preset_names,
    preset_path,
)
from excavrl.terrains import catalog, get_terrain

GRAVEL = """
preset = "gravel_study"
training_terrains = ["sand", "gravel"]
held_out_terrains = []
scripted_episodes = 4
teleop_episodes = 0
demo_k = 2
train_seeds = [0]
encoder_steps = 10
iql_steps = 10
bc_steps = 10
finetune_rounds = 1
eval_trials = 2

[terrains.gravel]
description = "Angular gravel, 30-36 mm boxes"
model = "particles"
shape = "box"
size_range_m = [0.030, 0.036]
friction = 0.6
solref_timeconst_s = 0.008
"""


@pytest.fixture
def clean_registry(monkeypatch):
    """User terrains registered by a test leave with it (the catalog and the environment)."""
    monkeypatch.delenv(TERRAINS_ENV, raising=False)
    before = dict(catalog._TERRAINS)
    yield
    catalog._TERRAINS.clear()
    catalog._TERRAINS.update(before)


def test_every_preset_is_a_shipped_file():
    assert {p.stem for p in PRESETS_DIR.glob("*.toml")} == set(preset_names()) >= {"tiny", "quick", "standard", "paper"}
    for name in preset_names():
        assert load_config(preset_path(name)) == preset(name) and preset(name).preset == name


def test_overrides_take_toml_values_and_unknown_keys_are_named(tmp_path):
    assert parse_override("eval_trials=20") == ("eval_trials", 20)
    assert parse_override('held_out_terrains=["red_mulch"]') == ("held_out_terrains", ["red_mulch"])
    assert parse_override("preset=my_study") == ("preset", "my_study")
    cfg = load_config(preset_path("quick"), ["eval_trials=20", "preset=my_study"])
    assert cfg.eval_trials == 20 and cfg.preset == "my_study" and cfg.iql_steps == preset("quick").iql_steps
    with pytest.raises(ValueError, match="unknown key.*eval_trial.*valid keys"):
        load_config(preset_path("quick"), ["eval_trial=20"])
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_override("eval_trials")
    with pytest.raises(FileNotFoundError, match="shipped preset"):
        load_config(tmp_path / "missing.toml")
    (tmp_path / "bad.toml").write_text("eval_trials = = 3")
    with pytest.raises(ValueError, match="not valid TOML"):
        load_config(tmp_path / "bad.toml")


def test_a_user_terrain_in_a_config_is_known_here_and_in_a_fresh_worker_process(tmp_path, clean_registry):
    path = tmp_path / "gravel.toml"
    path.write_text(GRAVEL)
    cfg = load_config(path)
    assert cfg.training_terrains == ("sand", "gravel")
    assert get_terrain("gravel").size_range_m == (0.030, 0.036)
    # A process started from scratch (as forkserver and Ray workers are) sees it through the environment.
    probe = "from excavrl.terrains import get_terrain; print(get_terrain('gravel').friction)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, env=dict(os.environ),
                         check=True)
    assert out.stdout.strip() == "0.6"
    assert [d["name"] for d in json.loads(os.environ[TERRAINS_ENV])] == ["gravel"]


def test_a_bad_user_terrain_names_the_field(tmp_path, clean_registry):
    path = tmp_path / "t.toml"
    path.write_text(GRAVEL.replace("friction = 0.6", "fricton = 0.6"))
    with pytest.raises(ValueError, match=r"\[terrains.gravel\]: unknown field\(s\) fricton"):
        load_config(path)
    path.write_text(GRAVEL.replace("[terrains.gravel]", "[terrains.sand]"))
    with pytest.raises(ValueError, match="built-in terrain"):
        load_config(path)


def test_the_cli_takes_a_config_and_refuses_a_bad_one_before_running(tmp_path, clean_registry):
    runner = CliRunner()
    bad = runner.invoke(app, ["reproduce", "--set", "eval_trials=0", "--out", str(tmp_path / "r"), "--plan"])
    assert bad.exit_code != 0 and "eval_trials" in bad.output and not (tmp_path / "r").exists()
    path = tmp_path / "gravel.toml"
    path.write_text(GRAVEL)
    ok = runner.invoke(app, ["terrains", "--spec", str(path)])
    assert ok.exit_code == 0 and "valid terrain(s): gravel" in " ".join(ok.output.split())
    missing = runner.invoke(app, ["reproduce", "--config", str(tmp_path / "none.toml")])
    assert missing.exit_code != 0 and "no such config file" in missing.output


def test_every_command_takes_user_terrains_before_it(tmp_path, clean_registry):
    # `excavrl --spec FILE COMMAND`: the command (bench beds, check-sim, ...) sees the file's terrains
    path = tmp_path / "gravel.toml"
    path.write_text(GRAVEL)
    ok = CliRunner().invoke(app, ["--spec", str(path), "terrains"])
    assert ok.exit_code == 0 and "gravel" in ok.output and get_terrain("gravel").friction == 0.6
    assert [d["name"] for d in json.loads(os.environ[TERRAINS_ENV])] == ["gravel"]  # worker processes too
    bad = CliRunner().invoke(app, ["--spec", str(tmp_path / "none.toml"), "terrains"])
    assert bad.exit_code != 0 and "no such terrain file" in bad.output


def test_the_ablations_preset_is_the_paper_preset_with_its_ablations_and_their_policies_only():
    """So its per-terrain IQL and general policies are the paper preset's, trained the same way."""
    import dataclasses

    from excavrl.learning.ablations import get_ablation
    from excavrl.pipeline.config import preset

    paper, ablations = preset("paper"), preset("ablations")
    differ = {f.name for f in dataclasses.fields(paper) if getattr(paper, f.name) != getattr(ablations, f.name)}
    assert differ == {"preset", "methods", "ablations"}
    assert paper.ablations == () and len(ablations.ablations) == 4
    assert set(ablations.methods) == {get_ablation(name).kind for name in ablations.ablations}

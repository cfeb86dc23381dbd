"""Bad command-line input: each is refused before any work starts, with exit status 2 and a
message that names the bad value, and nothing on disk is written or changed."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

from excavrl.cli import app

runner = CliRunner()


@pytest.fixture
def place(tmp_path, monkeypatch):
    """A working folder holding a file `afile`, a report `old.json` and an empty data folder."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("EXCAVRL_DATA_DIR", str(tmp_path / "data"))
    (tmp_path / "afile").write_text("not a folder")
    (tmp_path / "old.json").write_text('{"kept": true}')
    (tmp_path / "data").mkdir()
    (tmp_path / "run").mkdir()
    return tmp_path


def _tree(root):
    return {str(p.relative_to(root)): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


# (arguments, the text the message must contain)
BAD = [
    ("collect --terrain sand --episodes 1000000000000", "1000000000000"),
    ("collect --terrain sand --episodes -3", "-3"),
    ("collect --terrain , --episodes 1", "','"),
    ("collect --terrain nosuch --episodes 1", "nosuch"),
    ("collect --terrain sand --episodes 1 --seed -1", "-1"),
    ("collect --terrain sand --episodes 5 --seed 999999", "999999"),
    ("collect --terrain sand --episodes 1 --json afile/x.json", "afile"),
    ("collect --terrain sand --source robot", "robot"),
    ("evaluate --policy scripted --terrain sand --episodes 0", "--episodes 0"),
    ("evaluate --policy scripted --terrain sand --workers -1", "--workers -1"),
    ("evaluate --policy scripted --terrain sand --json afile/x.json", "afile"),
    ("evaluate --policy scripted --terrain sand --json run", "run"),
    ("evaluate --policy scripted --terrain all", "'all'"),
    ("evaluate --policy no/such/run --terrain sand", "no/such/run"),
    ("train --out run --encoders run --steps 0", "--steps 0"),
    ("train --out afile --encoders run --steps 10", "afile"),
    ("train --out run --encoders run --seed -5", "--seed -5"),
    ("train --out run --encoders run --algo ppo", "ppo"),
    ("train-encoders --out run --steps 0", "--steps 0"),
    ("train-encoders --out afile", "afile"),
    ("finetune --policy run --out new --terrain sand --rounds 0", "--rounds 0"),
    ("finetune --policy run --out new --terrain sand --demos -1", "--demos -1"),
    ("finetune --policy run --out afile --terrain sand", "afile"),
    ("finetune --policy run --out new --terrain sand,wood_blocks", "sand,wood_blocks"),
    ("episode --seed -1", "--seed -1"),
    ("episode --terrain gravel", "gravel"),
    ("episode --policy nobody", "nobody"),
    ("render --seed -2", "--seed -2"),
    ("render --frames 0", "--frames 0"),
    ("render --steps -1", "--steps -1"),
    ("render --out afile/x.png", "afile"),
    ("data check-extraction --episodes -1", "--episodes -1"),
    ("data compare-sources --episodes 0", "--episodes 0"),
    ("data summary --data-dir nonexistent", "nonexistent"),
    ("data summary --out afile", "afile"),
    ("reproduce --preset tiny --workers -1 --out fresh", "--workers -1"),
    ("reproduce --preset tiny --out afile", "afile"),
    ("reproduce --preset tiny --set eval_trials=0 --out fresh", "eval_trials"),
    ("reproduce --preset tiny --set no_such_field=1 --out fresh", "no_such_field"),
    ("reproduce --preset huge", "huge"),
    ("reproduce --config nosuch.toml --out fresh", "nosuch.toml"),
    ("reproduce --plan --out nosuch", "nosuch"),
    ("check-sim --episodes 0", "--episodes 0"),
    ("check-sim --random-episodes -1", "--random-episodes -1"),
    ("check-sim --terrain sand --json afile/x.json", "afile"),
    ("check-sim --terrain sand --workers -2", "--workers -2"),
    ("bench sim --workers 0", "--workers 0"),
    ("bench sim --episodes 0", "--episodes 0"),
    ("bench beds --still-seconds 0", "--still-seconds 0"),
    ("bench train --threads 0", "--threads 0"),
    ("bench train --json afile/x.json", "afile"),
    ("import --terrain sand nonexistent.csv", "nonexistent.csv"),
    ("import --terrain all afile", "'all'"),
    ("teleop --episodes 0", "--episodes 0"),
    ("terrains --spec nosuch.toml", "nosuch.toml"),
    ("--spec nosuch.toml terrains", "nosuch.toml"),
    ("collect --executor spark --terrain sand", "spark"),
    ("evaluate --policy scripted --terrain sand --address host:1", "host:1"),
]


@pytest.mark.parametrize("args,named", BAD, ids=[a for a, _ in BAD])
def test_bad_input_is_refused_before_any_work(place, args, named):
    before = _tree(place)
    result = runner.invoke(app, args.split())
    text = " ".join(result.output.split())  # rich wraps long messages, within words too
    assert result.exit_code == 2, result.output
    assert named in text or named.replace(" ", "") in "".join(result.output.split()), result.output
    assert "Traceback" not in result.output
    assert _tree(place) == before  # nothing written, nothing overwritten


def test_the_python_api_checks_the_same_way(tmp_path):
    # A study calls the command functions directly: the same checks, before any work.
    from excavrl.pipeline import commands
    from excavrl.runtime import arguments

    with pytest.raises(ValueError, match="--episodes 0"):
        commands.evaluate_policy("scripted", "sand", 0, 0, None, None)
    with pytest.raises(ValueError, match="--steps 0"):
        commands.train_policy("iql", "sand", 0, 0, str(tmp_path), str(tmp_path / "run"), str(tmp_path))
    assert not (tmp_path / "run").exists()
    assert arguments.count(arguments.MAX_EPISODES, "--episodes") == arguments.MAX_EPISODES
    with pytest.raises(ValueError, match="from 1 to 1,000,000"):
        arguments.count(arguments.MAX_EPISODES + 1, "--episodes")
    (tmp_path / "f").write_text("x")
    assert arguments.output_file(tmp_path / "new" / "deeper" / "r.json", "--json") == tmp_path / "new/deeper/r.json"
    assert not (tmp_path / "new").exists()  # checked, not made
    with pytest.raises(ValueError, match="is a folder"):
        arguments.output_file(tmp_path, "--json")
    with pytest.raises(ValueError, match="is a file"):
        arguments.output_folder(tmp_path / "f", "--out")
    with pytest.raises(ValueError, match="is a file, so no folder"):
        arguments.output_folder(tmp_path / "f" / "run", "--out")

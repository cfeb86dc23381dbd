"""check-sim's before/after comparison (physics-change evidence)."""
import json

from typer.testing import CliRunner

from excavrl.cli import app

runner = CliRunner()


def _args(out, *extra) -> list[str]:
    return ["check-sim", "--terrain", "sand", "--episodes", "2", "--random-episodes", "0", "--workers", "1",
            "--json", str(out), *extra]


def test_compare_prints_each_phenomenon_before_and_after_from_the_earlier_log(tmp_path):
    before = tmp_path / "before.json"
    assert runner.invoke(app, _args(before)).exit_code == 0
    after = tmp_path / "after.json"
    result = runner.invoke(app, _args(after, "--compare", str(before)))
    assert result.exit_code == 0, result.output
    rows = json.loads(after.read_text())["compare"]["rows"]
    names = {r["phenomenon"] for r in rows}
    assert {"plunge jam rate", "scripted success rate", "scripted return", "scripted peak force (N)"} <= names
    # Same physics, same seeds: the same episodes, so the same values and overlapping intervals.
    for r in rows:
        assert r["terrain"] == "sand" and r["before"] == r["after"]
        assert r["separated"] in (False, None)
    assert "before" in result.output and "95% intervals" in result.output


def test_compare_without_an_episode_log_fails_before_running_anything(tmp_path):
    out = tmp_path / "after.json"
    result = runner.invoke(app, _args(out, "--compare", str(tmp_path / "missing.json")))
    assert result.exit_code != 0
    assert "episodes.jsonl" in result.output and not out.exists()
    assert not (tmp_path / "after.json.episodes.jsonl").exists()

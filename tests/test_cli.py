import json

from typer.testing import CliRunner

from excavrl.cli import app

runner = CliRunner()


def test_terrains_lists_every_terrain():
    result = runner.invoke(app, ["terrains"])
    assert result.exit_code == 0
    for t in ("sand", "pea_pebbl", "fragmen"):
        assert t in result.output


def test_episode_smoke_and_unknown_terrain_exit_code():
    result = runner.invoke(app, ["episode", "--terrain", "sand", "--policy", "vertical_downward"])
    assert result.exit_code == 0, result.output
    assert json.loads(result.output)["terrain"] == "sand"
    bad = runner.invoke(app, ["episode", "--terrain", "lava"])
    assert bad.exit_code == 2 and "Valid terrains" in bad.output


def test_check_sim_writes_the_json_report(tmp_path):
    out = tmp_path / "check.json"
    result = runner.invoke(app, ["check-sim", "--terrain", "sand", "--episodes", "1",
                                 "--random-episodes", "1", "--workers", "1", "--json", str(out)])
    assert result.exit_code == 0, result.output
    row = json.loads(out.read_text())["terrains"]["sand"]
    for key in ("vertical_downward_jam_rate", "scripted_success_rate", "scripted_jam_rate",
                "scripted_mean_steps", "scripted_return_mean", "scripted_return_std",
                "mean_max_contact_force_N", "realtime_factor", "unstable_episodes"):
        assert key in row


def test_render_writes_a_filmstrip(tmp_path):
    out = tmp_path / "strip.png"
    result = runner.invoke(app, ["render", "--terrain", "sand", "--policy", "vertical_downward",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 1000


def test_check_sim_resumes_from_its_episode_log(tmp_path):
    out = tmp_path / "check.json"
    args = ["check-sim", "--terrain", "sand", "--episodes", "2", "--random-episodes", "0",
            "--workers", "1", "--json", str(out)]
    assert runner.invoke(app, args).exit_code == 0
    log = tmp_path / "check.json.episodes.jsonl"
    lines = log.read_text().splitlines()
    assert len(lines) == 2 + 2 + 2  # vertical, scripted, fixed-sequence episodes
    # Simulate a kill: drop two finished episodes and tear the last line.
    log.write_text("\n".join(lines[:-2]) + "\n" + lines[-2][:20])
    first = json.loads(out.read_text())["terrains"]["sand"]
    assert runner.invoke(app, args).exit_code == 0
    rows = [json.loads(line) for line in log.read_text().splitlines() if line.endswith("}")]
    assert len({r["task_key"] for r in rows}) == 6
    second = json.loads(out.read_text())["terrains"]["sand"]
    first.pop("realtime_factor"), second.pop("realtime_factor")  # wall time differs
    assert second == first  # the re-run episodes reproduce the lost ones exactly

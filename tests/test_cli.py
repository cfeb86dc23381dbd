import json

import pytest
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


def _check_sim_on_sand(out, episodes: int, random_episodes: int = 0) -> list[str]:
    return ["check-sim", "--terrain", "sand", "--episodes", str(episodes), "--random-episodes",
            str(random_episodes), "--workers", "1", "--json", str(out)]


def test_check_sim_writes_the_json_report(tmp_path):
    out = tmp_path / "check.json"
    result = runner.invoke(app, _check_sim_on_sand(out, episodes=1, random_episodes=1))
    assert result.exit_code == 0, result.output
    row = json.loads(out.read_text())["terrains"]["sand"]
    for key in ("vertical_downward_jam_rate", "scripted_success_rate", "scripted_jam_rate",
                "scripted_mean_steps", "scripted_return_mean", "scripted_return_std",
                "mean_max_contact_force_N", "realtime_factor", "unstable_episodes"):
        assert key in row
    assert row["scripted_mean_steps_ci95"] is None  # one episode: no interval
    targets = json.loads(out.read_text())["targets"]
    assert [t["met"] for t in targets][-1] is None  # 1 random episode: stability not judged
    assert "acceptance targets" in result.output


def _terrain_row(**over):
    row = {"vertical_downward_jam_rate": 0.9, "scripted_success_rate": 0.85, "scripted_jam_rate": 0.0,
           "scripted_mean_steps": 80.0, "scripted_return_std_over_abs_mean": 0.3, "scripted_return_mean": -50.0,
           "median_particle_size_m": 0.04, "target_floor_distance_m_q05_50_95": [0.045, 0.05, 0.055],
           "mean_max_contact_force_N": 60.0, "fixed_sequence_final_depth_std_m": 0.002,
           "random_episodes": 200, "unstable_episodes": 0, "mujoco_warnings": 0,
           "scripted_mean_steps_ci95": [70.0, 90.0], "mean_max_contact_force_N_ci95": [55.0, 65.0]}
    return {**row, **over}


def test_check_sim_targets_name_what_is_missed():
    from excavrl.checks.check_sim import targets

    rows = {t: _terrain_row() for t in ("sand", "pea_pebbles", "marble_chips", "red_mulch",
                                        "wood_blocks", "fragmented_rocks")}
    rows["fragmented_rocks"]["mean_max_contact_force_N"] = 90.0
    rows["fragmented_rocks"]["scripted_return_mean"] = -70.0
    assert all(t["met"] for t in targets({"terrains": rows}))
    rows["marble_chips"]["vertical_downward_jam_rate"] = 0.2
    rows["wood_blocks"]["vertical_downward_jam_rate"] = 0.4
    rows["red_mulch"]["scripted_mean_steps"] = 130.0
    rows["red_mulch"]["scripted_mean_steps_ci95"] = [118.0, 142.0]
    rows["sand"]["mean_max_contact_force_N"] = 95.0
    rows["pea_pebbles"]["unstable_episodes"] = 1
    rows["wood_blocks"]["target_floor_distance_m_q05_50_95"] = [0.03, 0.05, 0.055]  # under one particle
    rows["sand"]["scripted_return_mean"] = -80.0
    got = {t["target"]: t for t in targets({"terrains": rows})}
    clearance = got["wood_blocks: >= 1 median particle (40 mm) of bed under the target plane in 95% of plunges"]
    assert clearance["met"] is False and clearance["measured"].startswith("5th percentile 30 mm")
    assert "sand: >= 1 median particle" not in " ".join(got)  # a continuum has no bottom to reach
    hardest_return = got["fragmented rocks are the hardest terrain for the scripted demonstrator (lowest mean return)"]
    assert hardest_return["met"] is False
    assert hardest_return["measured"].startswith("sand -80.0, fragmented_rocks -70.0")
    got = {t["target"].split(":")[0]: t for t in targets({"terrains": rows})
           if "bed under the target" not in t["target"]}
    plunge = next(t for name, t in got.items() if name.startswith("vertical plunge"))
    assert plunge["met"] is False and plunge["measured"].startswith("3 of 5")
    assert got["red_mulch"]["met"] is False and "mean steps 130, 95% CI [118, 142]" in got["red_mulch"]["measured"]
    assert got["wood_blocks"]["met"] is True  # the plunge is not the scripted target
    assert "fragmented_rocks" not in got  # held out: no scripted target
    hardest = got["fragmented rocks have the highest mean max contact force"]
    assert hardest["met"] is False
    assert hardest["measured"].startswith("highest sand 95.0 N, 95% CI [55.0, 65.0], next fragmented_rocks 90.0 N")
    assert hardest["measured"].endswith("the intervals overlap")
    assert got["0 unstable episodes over >= 1000 random-action episodes"]["met"] is False


def test_render_writes_a_filmstrip(tmp_path):
    out = tmp_path / "strip.png"
    result = runner.invoke(app, ["render", "--terrain", "sand", "--policy", "vertical_downward",
                                 "--out", str(out)])
    assert result.exit_code == 0, result.output
    assert out.stat().st_size > 1000


def test_check_sim_resumes_from_its_episode_log(tmp_path):
    out = tmp_path / "check.json"
    args = _check_sim_on_sand(out, episodes=2)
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


def test_check_sim_rebuilt_from_a_complete_log_settles_no_beds(tmp_path, monkeypatch):
    from excavrl.checks import check_sim

    asked = []
    monkeypatch.setattr(check_sim, "prepare_beds", lambda beds, workers: asked.append(sorted({t for t, _ in beds})))
    out = str(tmp_path / "check.json")
    check_sim.check_sim(["sand"], episodes=1, random_episodes=0, workers=1, json_path=out)
    check_sim.check_sim(["sand"], episodes=1, random_episodes=0, workers=1, json_path=out)
    assert asked == [["sand"], []]


def test_check_sim_reruns_episodes_logged_with_other_physics(tmp_path):
    out = tmp_path / "check.json"
    args = _check_sim_on_sand(out, episodes=1)
    assert runner.invoke(app, args).exit_code == 0
    log = tmp_path / "check.json.episodes.jsonl"
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    stale = dict(rows[0], sim_key="another-physics", episode_return=123.0)
    log.write_text("\n".join(json.dumps(r) for r in [stale] + rows[1:]) + "\n")
    assert runner.invoke(app, args).exit_code == 0
    rerun = [json.loads(line) for line in log.read_text().splitlines()][-1]
    assert rerun["task_key"] == stale["task_key"] and rerun["sim_key"] == rows[0]["sim_key"]
    assert rerun["episode_return"] == rows[0]["episode_return"]


def test_check_sim_reruns_the_scripted_episodes_of_another_demonstrator_version(tmp_path, monkeypatch):
    from excavrl.policies.baselines import Scripted

    out = tmp_path / "check.json"
    args = _check_sim_on_sand(out, episodes=1)
    assert runner.invoke(app, args).exit_code == 0
    log = tmp_path / "check.json.episodes.jsonl"
    first = len(log.read_text().splitlines())
    monkeypatch.setattr(Scripted, "version", Scripted.version + 1)
    assert runner.invoke(app, args).exit_code == 0
    rerun = [json.loads(line) for line in log.read_text().splitlines()][first:]
    assert [r["policy"] for r in rerun] == ["scripted"]  # the plunge and fixed actions stay
    assert rerun[0]["sim_key"].endswith(f"/v{Scripted.version}")


def test_random_episodes_leave_the_terrains_force_statistics_alone():
    from excavrl.checks.check_sim import terrain_row

    def ep(policy, force, fixed=False, unstable=False):
        return {"policy": policy, "max_contact_force_N": force, "fixed": fixed, "unstable": unstable,
                "episode_return": -50.0, "success": True, "jammed": False, "steps": 80, "final_depth_m": 0.05,
                "bed": 0, "sim_time_s": 8.0, "wall_time_s": 4.0, "mujoco_warnings": 0, "n_dynamic_particles": 30}

    penetrating = [ep("vertical_downward", 90.0), ep("scripted", 60.0), ep("actions", 70.0, fixed=True)]
    row = terrain_row(penetrating)
    with_random = terrain_row(penetrating + [ep("random", 5.0), ep("random", 3.0, unstable=True)])
    assert row["mean_max_contact_force_N"] == with_random["mean_max_contact_force_N"] == 75.0
    assert (with_random["random_episodes"], with_random["random_unstable_episodes"]) == (2, 1)
    assert with_random["unstable_episodes"] == 1


def test_check_sim_intervals_bracket_their_means():
    from excavrl.checks.check_sim import terrain_row

    def ep(policy, steps, jammed, force):
        return {"policy": policy, "steps": steps, "jammed": jammed, "success": not jammed, "episode_return": -steps,
                "max_contact_force_N": force, "fixed": False, "final_depth_m": 0.05, "sim_time_s": 1.0,
                "wall_time_s": 1.0, "unstable": False, "mujoco_warnings": 0, "n_dynamic_particles": 10, "bed": 0}

    rows = [ep("scripted", s, False, 50.0 + s / 10) for s in (60, 80, 100, 150, 150)]
    rows += [ep("vertical_downward", 35, j, 76.0) for j in (True, True, False)]
    rows += [{**ep("actions", 60, False, 50.0), "fixed": True, "final_depth_m": d} for d in (0.03, 0.04)]
    row = terrain_row(rows)
    low, high = row["scripted_mean_steps_ci95"]
    assert low < row["scripted_mean_steps"] == 108.0 < high <= 150.0
    low, high = row["vertical_downward_jam_rate_ci95"]
    assert 0.0 <= low < 2 / 3 < high <= 1.0
    every = terrain_row(rows[:5] + [ep("vertical_downward", 35, True, 76.0)] * 20 + rows[-2:])
    assert every["vertical_downward_jam_rate"] == 1.0
    assert 0.8 < every["vertical_downward_jam_rate_ci95"][0] < 0.85  # Wilson: 20 of 20 is not certainty
    low, high = row["mean_max_contact_force_N_ci95"]
    assert low < row["mean_max_contact_force_N"] < high


def test_bench_sim_reports_wall_and_cpu_realtime_factors(tmp_path):
    out = tmp_path / "bench.json"
    result = runner.invoke(app, ["bench", "sim", "--terrain", "sand", "--episodes", "1", "--json", str(out)])
    assert result.exit_code == 0, result.output
    row = json.loads(out.read_text())["terrains"]["sand"]
    assert row["sim_seconds"] > 1.0 and row["peak_rss_MB"] > 0
    # One simulation thread: its CPU time cannot exceed its wall time (up to timer granularity).
    assert row["realtime_factor_cpu"] >= 0.95 * row["realtime_factor"] > 0


def test_bench_sim_compares_against_an_earlier_report_and_measures_a_scene_override(tmp_path):
    ref, out = tmp_path / "ref.json", tmp_path / "new.json"
    ref.write_text(json.dumps({"terrains": {"sand": {"realtime_factor_cpu": 0.5}}}))
    result = runner.invoke(app, ["bench", "sim", "--terrain", "sand", "--episodes", "1", "--json", str(out),
                                 "--compare", str(ref), "--scene", "timestep_s=0.001"])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    row = report["compare"]["terrains"]["sand"]
    assert row["reference_realtime_factor_cpu"] == 0.5
    assert row["speedup"] == pytest.approx(report["terrains"]["sand"]["realtime_factor_cpu"] / 0.5)
    assert report["scene_overrides"] == {"timestep_s": 0.001} and report["hardware"]["usable_cores"] >= 1
    assert "does not name its hardware" in " ".join(result.output.split())
    for args, message in ((["--compare", str(tmp_path / "none.json")], "no such file"),
                          (["--scene", "timestep=0.001"], "Unknown scene field"),
                          (["--scene", "timestep_s"], "FIELD=VALUE")):
        bad = runner.invoke(app, ["bench", "sim", "--terrain", "sand", "--episodes", "1", *args])
        assert bad.exit_code != 0 and message in " ".join(bad.output.split()), bad.output


def test_bench_beds_settles_a_strip_and_measures_whether_it_stays_still(tmp_path, tmp_cache):
    out = tmp_path / "beds.json"
    args = ["bench", "beds", "--terrain", "sand,wood_blocks", "--scene", "strip_beds=1", "--scene",
            "tray_length_m=0.2", "--still-seconds", "0.1", "--json", str(out)]
    result = runner.invoke(app, args)
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert list(report["terrains"]) == ["wood_blocks"]  # a continuum has no beds to settle
    row = report["terrains"]["wood_blocks"]
    assert row["settle_cpu_s_per_bed"] > 0 and row["particles_per_bed"] > 5 and row["mujoco_warnings"] == 0
    assert row["linear_speed_m_s_q50_99_max"][0] <= row["linear_speed_m_s_q50_99_max"][2]
    bad = runner.invoke(app, ["bench", "beds", "--terrain", "sand"])
    assert bad.exit_code != 0 and "continuum" in " ".join(bad.output.split())


def test_reproduce_on_a_full_disk_says_what_to_do(tmp_path, monkeypatch):
    import errno

    from excavrl.pipeline.reproduce import Pipeline

    def full(self):
        raise OSError(errno.ENOSPC, "No space left on device", str(tmp_path / "evaluate" / "trials.jsonl"))

    monkeypatch.setattr(Pipeline, "run", full)
    result = runner.invoke(app, ["reproduce", "--preset", "tiny", "--out", str(tmp_path)])
    assert result.exit_code == 2
    text = " ".join(result.output.split())
    assert "No space left on device" in text and "is full: free some space" in text and "kept" in text



# --- every command: its help, the CLI's conventions, and a real minimal call ---------------------------

def _command_paths(group=None, prefix=()) -> list[tuple[str, ...]]:
    import typer

    group = group or typer.main.get_command(app)
    paths = []
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            paths += _command_paths(cmd, (*prefix, name))
        else:
            paths.append((*prefix, name))
    return sorted(paths)


# Every command, and where its real (minimal) call is tested besides `--help` below; a new
# command fails `test_every_command_is_listed` until it is added here with its smoke test.
SMOKE_TESTED = {
    ("terrains",): "test_terrains_lists_every_terrain",
    ("check-sim",): "test_check_sim_writes_the_json_report",
    ("bench", "sim"): "test_bench_sim_reports_wall_and_cpu_realtime_factors",
    ("bench", "beds"): "test_bench_beds_settles_a_strip_and_measures_whether_it_stays_still",
    ("bench", "train"): "help only (a fixed-size benchmark of about a minute)",
    ("render",): "test_render_writes_a_filmstrip",
    ("episode",): "test_episode_smoke_and_unknown_terrain_exit_code",
    ("collect",): "test_the_data_and_learning_commands_on_sand",
    ("teleop",): "test_single_terrain_commands_refuse_a_list (it needs a person at the viewer)",
    ("import",): "test_missing_inputs_are_errors_naming_the_path (tests/test_data_import.py: real logs)",
    ("data", "summary"): "test_the_data_and_learning_commands_on_sand",
    ("data", "check-extraction"): "test_data_check_extraction_on_one_sand_episode",
    ("data", "compare-sources"): "tests/test_demonstrators.py",
    ("reproduce",): "tests/test_reproduce.py, tests/test_plan.py; test_reproduce_out_defaults_to_the_presets_folder",
    ("train-encoders",): "test_the_data_and_learning_commands_on_sand",
    ("train",): "test_the_data_and_learning_commands_on_sand",
    ("finetune",): "test_missing_inputs_are_errors_naming_the_path (tests/test_reproduce.py: the tiny pipeline)",
    ("evaluate",): "test_the_data_and_learning_commands_on_sand",
}


def test_every_command_is_listed():
    assert _command_paths() == sorted(SMOKE_TESTED)


@pytest.mark.parametrize("path", sorted(SMOKE_TESTED), ids=" ".join)
def test_every_command_has_help(path):
    result = runner.invoke(app, [*path, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output


def test_shell_completion_is_on():
    result = runner.invoke(app, ["--help"])
    assert "--install-completion" in result.output


@pytest.mark.parametrize("args", [
    ["episode", "--policy", "greedy"],
    ["render", "--policy", "greedy"],
    ["collect", "--source", "robot"],
    ["collect", "--preset", "huge"],
    ["train", "--out", "o", "--encoders", "e", "--algo", "dqn"],
    ["reproduce", "--preset", "huge"],
    ["check-sim", "--executor", "spark"],
])
def test_choices_are_validated_and_listed(args):
    result = runner.invoke(app, args)
    assert result.exit_code == 2
    assert "Invalid value" in result.output and args[-1] in result.output


def test_terrain_all_is_every_terrain_and_training_the_training_terrains():
    from excavrl.terrains import TRAINING_TERRAINS, terrain_names
    from excavrl.terrains.select import select_terrains as _terrain_list

    assert _terrain_list("all") == list(terrain_names())
    assert _terrain_list("training") == list(TRAINING_TERRAINS)
    assert _terrain_list("sand, wood_blocks") == ["sand", "wood_blocks"]
    with pytest.raises(ValueError, match="Valid terrains"):
        _terrain_list("sand,lava")


@pytest.mark.parametrize("command", [["episode"], ["render"], ["teleop"], ["evaluate", "--policy", "scripted"],
                                     ["finetune", "--policy", ".", "--out", "o"]])
def test_single_terrain_commands_refuse_a_list(command):
    result = runner.invoke(app, [*command, "--terrain", "sand,wood_blocks"])
    assert result.exit_code == 2 and "one terrain" in result.output, result.output


def test_missing_inputs_are_errors_naming_the_path(tmp_path):
    missing = tmp_path / "no-such"
    cases = [
        ["data", "summary", "--data-dir", str(missing)],
        ["train-encoders", "--out", str(tmp_path / "run"), "--data-dir", str(missing)],
        ["train", "--out", str(tmp_path / "run"), "--encoders", str(tmp_path), "--data-dir", str(missing)],
        ["finetune", "--policy", str(missing), "--out", str(tmp_path / "ft"), "--terrain", "sand"],
        ["evaluate", "--policy", str(missing), "--terrain", "sand"],
        ["import", str(missing), "--terrain", "sand", "--data-dir", str(tmp_path / "data")],
        ["reproduce", "--plan", "--out", str(missing)],
        ["reproduce", "--summarize", "--out", str(missing)],
    ]
    for args in cases:
        result = runner.invoke(app, args)
        text = "".join(result.output.split())  # rich wraps long paths
        assert result.exit_code == 2, (args, result.output)
        assert "no-such" in text, (args, result.output)
    assert not missing.exists()  # `data summary` used to write into it
    assert not (tmp_path / "data").exists()


def test_reproduce_out_defaults_to_the_presets_folder(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    for preset in ("tiny", "standard"):
        result = runner.invoke(app, ["reproduce", "--preset", preset, "--plan"])
        assert result.exit_code == 2 and f"runs/{preset}" in result.output, result.output


def test_data_check_extraction_on_one_sand_episode(tmp_path):
    out = tmp_path / "extraction.json"
    result = runner.invoke(app, ["data", "check-extraction", "--terrain", "sand", "--episodes", "1", "--workers", "1",
                                 "--json", str(out)])
    assert result.exit_code == 0, result.output
    assert json.loads(out.read_text())["episodes"] == 1


def test_the_data_and_learning_commands_on_sand(tmp_path):
    """collect -> data summary -> train-encoders -> train -> evaluate, each on a tiny budget."""
    data = str(tmp_path / "data")
    steps = [
        ["collect", "--terrain", "sand", "--source", "both", "--episodes", "2", "--workers", "1", "--data-dir", data],
        ["data", "summary", "--data-dir", data],
        ["train-encoders", "--terrain", "sand", "--steps", "2", "--out", str(tmp_path / "enc"), "--data-dir", data],
        ["train", "--algo", "bc", "--terrain", "sand", "--steps", "2", "--encoders", str(tmp_path / "enc"),
         "--out", str(tmp_path / "bc"), "--data-dir", data],
        ["evaluate", "--policy", str(tmp_path / "bc"), "--terrain", "sand", "--episodes", "1", "--workers", "1",
         "--data-dir", data, "--json", str(tmp_path / "eval.json")],
    ]
    for args in steps:
        result = runner.invoke(app, args)
        assert result.exit_code == 0, (args, result.output)
    assert (tmp_path / "data" / "summary").is_dir()
    assert (tmp_path / "enc" / "encoders").is_dir() and (tmp_path / "bc" / "checkpoints").is_dir()
    assert len(json.loads((tmp_path / "eval.json").read_text())["trials"]) == 1

"""The demonstrators: compare-sources pairs both per seed; the scripted demonstrator's stall rule."""

import json

import numpy as np
import pytest
from typer.testing import CliRunner

from excavrl.checks.demonstrators import paired_verdict
from excavrl.cli import app
from excavrl.data.collect import make_source_policy
from excavrl.data.recording import record_episode
from excavrl.runtime.parallel import env_for
from excavrl.runtime.seeds import TELEOP_SEED_BASE


def test_both_demonstrators_run_on_the_teleop_datasets_seeds_and_are_paired_per_seed(tmp_path):
    out = tmp_path / "cmp.json"
    result = CliRunner().invoke(app, ["data", "compare-sources", "--terrain", "sand", "--episodes", "2",
                                      "--workers", "1", "--json", str(out)])
    assert result.exit_code == 0, result.output
    report = json.loads(out.read_text())
    assert "versions" in report and "verdict" in result.output
    assert report["seeds"] == [TELEOP_SEED_BASE, TELEOP_SEED_BASE + 1]
    row = report["terrains"]["sand"]
    eps = {(e["source"], e["seed"]): e for e in row["episodes"]}
    assert set(eps) == {(s, seed) for s in ("scripted", "teleop") for seed in report["seeds"]}
    diffs = [eps["teleop", s]["return"] - eps["scripted", s]["return"] for s in report["seeds"]]
    assert row["return_difference_mean"] == pytest.approx(sum(diffs) / 2)
    assert row["teleop_better_on_seeds"] == sum(d > 0 for d in diffs)
    low, high = row["return_difference_ci95"]
    assert min(diffs) - 1e-9 <= low <= high <= max(diffs) + 1e-9
    # The teleop side is exactly the teleop dataset's episode of that seed.
    seed = report["seeds"][0]
    ep = record_episode(env_for("sand"), make_source_policy("teleop"), seed=seed, source="teleop")
    assert ep.episode_return == pytest.approx(eps["teleop", seed]["return"])


def test_the_verdict_needs_an_interval_that_excludes_zero():
    assert paired_verdict(1.0, 9.0) == "teleop better"
    assert paired_verdict(-9.0, -1.0) == "scripted better"
    assert paired_verdict(-1.0, 9.0) == "no difference"


def test_compare_sources_refuses_a_single_seed_and_an_unknown_terrain(tmp_path):
    runner = CliRunner()
    out = tmp_path / "cmp.json"
    one = runner.invoke(app, ["data", "compare-sources", "--terrain", "sand", "--episodes", "1",
                              "--json", str(out)])
    assert one.exit_code != 0 and "at least 2 seeds" in one.output and not out.exists()
    bad = runner.invoke(app, ["data", "compare-sources", "--terrain", "gravel", "--episodes", "2"])
    assert bad.exit_code != 0 and "gravel" in bad.output



def test_compare_sources_resumes_from_its_episode_log_and_extends_it(tmp_path):
    out = tmp_path / "cmp.json"
    log = tmp_path / "cmp.json.episodes.jsonl"

    def run(episodes: int) -> dict:
        result = CliRunner().invoke(app, ["data", "compare-sources", "--terrain", "sand", "--episodes",
                                          str(episodes), "--workers", "1", "--json", str(out)])
        assert result.exit_code == 0, result.output
        return json.loads(out.read_text())["terrains"]["sand"]

    first = run(2)
    lines = log.read_text().splitlines()
    assert len(lines) == 4
    log.write_text("\n".join(lines[:2]) + "\n" + lines[2][:15])  # killed: one lost, one torn
    assert run(2) == first  # the lost episodes run again and reproduce the report
    row = json.loads(lines[0])
    stale = dict(row, task_key=row["task_key"].replace("1000000", "1000002"), seed=row["seed"] + 2,
                 sim_key="another-operator", **{"return": 99.0})
    log.write_text(log.read_text() + json.dumps(stale) + "\n")
    third = run(3)  # a third seed: its stale scripted row (another operator's) is run again, not read
    keys = [json.loads(line)["task_key"] for line in log.read_text().splitlines() if line.endswith("}")]
    assert len(set(keys)) == 6 and len(keys) == 4 + 1 + 2
    assert third["episodes"][:4] == first["episodes"]
    assert all(e["return"] != 99.0 for e in third["episodes"])


def _drive(rules, depths, read):
    """What `read(policy, obs)` gives at each step of observations at these depths (F_z 10 N)."""
    from excavrl.policies.baselines import Scripted

    policy = Scripted(rules)
    policy.reset(np.random.default_rng(7))
    obs = np.zeros(9)
    out = []
    for d in depths:
        obs[1], obs[7] = -d, 10.0
        out.append(read(policy, obs.copy()))
    return out


def _actions(rules, depths):
    """The scripted demonstrator's parameters for observations at these depths."""
    from excavrl.primitives import action_to_params

    return np.array(_drive(rules, depths, lambda policy, obs: action_to_params(policy.act(obs))))


def _stall_states(rules, depths):
    """Whether the scripted demonstrator counts itself stalled after each of these depths."""
    return _drive(rules, depths, lambda policy, obs: policy.track_stall(obs))


def test_the_stall_rule_leaves_a_progressing_episode_alone_and_works_a_stalled_bucket_loose():
    from excavrl.policies.baselines import ScriptedRules

    v3 = {"stall_latched": False, "stall_down_probability": None}  # the stall rule as v3 had it
    off, on = ScriptedRules(stall_window_steps=0, **v3), ScriptedRules(stall_window_steps=10, **v3)
    deeper = np.arange(40) * 0.004  # 4 mm per step: never stalled
    assert np.array_equal(_actions(off, deeper), _actions(on, deeper))
    stuck = np.r_[np.arange(5) * 0.004, np.full(35, 0.016)]  # deepest at step 5, then no progress
    a_off, a_on = _actions(off, stuck), _actions(on, stuck)
    assert np.array_equal(a_off[:14], a_on[:14])  # the first 10 steps without progress: still v2
    stalled = a_on[14:]
    assert (stalled[:, 7] >= 60.0).all() and (stalled[:, 5] >= 0.15).all() and (stalled[:, 2] >= 0.0225).all()
    assert (stalled[:, 3] != 0.0).all()  # rotates in every step
    assert (a_off[14:, 3] == 0.0).any() and (a_off[14:, 7] < 60.0).any()

    states = _stall_states(on, np.r_[np.full(12, 0.016), 0.018, 0.02, 0.02])  # 2 mm is not progress, 4 mm is
    assert states == [False] * 10 + [True] * 3 + [False] * 2  # progress at step 1, stalled from step 11


def test_stall_rule_ranges_outside_table_1_are_refused():
    from excavrl.policies.baselines import ScriptedRules

    with pytest.raises(ValueError, match="stall_F_lim_z_N"):
        ScriptedRules(stall_F_lim_z_N=(60.0, 90.0))
    with pytest.raises(ValueError, match="stall_window_steps"):
        ScriptedRules(stall_window_steps=-1)


def test_a_latched_stall_holds_after_progress_and_a_stalled_bucket_may_be_kept_from_stepping_up():
    from excavrl.policies.baselines import ScriptedRules

    depths = np.r_[np.full(12, 0.016), 0.02, 0.024, 0.028]  # stalled from step 11, then progress
    assert _stall_states(ScriptedRules(stall_latched=False), depths) == [False] * 10 + [True] * 2 + [False] * 3
    assert _stall_states(ScriptedRules(), depths) == [False] * 10 + [True] * 5  # v4 latches
    stuck = np.r_[np.arange(5) * 0.004, np.full(60, 0.016)]
    free, down = _actions(ScriptedRules(stall_down_probability=None), stuck), _actions(ScriptedRules(), stuck)
    assert (free[15:, 6] > 0).any() and (down[15:, 6] < 0).all()  # F_z 10 N: under the back-off force
    assert np.array_equal(free[:14], down[:14])  # before the stall the rule changes no draw
    with pytest.raises(ValueError, match="stall_down_probability"):
        ScriptedRules(stall_down_probability=1.5)

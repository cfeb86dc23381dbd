"""The fixed-action baseline: its grid, its policy, and a search that picks the best and resumes."""
import json

import numpy as np
import pytest

from excavrl.pipeline.fixed_action import candidate_grid, search, search_seeds
from excavrl.policies.baselines import FixedAction
from excavrl.primitives import action_to_params
from excavrl.runtime.seeds import EVAL_SEED_BASE


def test_the_grid_searches_descent_speed_force_limit_and_motion():
    grid = candidate_grid(3)
    assert len(grid) == 27 and len({c["name"] for c in grid}) == 27
    params = np.array([c["params"] for c in grid])
    assert sorted(set(params[:, 6])) == pytest.approx([-0.03, -0.02, -0.01])  # v_z, always downward
    assert sorted(set(params[:, 7])) == pytest.approx([40.0, 55.0, 70.0])  # F_lim_z
    for c in grid:  # the normalised action maps back to the parameters, inside Table 1
        assert np.all(np.abs(c["action"]) <= 1.0)
        np.testing.assert_allclose(action_to_params(np.array(c["action"])), c["params"], atol=1e-12)
    assert len(candidate_grid(1)) == 3
    with pytest.raises(ValueError, match="levels"):
        candidate_grid(0)


def test_a_fixed_action_policy_holds_its_action_and_refuses_a_bad_one():
    a = np.linspace(-1, 1, 8)
    p = FixedAction(a)
    p.reset(np.random.default_rng(0))
    assert np.array_equal(p.act(np.zeros(9)), a.astype(np.float32)) and np.array_equal(p.act(np.ones(9)), p.act(None))
    with pytest.raises(ValueError, match="8 normalised"):
        FixedAction(np.full(8, 1.5))


def test_the_search_runs_on_training_seeds_picks_the_best_and_resumes(tmp_path):
    log = tmp_path / "episodes.jsonl"
    out = search(["sand"], levels=1, episodes=1, workers=1, log=log)["sand"]
    assert out["budget_episodes"] == 3 and all(s < EVAL_SEED_BASE for s in out["seeds"])
    assert out["seeds"] == search_seeds(1)
    scores = [c["return_mean"] for c in out["candidates"]]
    assert out["best"]["return_mean"] == max(scores)
    rows = [json.loads(line) for line in log.read_text().splitlines()]
    assert len(rows) == 3
    again = search(["sand"], levels=1, episodes=1, workers=1, log=log)["sand"]  # from the log: nothing reruns
    assert len(log.read_text().splitlines()) == 3 and again["best"] == out["best"]

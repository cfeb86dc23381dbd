"""Checkpoints: safetensors + JSON round trip, resume after a kill, layout errors, divergence."""

import json

import numpy as np
import pytest
import torch

from excavrl.learning import checkpoint as ckpt
from excavrl.learning.iql import IQLAgent, IQLConfig
from excavrl.learning.synthetic import synthetic_episodes
from excavrl.learning.train import TrainingDiverged, load_agent, train_iql

torch.set_num_threads(1)
CFG = IQLConfig(hidden=(16, 16), batch_size=32, steps=12, log_every=2, checkpoint_every=4)


@pytest.fixture(scope="module")
def episodes():
    return synthetic_episodes(4, ("soft",), length=15, seed=2)


def _params(agent) -> dict[str, torch.Tensor]:
    return ckpt.module_tensors(agent.modules())


def _assert_same(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), k


def test_round_trip_restores_weights_optimisers_and_counters(tmp_path, episodes):
    agent = train_iql(episodes, tmp_path, CFG)
    loaded, encoders, meta = load_agent(tmp_path)
    assert encoders is None and meta["algo"] == "iql" and loaded.step == agent.step == 12
    _assert_same(_params(agent), _params(loaded))
    t1, _ = ckpt.optimizer_state(agent.optimizers())
    t2, _ = ckpt.optimizer_state(loaded.optimizers())
    _assert_same(t1, t2)
    assert loaded.actor_lr == agent.actor_lr and loaded.actor_schedule == agent.actor_schedule
    assert loaded.obs_norm == agent.obs_norm and loaded.reward_scale == agent.reward_scale
    files = sorted(p.name for p in (tmp_path / "checkpoints").rglob("*") if p.is_file())
    assert set(files) == {"meta.json", "model.safetensors"}  # no pickle files, no temporaries
    assert not list(tmp_path.rglob("*.tmp"))
    meta = json.loads((ckpt.latest_checkpoint(tmp_path) / "meta.json").read_text())
    for field in ("obs_dim", "obs_names", "act_dim", "act_names", "obs_norm", "act_norm", "agent", "optimizers",
                  "versions", "dataset_fingerprint", "config"):
        assert field in meta, field
    assert [s for s, _ in ckpt.checkpoints(tmp_path)] == [8, 12]  # the newest two


def test_next_update_after_reload_is_identical(tmp_path, episodes):
    from excavrl.learning.transitions import ReplayBuffer, augment_observations, to_transitions

    agent = train_iql(episodes, tmp_path, CFG)
    loaded, _, meta = load_agent(tmp_path)
    data = to_transitions(episodes, augment_observations(episodes, None))
    batch = ReplayBuffer(data, agent.obs_norm, agent.reward_scale, seed=5).sample(32)
    a, b = agent.update(batch, stats=True), loaded.update(batch, stats=True)
    for k in a:
        assert torch.equal(a[k], b[k]), k
    _assert_same(_params(agent), _params(loaded))


def test_killed_training_resumes_to_the_same_result(tmp_path, episodes, monkeypatch):
    full = train_iql(episodes, tmp_path / "full", CFG)
    calls = {"n": 0}
    original = IQLAgent.update

    def dies_at_update_10(self, batch, stats=False):
        calls["n"] += 1
        if calls["n"] == 10:
            raise KeyboardInterrupt  # the process is killed between checkpoints 8 and 12
        return original(self, batch, stats)

    monkeypatch.setattr(IQLAgent, "update", dies_at_update_10)
    with pytest.raises(KeyboardInterrupt):
        train_iql(episodes, tmp_path / "killed", CFG)
    monkeypatch.setattr(IQLAgent, "update", original)
    assert ckpt.latest_checkpoint(tmp_path / "killed").name == "step_00000008"
    resumed = train_iql(episodes, tmp_path / "killed", CFG)
    assert resumed.step == 12
    _assert_same(_params(full), _params(resumed))
    t1, _ = ckpt.optimizer_state(full.optimizers())
    t2, _ = ckpt.optimizer_state(resumed.optimizers())
    _assert_same(t1, t2)
    steps = [int(r.split(",")[0]) for r in (tmp_path / "killed" / "curves.csv").read_text().splitlines()[1:]]
    assert steps == [2, 4, 6, 8, 10, 12]  # rows past the checkpoint were dropped and redone


def test_resume_with_another_config_is_refused(tmp_path, episodes):
    train_iql(episodes, tmp_path, CFG)
    with pytest.raises(ValueError, match="different configuration"):
        train_iql(episodes, tmp_path, IQLConfig(hidden=(16, 16), batch_size=32, steps=12, expectile=0.9))


def test_layout_mismatch_names_field_seen_and_expected(tmp_path, episodes):
    train_iql(episodes, tmp_path, CFG)
    with pytest.raises(ckpt.CheckpointError) as err:
        load_agent(tmp_path, expect={"obs_dim": 22})
    msg = str(err.value)
    assert "field 'obs_dim' is 9, expected 22" in msg and str(tmp_path) in msg
    meta_path = ckpt.latest_checkpoint(tmp_path) / "meta.json"
    meta = json.loads(meta_path.read_text())
    meta["act_names"] = ["v_x"] * 8
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(ckpt.CheckpointError, match="field 'act_names' is"):
        load_agent(tmp_path)


def test_nan_loss_stops_training_and_keeps_last_good_checkpoint(tmp_path, episodes, monkeypatch):
    original = IQLAgent.update

    def nan_at_update_7(self, batch, stats=False):
        info = original(self, batch, stats)
        if self.step == 7:
            with torch.no_grad():
                for p in self.critic.parameters():
                    p.fill_(float("nan"))
            info["critic_loss"] = torch.tensor(float("nan"))
        return info

    monkeypatch.setattr(IQLAgent, "update", nan_at_update_7)
    with pytest.raises(TrainingDiverged, match=r"update 7.*step_00000004"):
        train_iql(episodes, tmp_path, CFG)
    monkeypatch.setattr(IQLAgent, "update", original)
    assert [s for s, _ in ckpt.checkpoints(tmp_path)] == [0, 4]
    loaded, _, _ = load_agent(tmp_path)
    assert loaded.step == 4 and all(torch.isfinite(p).all() for p in loaded.critic.parameters())


def test_writing_non_finite_tensors_is_refused(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="non-finite"):
        ckpt.write_checkpoint(tmp_path / "c", {"w": torch.tensor([1.0, float("inf")])}, {})
    assert not (tmp_path / "c").exists() and not list(tmp_path.iterdir())


def test_unreadable_checkpoint_is_a_clear_error(tmp_path):
    with pytest.raises(ckpt.CheckpointError, match="no checkpoint here"):
        load_agent(tmp_path)
    np.save(tmp_path / "x.npy", np.zeros(2))

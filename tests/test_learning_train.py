"""Training entry points end to end on tiny synthetic data: BC, policies, fine-tuning."""

import csv
import dataclasses

import numpy as np
import pytest
import torch

from excavrl.learning import (
    BCConfig,
    EncoderConfig,
    FinetuneConfig,
    IQLConfig,
    Policy,
    finetune,
    load_agent,
    load_policy,
    train_bc,
    train_encoders,
    train_iql,
)
from excavrl.learning.synthetic import synthetic_episodes
from excavrl.learning.transitions import augment_observations

torch.set_num_threads(1)
IQL = IQLConfig(hidden=(16, 16), batch_size=32, steps=20, log_every=5, checkpoint_every=10)


@pytest.fixture(scope="module")
def episodes():
    return synthetic_episodes(4, ("soft", "hard"), length=15, seed=3)


@pytest.fixture(scope="module")
def encoders(episodes, tmp_path_factory):
    cfg = EncoderConfig(hidden=16, decoder_hidden=(16,), steps=4, batch_size=4, max_demos=3, log_every=2,
                        checkpoint_every=0)
    return train_encoders(episodes, tmp_path_factory.mktemp("enc"), cfg)


@pytest.fixture(scope="module")
def iql_run(episodes, encoders, tmp_path_factory):
    out = tmp_path_factory.mktemp("iql")
    return train_iql(episodes, out, IQL, encoders=encoders), out


def test_train_bc_writes_curves_and_a_loadable_policy(tmp_path, episodes, encoders):
    agent = train_bc(episodes, tmp_path, BCConfig(hidden=(16, 16), batch_size=32, steps=10, log_every=5,
                                                   checkpoint_every=5), encoders=encoders)
    for name in ("config.json", "curves.csv", "curves.png"):
        assert (tmp_path / name).exists()
    with open(tmp_path / "curves.csv") as f:
        assert [r["step"] for r in csv.DictReader(f)] == ["5", "10"]
    policy = load_policy(tmp_path, terrain="hard")
    assert policy.name == "bc" and agent.step == 10
    policy.reset(np.random.default_rng(0))
    a = policy.act(episodes[0].observations[0])
    assert a.dtype == np.float32 and a.shape == (8,) and np.all(np.abs(a) <= 1)


def test_policy_matches_the_training_observations(iql_run, episodes):
    agent, out = iql_run
    policy = load_policy(out, terrain="soft")
    assert policy.raw_velocity is False and policy.name == "iql"
    ep = episodes[0]
    s_train = augment_observations([ep], policy.encoders, seed=0)[0]
    for rep in range(2):  # reset() starts the trajectory encoder afresh
        policy.reset(np.random.default_rng(rep))
        s_run = np.stack([policy.observation(c) for c in ep.observations])
        np.testing.assert_allclose(s_run[:, :-5], s_train[:, :-5], atol=1e-6)  # c_t and z_t
        assert np.all(s_run[:, -5:] == policy.z_demo)
    policy.reset(np.random.default_rng(0))
    acts = np.stack([policy.act(c) for c in ep.observations])
    norm = torch.from_numpy(agent.obs_norm.normalize(s_run))
    np.testing.assert_allclose(acts, agent.act(norm).numpy(), atol=1e-6)  # deterministic: the actor mean


def test_load_policy_needs_a_known_terrain_or_demos(iql_run, episodes):
    _, out = iql_run
    with pytest.raises(ValueError, match="no recorded z_demo.*hard, soft"):
        load_policy(out, terrain="fragmented_rocks")
    with pytest.raises(ValueError, match="no recorded z_demo"):
        load_policy(out)  # two terrains recorded: which one?
    policy = load_policy(out, demos=[ep for ep in episodes if ep.terrain == "hard"])
    assert policy.z_demo.shape == (5,)
    given = np.arange(5, dtype=np.float32)
    np.testing.assert_array_equal(load_policy(out, z_demo=given).z_demo, given)


def test_stochastic_policy_samples_within_bounds_and_reproducibly(iql_run, episodes):
    _, out = iql_run
    policy = load_policy(out, terrain="soft", stochastic=True)
    obs = episodes[0].observations[0]
    policy.reset(np.random.default_rng(1))
    a1 = policy.act(obs)
    policy.reset(np.random.default_rng(1))
    a2 = policy.act(obs)
    np.testing.assert_array_equal(a1, a2)
    assert np.all(np.abs(a1) <= 1) and not np.allclose(a1, load_policy(out, terrain="soft").act(obs))


def test_finetune_appends_episodes_and_trains_with_a_constant_actor_lr(iql_run, episodes, tmp_path):
    offline_agent, out = iql_run
    agent, encoders, _ = load_agent(out)
    assert agent.actor_lr == pytest.approx(0.0)  # the offline cosine ended
    seen = []

    def collect(policy: Policy, n: int):
        new = synthetic_episodes(n, ("soft",), length=10, seed=100 + len(seen), source="scripted")
        new = [dataclasses.replace(ep, source="policy") for ep in new]
        for ep in new:
            policy.reset(np.random.default_rng(0))
            for c in ep.observations[:-1]:
                a = policy.act(c)
                assert a.shape == (8,) and np.all(np.abs(a) <= 1)
        seen.extend(new)
        return new

    cfg = FinetuneConfig(rounds=2, episodes_per_round=1, log_every=5)
    res = finetune(agent, collect, episodes, "soft", tmp_path, cfg, encoders=encoders)
    n_new = sum(ep.length for ep in seen)
    assert res.episodes == seen and len(seen) == 2
    assert res.agent.step == IQL.steps + n_new
    assert res.agent.phase == "finetune" and res.agent.actor_lr == pytest.approx(3e-4)
    with open(tmp_path / "rounds.csv") as f:
        rounds = list(csv.DictReader(f))
    assert [float(r["actor_lr"]) for r in rounds] == pytest.approx([3e-4, 3e-4])
    assert int(rounds[-1]["transitions"]) == sum(ep.length for ep in episodes) + n_new
    with open(tmp_path / "curves.csv") as f:
        lrs = [float(r["actor_lr"]) for r in csv.DictReader(f)]
    assert lrs and all(lr == pytest.approx(3e-4) for lr in lrs)
    reloaded, _, meta = load_agent(res.checkpoint)
    assert reloaded.phase == "finetune" and reloaded.step == res.agent.step
    np.testing.assert_allclose(load_policy(res.checkpoint).z_demo, load_policy(out, terrain="soft").z_demo)
    with pytest.raises(ValueError, match="already holds checkpoints"):
        finetune(agent, collect, episodes, "soft", tmp_path, cfg, encoders=encoders)


def test_the_same_finetuning_run_again_after_a_kill_ends_as_an_uninterrupted_one(iql_run, episodes, tmp_path):
    """Fine-tuning does not resume: the same one again in its folder starts over (a killed run's
    checkpoints were refused before); another fine-tuning in that folder is still refused."""
    from excavrl.learning import checkpoint as ckpt

    _, out = iql_run
    cfg = FinetuneConfig(rounds=2, episodes_per_round=1, log_every=5)

    def collector(die_in_round: int | None = None):
        calls = [0]

        def collect(policy: Policy, n: int):
            calls[0] += 1
            if calls[0] == die_in_round:
                raise KeyboardInterrupt  # the kill, after round 1 wrote its checkpoint
            new = synthetic_episodes(n, ("soft",), length=10, seed=100 + calls[0], source="scripted")
            return [dataclasses.replace(ep, source="policy") for ep in new]
        return collect

    def run(folder, collect):
        agent, enc, _ = load_agent(out)
        return finetune(agent, collect, episodes, "soft", folder, cfg, encoders=enc)

    reference = run(tmp_path / "a", collector())
    with pytest.raises(KeyboardInterrupt):
        run(tmp_path / "b", collector(die_in_round=2))
    assert ckpt.checkpoints(tmp_path / "b")  # what the killed run left
    again = run(tmp_path / "b", collector())
    (ta, _), (tb, _) = ckpt.read_checkpoint(reference.checkpoint), ckpt.read_checkpoint(again.checkpoint)
    assert sorted(ta) == sorted(tb) and all(torch.equal(ta[k], tb[k]) for k in ta)
    steps = [[p.name for _, p in ckpt.checkpoints(tmp_path / d)] for d in "ab"]
    assert steps[0] == steps[1]
    assert (tmp_path / "b" / "rounds.csv").read_text() == (tmp_path / "a" / "rounds.csv").read_text()
    run(tmp_path / "b", collector())  # a finished one too
    other, enc, _ = load_agent(reference.checkpoint)  # another starting policy: not mixed in
    with pytest.raises(ValueError, match="already holds checkpoints of another fine-tuning"):
        finetune(other, collector(), episodes, "soft", tmp_path / "b", cfg, encoders=enc)


def test_policy_observation_shape_is_checked(iql_run):
    _, out = iql_run
    with pytest.raises(ValueError, match=r"observation has shape \(22,\), expected \(9,\)"):
        load_policy(out, terrain="soft").act(np.zeros(22, np.float32))


def test_prior_latent_scaling_passes_the_latents_as_they_are_and_the_policy_runs_them_so(
        tmp_path, episodes, encoders):
    """latent_scaling="prior": z_t and z_demo keep mean 0 and std 1 in the policy's normaliser
    (the context is standardised as before), and the loaded policy feeds the actor exactly that."""
    agent = train_iql(episodes, tmp_path, dataclasses.replace(IQL, latent_scaling="prior"), encoders=encoders)
    z = encoders.z_names

    def stats(norm):
        return dict(zip(norm.names, zip(norm.mean, norm.std, strict=True), strict=True))

    prior = stats(agent.obs_norm)
    assert all(prior[name] == (0.0, 1.0) for name in z)
    assert any(prior[c][1] != 1.0 for c in agent.obs_norm.names if c not in z)
    policy = load_policy(tmp_path, terrain="soft")
    policy.reset(np.random.default_rng(0))
    s = policy.observation(episodes[0].observations[0])
    np.testing.assert_array_equal(agent.obs_norm.normalize(s)[-len(z):], s[-len(z):])
    default = stats(train_iql(episodes, tmp_path / "data", IQL, encoders=encoders).obs_norm)
    assert any(default[name] != (0.0, 1.0) for name in z)  # "data" standardises the latents too


def test_normalizer_refuses_unscaled_channels_it_does_not_have():
    from excavrl.learning.normalization import Normalizer

    with pytest.raises(ValueError, match=r"unscaled channels \['z9'\]"):
        Normalizer.fit(np.ones((3, 2)), ("a", "b"), unscaled=("z9",))
    with pytest.raises(ValueError, match="latent_scaling"):
        IQLConfig(latent_scaling="terrain")

"""IQL: each loss on hand-computed cases, the update's wiring, schedules, and learning itself."""

import copy
import math

import numpy as np
import pytest
import torch

from excavrl.checks.bench_train import ReferenceIQL, StackedIQL, update_flops
from excavrl.learning.iql import (
    ActorLRGuard,
    Batch,
    IQLAgent,
    IQLConfig,
    LRSchedule,
    actor_loss,
    advantage_weights,
    critic_loss,
    dataset_reward_scale,
    expectile_loss,
    expectile_weight,
    polyak_update_,
    q_backup,
    reward_scale,
    value_loss,
)
from excavrl.learning.networks import MLP, GaussianActor, StackedMLP, TwinCritic
from excavrl.learning.normalization import Normalizer

torch.set_num_threads(1)
OBS, ACT = 6, 3
NAMES = [f"s{i}" for i in range(OBS)]
ACTS = [f"a{i}" for i in range(ACT)]


def make_agent(**kw) -> IQLAgent:
    cfg = IQLConfig(hidden=(32, 32), batch_size=16, **kw)
    return IQLAgent(NAMES, ACTS, cfg, Normalizer.identity(NAMES))


def make_batch(n=16, seed=0, terminal_every=4) -> Batch:
    g = torch.Generator().manual_seed(seed)
    mask = torch.ones(n)
    mask[::terminal_every] = 0.0
    return Batch(obs=torch.randn(n, OBS, generator=g), act=torch.rand(n, ACT, generator=g) * 2 - 1,
                 rew=torch.randn(n, generator=g), mask=mask, next_obs=torch.randn(n, OBS, generator=g))


# --- losses on hand-computed cases ------------------------------------------------------------

def test_expectile_weights_are_tau_above_and_one_minus_tau_below():
    u = torch.tensor([2.0, 0.5, -0.5, -3.0])
    assert torch.allclose(expectile_weight(u, 0.7), torch.tensor([0.7, 0.7, 0.3, 0.3]))
    # mean of 0.7*4, 0.7*0.25, 0.3*0.25, 0.3*9
    assert expectile_loss(u, 0.7).item() == pytest.approx((2.8 + 0.175 + 0.075 + 2.7) / 4)


def test_value_loss_regresses_v_toward_q_with_the_expectile():
    q = torch.tensor([1.0, 1.0])
    v = torch.tensor([0.0, 2.0])  # u = q - v = +1 (weight tau) and -1 (weight 1 - tau)
    assert value_loss(v, q, 0.9).item() == pytest.approx((0.9 + 0.1) / 2)


def test_advantage_weights_are_clipped_at_100():
    q = torch.tensor([0.0, 1.0, 10.0])
    v = torch.zeros(3)
    w = advantage_weights(q, v, beta=3.0, clip=100.0)
    assert w[0].item() == pytest.approx(1.0)
    assert w[1].item() == pytest.approx(math.exp(3.0))
    assert w[2].item() == 100.0  # exp(30) clipped


def test_actor_loss_is_weighted_negative_log_likelihood():
    lp = torch.tensor([-1.0, -2.0])
    w = torch.tensor([2.0, 0.5])
    assert actor_loss(lp, w).item() == pytest.approx((2.0 + 1.0) / 2)


def test_q_backup_masks_terminal_states():
    y = q_backup(torch.tensor([1.0, 1.0]), torch.tensor([1.0, 0.0]), torch.tensor([10.0, 10.0]), 0.99)
    assert y.tolist() == pytest.approx([1.0 + 9.9, 1.0])


def test_critic_loss_sums_both_heads():
    q = torch.tensor([[1.0, 2.0], [3.0, 2.0]])  # (2 heads, 2 samples)
    y = torch.tensor([1.0, 1.0])
    assert critic_loss(q, y).item() == pytest.approx(((0 + 4) + (1 + 1)) / 2)


def test_polyak_moves_target_by_tau():
    target, online = [torch.zeros(3)], [torch.ones(3) * 2.0]
    polyak_update_(target, online, 0.005)
    assert torch.allclose(target[0], torch.full((3,), 0.01))


def test_reward_scale_is_1000_over_return_range():
    assert reward_scale([-30.0, -10.0, -20.0]) == pytest.approx(1000.0 / 20.0)
    assert reward_scale([-5.0]) == 1.0


def test_unjammed_reward_scale_ignores_the_jammed_returns():
    from types import SimpleNamespace as Ep

    eps = [Ep(episode_return=-30.0, jammed=False), Ep(episode_return=-10.0, jammed=False),
           Ep(episode_return=-990.0, jammed=True)]
    assert dataset_reward_scale(eps, "trajectory_range") == pytest.approx(1000.0 / 980.0)
    assert dataset_reward_scale(eps, "unjammed_range") == pytest.approx(1000.0 / 20.0)
    assert dataset_reward_scale(eps[2:], "unjammed_range") == 1.0  # all jammed: all returns (one here)
    assert dataset_reward_scale(eps, "none") == 1.0
    with pytest.raises(ValueError, match="unjammed_range"):
        dataset_reward_scale(eps, "jam_free")


def test_gaussian_actor_log_prob_and_log_std_clip():
    actor = GaussianActor(OBS, ACT, (8,))
    obs = torch.randn(4, OBS)
    mean = actor.mean(obs)
    assert torch.all(mean.abs() < 1)
    with torch.no_grad():
        actor.log_std.fill_(-9.0)  # below the clip
    assert torch.allclose(actor.clipped_log_std(), torch.full((ACT,), -5.0))
    act = torch.rand(4, ACT) * 2 - 1
    expected = torch.distributions.Normal(mean, math.exp(-5.0)).log_prob(act).sum(-1)
    assert torch.allclose(actor.log_prob(obs, act), expected, rtol=1e-4)


# --- networks ---------------------------------------------------------------------------------

def test_fused_twin_critic_equals_two_separate_mlps():
    critic = TwinCritic(OBS, ACT, (32, 32), torch.Generator().manual_seed(1))
    obs, act = torch.randn(10, OBS), torch.rand(10, ACT)
    q = critic(obs, act)
    sa = torch.cat([obs, act], -1)
    for i in range(2):
        mlp = critic.net.member(i)
        assert isinstance(mlp, MLP)
        assert torch.allclose(q[i], mlp(sa).squeeze(-1), atol=1e-6)
    assert not torch.allclose(q[0], q[1])  # two different critics


def test_stacked_mlp_with_per_member_inputs_equals_members():
    net = StackedMLP(3, 5, (16,), 2, torch.Generator().manual_seed(2))
    x = torch.randn(3, 7, 5)
    out = net(x)
    for i in range(3):
        assert torch.allclose(out[i], net.member(i)(x[i]), atol=1e-6)


def test_orthogonal_init_and_zero_bias():
    mlp = MLP(OBS, (32,), 32, torch.Generator().manual_seed(0))
    w = mlp.layers[1].weight
    assert torch.allclose(w @ w.T, 2.0 * torch.eye(32), atol=1e-4)  # gain sqrt(2)
    assert torch.all(mlp.layers[0].bias == 0)


# --- the update's wiring ----------------------------------------------------------------------

def _value_after_v_step(agent: IQLAgent, batch: Batch) -> torch.nn.Module:
    """V after only the value step of `agent.update(batch)`, computed on a copy."""
    twin = copy.deepcopy(agent)
    with torch.no_grad():
        q_t = twin.target_critic(batch.obs, batch.act).min(0).values
    loss = value_loss(twin.value(batch.obs), q_t, twin.cfg.expectile)
    twin.value_opt.zero_grad()
    loss.backward()
    twin.value_opt.step()
    return twin.value


def _perturb_online_critic(agent: IQLAgent) -> None:
    with torch.no_grad():
        agent.critic.net.biases[-1].add_(50.0)  # online Q now far from the target Q


def test_v_is_trained_against_target_q_not_online_q():
    agent = make_agent()
    _perturb_online_critic(agent)
    batch = make_batch()
    with torch.no_grad():
        v0 = agent.value(batch.obs)
        from_target = value_loss(v0, agent.target_critic(batch.obs, batch.act).min(0).values, 0.7)
        from_online = value_loss(v0, agent.critic(batch.obs, batch.act).min(0).values, 0.7)
    info = agent.update(batch)
    assert info["value_loss"].item() == pytest.approx(from_target.item(), rel=1e-5)
    assert abs(from_online.item() - from_target.item()) > 100


def test_actor_advantage_uses_v_after_its_update():
    agent = make_agent()
    batch = make_batch()
    v_new = _value_after_v_step(agent, batch)
    with torch.no_grad():
        q_t = agent.target_critic(batch.obs, batch.act).min(0).values
        adv_new = (q_t - v_new(batch.obs)).mean().item()
        adv_old = (q_t - agent.value(batch.obs)).mean().item()
    info = agent.update(batch, stats=True)
    assert info["adv_mean"].item() == pytest.approx(adv_new, abs=1e-6)
    assert abs(adv_new - adv_old) > 1e-5  # the check can tell the two apart


def test_q_target_uses_new_v_of_next_state_and_terminal_mask():
    agent = make_agent()
    batch = make_batch(terminal_every=2)
    v_new = _value_after_v_step(agent, batch)
    with torch.no_grad():
        y = batch.rew + 0.99 * batch.mask * v_new(batch.next_obs)
        y_old_v = batch.rew + 0.99 * batch.mask * agent.value(batch.next_obs)
        y_no_mask = batch.rew + 0.99 * v_new(batch.next_obs)
    info = agent.update(batch, stats=True)
    assert info["backup_mean"].item() == pytest.approx(y.mean().item(), abs=1e-6)
    assert abs(y.mean().item() - y_old_v.mean().item()) > 1e-6
    assert abs(y.mean().item() - y_no_mask.mean().item()) > 1e-3


def test_target_critic_is_polyak_average_after_update():
    agent = make_agent()
    before = [p.clone() for p in agent.target_critic.parameters()]
    agent.update(make_batch())
    for t0, t1, p in zip(before, agent.target_critic.parameters(), agent.critic.parameters(), strict=True):
        assert torch.allclose(t1, 0.995 * t0 + 0.005 * p, atol=1e-7)


def test_agent_update_equals_reference_transliteration():
    """The fast update (fused critic, shared target Q, one backward) computes the reference's math."""
    agent = make_agent(steps=50)
    ref = ReferenceIQL(agent)
    for k in range(8):
        batch = make_batch(seed=k)
        a, r = agent.update(batch), ref.update(batch)
        for name in ("value_loss", "actor_loss", "critic_loss"):
            assert a[name].item() == pytest.approx(r[name].item(), rel=1e-4, abs=1e-5)
    for p, q in zip(agent.actor.parameters(), ref.actor.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-5)
    for p, q in zip(agent.value.parameters(), ref.value.parameters(), strict=True):
        assert torch.allclose(p, q, atol=1e-5)
    for i in range(2):
        for p, q in zip(agent.critic.net.member(i).parameters(), ref.q[i].parameters(), strict=True):
            assert torch.allclose(p, q, atol=1e-5)
        for p, q in zip(agent.target_critic.net.member(i).parameters(), ref.q_target[i].parameters(), strict=True):
            assert torch.allclose(p, q, atol=1e-6)


def test_stacked_agents_update_each_member_like_a_single_agent():
    cfg = IQLConfig(hidden=(16, 16), adam="for-loop", actor_schedule="constant")
    ens = StackedIQL(2, OBS, ACT, cfg, seed=3)
    singles = [ens.member_agent(i, NAMES, ACTS, Normalizer.identity(NAMES)) for i in range(2)]
    batches = [make_batch(seed=s) for s in (0, 1)]
    ens.update(*(torch.stack([getattr(b, f) for b in batches]) for f in Batch._fields))
    for i in range(2):
        singles[i].update(batches[i])
        after = ens.member_agent(i, NAMES, ACTS, Normalizer.identity(NAMES))
        for name in ("actor", "value", "critic", "target_critic"):
            for p, q in zip(getattr(after, name).parameters(), getattr(singles[i], name).parameters(), strict=True):
                assert torch.allclose(p, q, atol=1e-6), (i, name)


def test_flop_count_of_reference_exceeds_agent_by_one_target_pass():
    extra = update_flops("eager") - update_flops("agent_fused_adam")
    assert extra == 2 * 2 * 256 * (30 * 256 + 256 * 256 + 256)


def test_matmul_list_counts_the_agent_update_and_scales_with_stacked_agents():
    from excavrl.checks.bench_train import update_matmuls

    one = update_matmuls("agent")
    # forward of one 2 x 256 MLP with a 22-wide input, batch 256: three matmuls
    assert (1, 256, 22, 256) in one and (1, 256, 256, 256) in one
    assert update_flops("agent") == 582_615_040  # 0.583 GFLOP, the number bench-train JSONs report
    four = update_matmuls("agent", agents=4)
    assert [(m // 4, r, k, c) for m, r, k, c in four] == one


def test_matmul_ceiling_and_parallel_jobs_measure_positive_rates():
    from excavrl.checks.bench_train import matmul_ceiling, parallel_jobs

    assert matmul_ceiling(1, windows=1, updates=5) > 0
    rates = parallel_jobs(2, agents=1, seconds=0.3)
    assert len(rates) == 2 and all(r > 0 for r in rates)


# --- learning rates ---------------------------------------------------------------------------

def test_actor_lr_cosine_decays_to_zero_and_finetuning_is_constant():
    steps = 40
    agent = make_agent(steps=steps)
    assert agent.actor_lr == pytest.approx(3e-4)
    lrs = []
    for k in range(steps):
        lrs.append(agent.actor_lr)
        agent.update(make_batch(seed=k))
    expected = [0.5 * 3e-4 * (1 + math.cos(math.pi * k / steps)) for k in range(steps)]
    assert lrs == pytest.approx(expected)
    assert agent.actor_lr == 0.0  # after the offline steps
    assert all(g["lr"] == pytest.approx(3e-4) for g in agent.critic_opt.param_groups)  # critics constant
    agent.start_finetuning()
    seen = {}
    for k in range(20):
        agent.update(make_batch(seed=100 + k))
        seen[k + 1] = agent.actor_lr
    assert seen[1] == pytest.approx(3e-4) and seen[20] == pytest.approx(3e-4)


def test_cosine_schedule_is_not_periodic():
    s = LRSchedule("cosine", 1.0, 10)
    assert s.lr(0) == 1.0 and s.lr(10) == 0.0 and s.lr(15) == 0.0 and s.lr(20) == 0.0


def test_a_manually_changed_actor_lr_is_refused_not_overwritten():
    agent = make_agent()
    agent.actor_opt.param_groups[0]["lr"] = 1e-2
    with pytest.raises(ActorLRGuard, match="start_finetuning"):
        agent.update(make_batch())


def test_config_validation_names_the_field():
    with pytest.raises(ValueError, match=r"IQLConfig.expectile=1.5 is invalid: expected \(0, 1\)"):
        IQLConfig(expectile=1.5)


# --- learning ---------------------------------------------------------------------------------

def test_iql_recovers_the_better_action_where_bc_copies_the_average():
    """Behaviour: v_z down (better) 35% of the time on average. BC's mean v_z points up; IQL's down."""
    from excavrl.learning.bc import BCAgent, BCConfig
    from excavrl.learning.synthetic import synthetic_episodes
    from excavrl.learning.train import ACT_NAMES
    from excavrl.learning.transitions import ReplayBuffer, augment_observations, observation_names, to_transitions

    episodes = synthetic_episodes(30, ("soft",), length=40, seed=1)
    data = to_transitions(episodes, augment_observations(episodes, None))
    names = observation_names(None)
    norm = Normalizer.fit(data.obs, names)
    scale = reward_scale([ep.episode_return for ep in episodes])
    iql = IQLAgent(names, ACT_NAMES, IQLConfig(hidden=(64, 64), steps=800, seed=0), norm, scale)
    bc = BCAgent(names, ACT_NAMES, BCConfig(hidden=(64, 64), seed=0), norm)
    buf = ReplayBuffer(data, norm, scale, seed=0)
    for _ in range(800):
        iql.update(buf.sample(256))
        bc.update(buf.sample(256))
    obs = torch.from_numpy(norm.normalize(data.obs))
    iql_vz = iql.act(obs)[:, 6].mean().item()
    bc_vz = bc.act(obs)[:, 6].mean().item()
    assert np.mean(data.act[:, 6]) > 0.1  # the data's average goes up
    assert bc_vz > 0.1
    assert iql_vz < -0.3, (iql_vz, bc_vz)


def test_bench_train_returns_rates_and_flops_without_printing(capsys):
    from excavrl.checks.bench_train import bench_train, summary_rows

    r = bench_train(threads=1, updates=20, repeats=1, stacked=(2,), compile=False,
                    only=("eager", "agent_fused_adam", "stacked_2"), processes=0)
    assert capsys.readouterr().out == ""
    assert r["threads"] == 1 and torch.get_num_threads() == 1 and r["matmul_peak_gflops"] > 0
    assert set(r["variants"]) == {"eager", "agent_fused_adam", "stacked_2"}
    v = r["variants"]["agent_fused_adam"]
    assert v["updates_per_s"] > 0 and 0 < v["fraction_of_peak"] < 1.5 and v["exact"]
    assert v["gflop_per_update"] == pytest.approx(update_flops("agent_fused_adam") / 1e9)
    assert r["variants"]["stacked_2"]["agents_per_update"] == 2
    assert set(r["matmul_ceiling"]) == {"agent", "stacked_2"} and "parallel_jobs" not in r
    names = [name for name, _, _ in summary_rows(r)]
    assert names == ["eager", "agent_fused_adam", "stacked_2", "matmul ceiling, agent", "matmul ceiling, stacked_2"]
    assert r["goal"]["updates_per_s"] == 250
    assert r["goal"]["met_by"] == [n for n, rate, _ in summary_rows(r) if rate >= 250]

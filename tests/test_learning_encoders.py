"""Sequence VAEs: incremental encoding, the product of Gaussians, augmentation, training, diagnostics."""

import csv
import json

import numpy as np
import pytest
import torch

from excavrl.data.episodes import OBS_NAMES
from excavrl.learning.checkpoint import CheckpointError
from excavrl.learning.diagnostics import linear_probe, pca_2d
from excavrl.learning.encoders import (
    ContextEncoders,
    ContextSets,
    DemoPool,
    EncoderConfig,
    PaddedEpisodes,
    demo_vae_loss,
    gaussian_kl,
    product_of_gaussians,
    trajectory_vae_loss,
)
from excavrl.learning.normalization import Normalizer
from excavrl.learning.synthetic import synthetic_episodes
from excavrl.learning.train import train_encoders
from excavrl.learning.transitions import augment_observations, observation_names

torch.set_num_threads(1)
TINY = EncoderConfig(hidden=16, decoder_hidden=(32,), max_demos=4, batch_size=8)


@pytest.fixture(scope="module")
def episodes():
    return synthetic_episodes(6, ("soft", "hard"), length=20, seed=0)


@pytest.fixture(scope="module")
def encoders(episodes):
    norm = Normalizer.fit(np.concatenate([ep.observations for ep in episodes]), OBS_NAMES)
    return ContextEncoders(TINY, norm).requires_grad_(False)


def test_incremental_trajectory_encoding_equals_full_prefix(encoders, episodes):
    full = encoders.encode_prefixes(episodes[:3])
    for ep, z_full in zip(episodes[:3], full, strict=True):
        state = encoders.trajectory_state()
        steps = np.stack([state.step(c) for c in ep.observations])
        assert steps.shape == (ep.length + 1, TINY.z_traj_dim)
        np.testing.assert_allclose(steps, z_full, atol=1e-6)
        # Each prefix encoded on its own gives the same z_t too.
        t = ep.length // 2
        prefix = encoders.traj.posterior(torch.from_numpy(
            encoders.context_norm.normalize(ep.observations[: t + 1]))[None])[0]
        np.testing.assert_allclose(prefix[0, -1].numpy(), steps[t], atol=1e-6)
    state.reset()
    np.testing.assert_allclose(state.step(episodes[2].observations[0]), full[2][0], atol=1e-6)


def test_product_of_gaussians_matches_closed_form():
    mu = torch.tensor([[1.0], [3.0]])
    var = torch.tensor([[1.0], [4.0]])
    m, logvar = product_of_gaussians(mu, var.log())
    prec = 1 / 1.0 + 1 / 4.0
    assert m.item() == pytest.approx((1.0 / 1.0 + 3.0 / 4.0) / prec)
    assert logvar.exp().item() == pytest.approx(1 / prec)
    # K identical factors: same mean, variance / K.
    m, logvar = product_of_gaussians(torch.full((5, 2), 0.7), torch.zeros(5, 2))
    assert torch.allclose(m, torch.full((2,), 0.7)) and torch.allclose(logvar.exp(), torch.full((2,), 0.2))
    # A mask drops factors.
    m, _ = product_of_gaussians(mu, var.log(), mask=torch.tensor([1.0, 0.0]))
    assert m.item() == pytest.approx(1.0)


def test_gaussian_kl_matches_torch():
    mu, logvar = torch.randn(4, 3), torch.randn(4, 3)
    q = torch.distributions.Normal(mu, (0.5 * logvar).exp())
    p = torch.distributions.Normal(torch.zeros(3), torch.ones(3))
    assert torch.allclose(gaussian_kl(mu, logvar), torch.distributions.kl_divergence(q, p).sum(-1), atol=1e-5)


def test_augmented_observations_layout(encoders, episodes):
    s = augment_observations(episodes, encoders, seed=0)
    names = observation_names(encoders)
    assert len(names) == 9 + TINY.z_traj_dim + TINY.z_demo_dim
    assert names[:9] == OBS_NAMES and names[9] == "z_t_0" and names[-1] == f"z_demo_{TINY.z_demo_dim - 1}"
    z_traj = encoders.encode_prefixes(episodes)
    d = 9 + TINY.z_traj_dim
    for ep, si, zt in zip(episodes, s, z_traj, strict=True):
        assert si.shape == (ep.length + 1, len(names)) and si.dtype == np.float32
        np.testing.assert_array_equal(si[:, :9], ep.observations)
        np.testing.assert_allclose(si[:, 9:d], zt)
        assert np.all(si[:, d:] == si[0, d:])  # z_demo is constant within an episode
    # z_demo comes from subsets of varying K: episodes of one terrain do not all share one.
    soft = [si[0, d:] for ep, si in zip(episodes, s, strict=True) if ep.terrain == "soft"]
    assert len({tuple(np.round(z, 6)) for z in soft}) > 1


def test_default_augmented_observation_has_22_channels(episodes):
    norm = Normalizer.fit(np.concatenate([ep.observations for ep in episodes]), OBS_NAMES)
    enc = ContextEncoders(EncoderConfig(hidden=8, decoder_hidden=(8,)), norm)
    assert len(observation_names(enc)) == 22


def test_demo_pool_needs_demos_for_every_terrain(episodes):
    pool = DemoPool(episodes[:6], ("scripted",))
    with pytest.raises(ValueError, match="hard have no demonstrations"):
        pool.require(["soft", "hard"])
    sets = DemoPool(episodes, ("scripted",)).sample_sets(50, 4, np.random.default_rng(0))
    k = sets.mask.sum(1)
    assert k.min() >= 1 and k.max() <= 4 and len(set(k.tolist())) > 1
    terrain = np.array([ep.terrain for ep in episodes])
    for members, mask, target in zip(sets.members, sets.mask, sets.targets, strict=True):
        used = members[mask > 0].numpy()
        assert len(set(used)) == len(used)  # without replacement
        assert len(set(terrain[used])) == 1 and terrain[target] == terrain[used[0]]  # one terrain per set


def test_train_encoders_learns_and_writes_its_files(tmp_path, episodes):
    cfg = EncoderConfig(hidden=16, decoder_hidden=(32,), max_demos=4, batch_size=8, steps=60, kl_warmup_steps=20,
                        lr=3e-3, log_every=10, checkpoint_every=30)
    enc = train_encoders(episodes, tmp_path, cfg)
    for name in ("config.json", "curves.csv", "curves.png", "diagnostics.json", "z_demo_pca.png",
                 "encoders/model.safetensors", "encoders/meta.json"):
        assert (tmp_path / name).exists(), name
    with open(tmp_path / "curves.csv") as f:
        rows = list(csv.DictReader(f))
    assert float(rows[-1]["traj_recon"]) < 0.7 * float(rows[0]["traj_recon"])
    assert float(rows[-1]["demo_recon"]) < 0.7 * float(rows[0]["demo_recon"])
    assert float(rows[0]["kl_weight"]) < float(rows[-1]["kl_weight"]) == pytest.approx(0.1)
    assert not any(p.requires_grad for p in enc.parameters())
    diag = json.loads((tmp_path / "diagnostics.json").read_text())
    assert set(diag["reconstruction"]) == {"trajectory_mse", "trajectory_mse_z0", "demo_mse", "demo_mse_z0"}
    rec = diag["reconstruction"]  # the latents carry something: decoding from them beats z = 0
    assert rec["trajectory_mse"] < 0.95 * rec["trajectory_mse_z0"] and rec["demo_mse"] < 0.95 * rec["demo_mse_z0"]
    assert diag["linear_probe"]["n_test"] > 0 and diag["linear_probe_context_stats"]["n_test"] > 0
    assert diag["linear_probe_products"]["k"] == 4 and diag["linear_probe_products"]["n_test"] == 2 * 40
    from excavrl.learning.train import load_encoders

    again = load_encoders(tmp_path)
    assert again.fingerprint() == enc.fingerprint()
    np.testing.assert_array_equal(again.z_demo(episodes[:3]), enc.z_demo(episodes[:3]))


def test_trajectory_loss_decodes_the_next_horizon_transitions_from_each_z_t(encoders, episodes):
    # Episodes of different lengths, so the padding and the episode ends are exercised.
    eps = [episodes[0], synthetic_episodes(1, ("hard",), length=12, seed=5)[0]]
    assert eps[0].length != eps[1].length
    batch = PaddedEpisodes.build(eps, encoders.context_norm)
    horizon = 4
    loss, info = trajectory_vae_loss(encoders.traj, batch, 0.5, horizon, torch.Generator().manual_seed(3))
    mu, logvar, _ = encoders.traj.posterior(batch.contexts)
    mu, logvar = mu[:, :-1], logvar[:, :-1]
    z = mu + torch.randn(mu.shape, generator=torch.Generator().manual_seed(3)) * torch.exp(0.5 * logvar)
    per_z, next_only, kls = [], [], []
    for i, ep in enumerate(eps):
        for t in range(ep.length):
            err = [float((encoders.traj.decode(z[i, t], batch.contexts[i, t + h], batch.actions[i, t + h])
                          - batch.contexts[i, t + h + 1]).square().sum())
                   for h in range(horizon) if t + h < ep.length]
            per_z.append(sum(err))
            next_only.append(err[0])
            kls.append(float(gaussian_kl(mu[i, t], logvar[i, t])))
    assert float(info["recon"]) == pytest.approx(np.mean(per_z), rel=1e-5)
    assert float(info["recon_next"]) == pytest.approx(np.mean(next_only), rel=1e-5)
    assert float(loss) == pytest.approx(np.mean(per_z) + 0.5 * np.mean(kls), rel=1e-5)
    one, _ = trajectory_vae_loss(encoders.traj, batch, 0.5, 1, torch.Generator().manual_seed(3))
    assert float(one) == pytest.approx(np.mean(next_only) + 0.5 * np.mean(kls), rel=1e-5)


def test_demo_loss_sums_the_target_demos_error_over_its_steps(encoders, episodes):
    demos = PaddedEpisodes.build(episodes, encoders.context_norm)
    sets = ContextSets(members=torch.tensor([[0, 1], [7, 7]]), mask=torch.tensor([[1.0, 1.0], [1.0, 0.0]]),
                       targets=torch.tensor([2, 8]))
    _, info = demo_vae_loss(encoders.demo, demos, sets, 0.0, torch.Generator().manual_seed(0))
    steps = demos.lengths[sets.targets].float()
    assert float(info["recon"]) == pytest.approx(float(info["recon_per_step"]) * float(steps.mean()), rel=1e-5)


def test_action_response_decoder_predicts_the_scaled_change_from_z_and_the_action_alone(tmp_path, episodes):
    cfg = EncoderConfig(hidden=16, decoder_hidden=(32,), max_demos=4, batch_size=8, steps=80, kl_warmup_steps=20,
                        lr=3e-3, log_every=10, checkpoint_every=0, z_demo_dim=3, demo_decoder="action_response")
    enc = train_encoders(episodes, tmp_path, cfg)
    demos = PaddedEpisodes.build(episodes, enc.context_norm)
    # the scale is the per-channel std of the one-step change over the real transitions
    change = np.concatenate([np.diff(enc.context_norm.normalize(ep.observations), axis=0) for ep in episodes])
    np.testing.assert_allclose(enc.demo.change_scale.numpy(), change.std(0, ddof=1), rtol=1e-4)
    target = enc.demo.decode_target(demos.contexts)
    np.testing.assert_allclose(target[0, 3].numpy(), (demos.contexts[0, 4] - demos.contexts[0, 3]).numpy()
                               / enc.demo.change_scale.numpy(), rtol=1e-5)
    z, a = torch.zeros(2, 3), demos.actions[:2, 0]
    c = demos.contexts[:2, 0]
    assert torch.equal(enc.demo.decode(z, c, a), enc.demo.decode(z, c + 5.0, a))  # the context is not an input
    assert enc.z_demo(episodes[:4]).shape == (3,)
    rec = json.loads((tmp_path / "diagnostics.json").read_text())["reconstruction"]
    assert rec["demo_mse"] < 0.95 * rec["demo_mse_z0"]  # scored on its own target, z_demo helps
    from excavrl.learning.train import load_encoders

    again = load_encoders(tmp_path)  # the scale is saved with the weights
    assert torch.equal(again.demo.change_scale, enc.demo.change_scale)
    np.testing.assert_array_equal(again.z_demo(episodes[:3]), enc.z_demo(episodes[:3]))
    with pytest.raises(ValueError, match="demo_decoder.*next_context, action_response"):
        EncoderConfig(demo_decoder="next")
    meta_path = tmp_path / "encoders" / "meta.json"  # encoders saved before the decoder was recorded
    meta = json.loads(meta_path.read_text())
    del meta["encoders"]["encoder_config"]["demo_decoder"]
    meta_path.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="did not record their demo decoder.*train them again"):
        load_encoders(tmp_path)


def test_linear_probe_separates_separable_latents_and_not_noise():
    rng = np.random.default_rng(0)
    labels = np.repeat(np.array(["a", "b", "c"]), 30)
    centres = {"a": [3, 0], "b": [-3, 0], "c": [0, 3]}
    z = np.array([centres[c] for c in labels]) + rng.normal(0, 0.5, (90, 2))
    good = linear_probe(z, labels, seed=0)
    assert good["test_accuracy"] > 0.9 and good["n_test"] == 27
    noise = linear_probe(rng.normal(size=(90, 2)), labels, seed=0)
    assert noise["test_accuracy"] < 0.7
    assert linear_probe(z, np.full(90, "a")) is None


def test_pca_finds_the_main_axis():
    rng = np.random.default_rng(0)
    z = np.outer(rng.normal(size=200), [3.0, 4.0, 0.0]) / 5 + 0.01 * rng.normal(size=(200, 3))
    _, comps, ratio = pca_2d(z)
    assert abs(abs(comps[0] @ np.array([0.6, 0.8, 0.0])) - 1) < 1e-3 and ratio[0] > 0.99

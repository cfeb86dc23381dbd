"""The two LSTM sequence VAEs of the paper: z_t from the trajectory so far, z_demo from demos.

* Trajectory encoder q_phi1(z_t | c_1:t): an LSTM over the (normalised) contexts seen
  so far, a Gaussian head at every step. At run time it advances one context at a time
  (`TrajectoryEncoderState.step`), keeping the LSTM's (h, c), and gives the same z_t as
  encoding the whole prefix at once.
* Demo encoder q_phi2(z_demo | c_demo): an LSTM over a whole demonstrated trajectory, a
  Gaussian head on its last hidden state. K demonstrations combine by a product of
  Gaussians (PEARL, SMAC): precisions add, means are precision-weighted.

Decoder (both VAEs, the same form): p(c_t+1 | z, c_t, a_t), an MLP predicting the next
normalised context from the latent, the current context and the action, Gaussian with
unit variance, i.e. a squared error summed over the 9 channels (BOReL/VariBAD decode
transitions the same way). Predicting transitions makes the latent carry what the current
context does not show: how this terrain and this bed answer an action (resistance, where
the rocks are). What each latent must explain is a whole stretch of transitions, not one:

* z_t decodes the next `decode_horizon` transitions c_t -> c_t+1, ..., c_t+H-1 -> c_t+H
  (teacher-forced with the recorded contexts and actions; VariBAD decodes the whole
  trajectory from every z_t), their errors summed;
* z_demo decodes every transition of a demo of the same terrain drawn independently of
  the encoded ones (usually another one), summed over its steps, so z_demo must describe
  the terrain, not one episode.

`EncoderConfig.demo_decoder` can give z_demo another decoder, `action_response`: the
one-step change (c_t+1 - c_t) / s (s the per-channel std of that change over the
training demos) from z_demo and a_t alone. Without c_t the context cannot stand in for
the terrain, and every channel's change counts alike, so z_demo must carry how the
terrain answers an action (`studies/zdemo_target.py` measures both decoders).

Summing is what the ELBO asks for, and it matters: with one decoded step per z_t and the
demo's error averaged over its ~100 steps, a latent could win at most one step's error
for its KL, and at the paper's data scale both collapsed to the prior (2026-12-16,
docs/learning.md).

Loss per VAE: reconstruction + beta_KL(step) * KL(q || N(0, I)), beta_KL rising linearly
from 0 over `kl_warmup_steps` (against posterior collapse) to `kl_weight` (0.1, PEARL's
value with a reconstruction summed over features; BOReL uses 0.05).

Both are trained first, then frozen while the policy trains (BOReL's two-stage recipe;
SMAC and VariBAD also keep RL gradients out of the encoder): the RL losses are noisy
and non-stationary targets for a representation, and a frozen encoder lets the
augmented observations s = (c_t, z_t, z_demo) be computed once and written into the
dataset. At inference latents are posterior means.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ..data.episodes import ACT_DIM, OBS_DIM, OBS_NAMES, SOURCES, Episode
from ..runtime.files import short_hash
from .configs import to_json, validate
from .networks import MLP
from .normalization import Normalizer

LOGVAR_MIN, LOGVAR_MAX = -10.0, 6.0  # keeps exp(logvar) and precisions finite
# What the demo VAE's decoder predicts: the next context from (z, c_t, a_t), the paper's; or
# the scaled one-step change of the context from (z, a_t) alone (module docstring).
DEMO_DECODERS = ("next_context", "action_response")


@dataclass(frozen=True)
class EncoderConfig:
    """Both sequence VAEs and their training (one config for the pair)."""

    hidden: int = 128  # LSTM units of each encoder
    z_traj_dim: int = 8  # size of z_t
    z_demo_dim: int = 5  # size of z_demo
    demo_decoder: str = "next_context"  # one of DEMO_DECODERS: what z_demo is trained to predict
    decoder_hidden: tuple[int, ...] = (128, 128)  # ReLU MLP of the next-context decoder
    decode_horizon: int = 10  # transitions z_t decodes from step t on: 1 s at 10 Hz (1: the next only; collapses)
    kl_weight: float = 0.1  # final weight of KL(q || N(0, I)); reconstruction is summed over channels
    kl_warmup_steps: int = 500  # the KL weight rises linearly from 0 over these steps
    steps: int = 2000  # gradient steps of each VAE
    batch_size: int = 32  # episodes (trajectory VAE) or context sets (demo VAE) per step
    lr: float = 1e-3  # Adam learning rate of both VAEs
    grad_clip: float = 10.0  # max global gradient norm (LSTMs); 0 disables clipping
    max_demos: int = 10  # context sets hold K ~ U{1..max_demos} demos (K = 10 at test time)
    demo_sources: tuple[str, ...] = ("scripted",)  # Episode.source values that count as demos
    seed: int = 0  # initialisation, batches and context sets
    log_every: int = 50  # steps between CSV rows
    # Steps between checkpoints (0: only at the end). 200: a kill loses a tenth of a CLI-length
    # run (2000 steps of both LSTM VAEs, a few minutes on a CPU host) for ten small checkpoints;
    # the cadence never changes the weights (the batch and noise RNGs are checkpointed).
    checkpoint_every: int = 200

    def __post_init__(self) -> None:
        object.__setattr__(self, "decoder_hidden", tuple(int(h) for h in self.decoder_hidden))
        object.__setattr__(self, "demo_sources", tuple(self.demo_sources))
        validate(self, {
            "hidden": (self.hidden >= 1, ">= 1"),
            "z_traj_dim": (self.z_traj_dim >= 1, ">= 1"),
            "z_demo_dim": (self.z_demo_dim >= 1, ">= 1"),
            "demo_decoder": (self.demo_decoder in DEMO_DECODERS, f"one of {', '.join(DEMO_DECODERS)}"),
            "decoder_hidden": (all(h >= 1 for h in self.decoder_hidden), "layer sizes >= 1"),
            "decode_horizon": (self.decode_horizon >= 1, ">= 1 (1: z_t decodes only the next transition)"),
            "kl_weight": (self.kl_weight >= 0, ">= 0"),
            "kl_warmup_steps": (self.kl_warmup_steps >= 0, ">= 0"),
            "steps": (self.steps >= 0, ">= 0"),
            "batch_size": (self.batch_size >= 1, ">= 1"),
            "lr": (self.lr > 0, "> 0"),
            "grad_clip": (self.grad_clip >= 0, ">= 0 (0 disables clipping)"),
            "max_demos": (self.max_demos >= 1, ">= 1"),
            "demo_sources": (len(self.demo_sources) >= 1 and set(self.demo_sources) <= set(SOURCES),
                             f"a non-empty subset of {SOURCES}"),
            "seed": (self.seed >= 0, ">= 0"),
            "log_every": (self.log_every >= 1, ">= 1"),
            "checkpoint_every": (self.checkpoint_every >= 0, ">= 0 (0: only at the end)"),
        })

    def kl_weight_at(self, step: int) -> float:
        """The KL weight of gradient step `step` (0-based): linear warm-up from 0."""
        if self.kl_warmup_steps == 0:
            return self.kl_weight
        return self.kl_weight * min(1.0, step / self.kl_warmup_steps)


def z_traj_names(dim: int) -> tuple[str, ...]:
    return tuple(f"z_t_{i}" for i in range(dim))


def z_demo_names(dim: int) -> tuple[str, ...]:
    return tuple(f"z_demo_{i}" for i in range(dim))


def gaussian_kl(mu: torch.Tensor, logvar: torch.Tensor) -> torch.Tensor:
    """KL(N(mu, exp(logvar)) || N(0, I)), summed over the last axis."""
    return 0.5 * (mu.square() + logvar.exp() - 1.0 - logvar).sum(-1)


def product_of_gaussians(mu: torch.Tensor, logvar: torch.Tensor,
                         mask: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Combine K diagonal Gaussians (..., K, z) into one (..., z): prod_k N(mu_k, var_k).

    precision = sum_k 1/var_k, mean = (sum_k mu_k / var_k) / precision. `mask` (..., K)
    marks which of the K factors take part (context sets of different sizes).
    """
    precision = torch.exp(-logvar)
    if mask is not None:
        precision = precision * mask.unsqueeze(-1).to(precision.dtype)
    total = precision.sum(-2)
    mean = (mu * precision).sum(-2) / total
    return mean, -torch.log(total)


def _lstm(hidden: int, generator: torch.Generator | None) -> nn.LSTM:
    """nn.LSTM(9, hidden) with PyTorch's default U(-1/sqrt(hidden), 1/sqrt(hidden)), from `generator`."""
    lstm = nn.LSTM(OBS_DIM, hidden, batch_first=True)
    bound = 1.0 / hidden**0.5
    with torch.no_grad():
        for p in lstm.parameters():
            p.uniform_(-bound, bound, generator=generator)
    return lstm


def _head(hidden: int, z_dim: int, generator: torch.Generator | None) -> nn.Linear:
    """Gaussian head (mu, logvar); starts near the prior: small means, unit variances."""
    head = nn.Linear(hidden, 2 * z_dim)
    with torch.no_grad():
        head.weight.normal_(0.0, 0.01, generator=generator)
        head.bias.zero_()
    return head


def _split(out: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    mu, logvar = out.chunk(2, dim=-1)
    return mu, logvar.clamp(LOGVAR_MIN, LOGVAR_MAX)


class TrajectoryVAE(nn.Module):
    """q_phi1(z_t | c_1:t) and the decoder p(c_t+1 | z_t, c_t, a_t)."""

    def __init__(self, cfg: EncoderConfig, generator: torch.Generator | None = None):
        super().__init__()
        self.lstm = _lstm(cfg.hidden, generator)
        self.head = _head(cfg.hidden, cfg.z_traj_dim, generator)
        self.decoder = MLP(cfg.z_traj_dim + OBS_DIM + ACT_DIM, cfg.decoder_hidden, OBS_DIM, generator)

    def posterior(self, c: torch.Tensor, state: tuple[torch.Tensor, torch.Tensor] | None = None):
        """c: (B, T, 9) normalised contexts -> mu, logvar (B, T, z) and the LSTM state after T.

        Step t's posterior has seen c_0..c_t. Padding after an episode's end does not
        change earlier steps (the LSTM is unidirectional).
        """
        out, state = self.lstm(c, state)
        mu, logvar = _split(self.head(out))
        return mu, logvar, state

    def decode(self, z: torch.Tensor, c: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        return self.decoder(torch.cat([z, c, a], dim=-1))


class DemoVAE(nn.Module):
    """q_phi2(z_demo | c_demo) and its decoder: p(c_t+1 | z_demo, c_t, a_t) (`next_context`),
    or p((c_t+1 - c_t) / s | z_demo, a_t) (`action_response`, s in the buffer `change_scale`)."""

    def __init__(self, cfg: EncoderConfig, generator: torch.Generator | None = None):
        super().__init__()
        self.lstm = _lstm(cfg.hidden, generator)
        self.head = _head(cfg.hidden, cfg.z_demo_dim, generator)
        self.sees_context = cfg.demo_decoder == "next_context"
        width = cfg.z_demo_dim + (OBS_DIM if self.sees_context else 0) + ACT_DIM
        self.decoder = MLP(width, cfg.decoder_hidden, OBS_DIM, generator)
        if not self.sees_context:  # set from the training demos by `set_change_scale`; saved with the weights
            self.register_buffer("change_scale", torch.ones(OBS_DIM))

    def posterior(self, c: torch.Tensor, lengths: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """c: (N, Tmax+1, 9) padded normalised demos of T = `lengths` steps -> mu, logvar (N, z).

        The head reads the LSTM output at each demo's last context c_T (unidirectional,
        so the padding after it does not change it).
        """
        out, _ = self.lstm(c)
        return _split(self.head(out[torch.arange(len(lengths)), lengths]))

    def decode(self, z: torch.Tensor, c: torch.Tensor, a: torch.Tensor) -> torch.Tensor:
        """The decoder's prediction for transitions from contexts c (ignored by `action_response`)."""
        return self.decoder(torch.cat([z, c, a] if self.sees_context else [z, a], dim=-1))

    def decode_target(self, contexts: torch.Tensor) -> torch.Tensor:
        """What `decode` predicts for the transitions of contexts (N, T+1, 9): (N, T, 9)."""
        if self.sees_context:
            return contexts[:, 1:]
        return (contexts[:, 1:] - contexts[:, :-1]) / self.change_scale

    @torch.no_grad()
    def set_change_scale(self, demos: PaddedEpisodes) -> None:
        """`action_response`: s = the per-channel std of c_t+1 - c_t over the demos' real transitions."""
        if not self.sees_context:
            self.change_scale.copy_(one_step_change_std(demos))


@dataclass
class PaddedEpisodes:
    """Episodes as padded tensors: contexts (N, Tmax+1, 9) normalised, actions (N, Tmax, 8)."""

    contexts: torch.Tensor
    actions: torch.Tensor
    lengths: torch.Tensor  # (N,) steps T of each episode (contexts hold T+1 rows)

    @classmethod
    def build(cls, episodes: Sequence[Episode], norm: Normalizer) -> PaddedEpisodes:
        if not episodes:
            raise ValueError("No episodes to encode.")
        t_max = max(ep.length for ep in episodes)
        c = np.zeros((len(episodes), t_max + 1, OBS_DIM), np.float32)
        a = np.zeros((len(episodes), t_max, ACT_DIM), np.float32)
        for i, ep in enumerate(episodes):
            c[i, : ep.length + 1] = norm.normalize(ep.observations)
            a[i, : ep.length] = ep.actions
        lengths = torch.tensor([ep.length for ep in episodes])
        return cls(torch.from_numpy(c), torch.from_numpy(a), lengths)

    def select(self, idx: torch.Tensor) -> PaddedEpisodes:
        t = int(self.lengths[idx].max())
        return PaddedEpisodes(self.contexts[idx, : t + 1], self.actions[idx, :t], self.lengths[idx])

    def step_mask(self) -> torch.Tensor:
        """(N, Tmax) 1 where step t < T of its episode (a transition c_t -> c_t+1 exists)."""
        steps = torch.arange(self.actions.shape[1])
        return (steps.unsqueeze(0) < self.lengths.unsqueeze(1)).float()


def one_step_change_std(episodes: PaddedEpisodes) -> torch.Tensor:
    """Per-channel std of the one-step change c_t+1 - c_t over every real transition, floored at
    1e-6 (normalised units) so a channel that never changes divides by a number, not by zero."""
    d = episodes.contexts[:, 1:] - episodes.contexts[:, :-1]
    return d[episodes.step_mask().bool()].std(0).clamp(min=1e-6)


def _masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    return (x * mask).sum() / mask.sum().clamp(min=1.0)


def trajectory_vae_loss(vae: TrajectoryVAE, batch: PaddedEpisodes, kl_weight: float, horizon: int = 1,
                        generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
    """Per step t < T: sum_{h < horizon, t+h < T} ||c_t+h+1 - dec(z_t, c_t+h, a_t+h)||^2
    + kl_weight * KL(q(z_t | c_0:t) || N(0, I)), z_t ~ q by reparameterisation; averaged
    over the valid steps t of the batch. `recon` is that sum, `recon_next` its h = 0 term."""
    mu, logvar, _ = vae.posterior(batch.contexts)
    mu, logvar = mu[:, :-1], logvar[:, :-1]  # the posterior after the last context decodes nothing
    eps = torch.randn(mu.shape, generator=generator)
    z = mu + eps * torch.exp(0.5 * logvar)
    mask = batch.step_mask()
    steps = mask.shape[1]
    err, recon_next = torch.zeros_like(mask), torch.zeros(())
    for h in range(min(horizon, steps)):
        pred = vae.decode(z[:, : steps - h], batch.contexts[:, h:-1], batch.actions[:, h:])
        e = (pred - batch.contexts[:, h + 1:]).square().sum(-1) * mask[:, h:]  # 0 once t + h >= T
        err[:, : steps - h] += e
        if h == 0:
            recon_next = _masked_mean(e, mask)
    recon = _masked_mean(err, mask)
    kl = _masked_mean(gaussian_kl(mu, logvar), mask)
    loss = recon + kl_weight * kl
    return loss, {"loss": loss, "recon": recon, "recon_next": recon_next, "kl": kl}


@dataclass
class ContextSets:
    """S context sets for the demo VAE: member demos (S, K) with a mask, and a decoding target."""

    members: torch.Tensor  # (S, Kmax) indices into the demo pool (padded with 0)
    mask: torch.Tensor  # (S, Kmax) 1 for real members
    targets: torch.Tensor  # (S,) index of the demo whose transitions are decoded


class DemoPool:
    """The demos of each terrain: which episodes of a dataset q_phi2 may encode."""

    def __init__(self, episodes: Sequence[Episode], sources: Sequence[str]):
        self.episodes = [ep for ep in episodes if ep.source in sources]
        self.by_terrain: dict[str, list[int]] = {}
        for i, ep in enumerate(self.episodes):
            self.by_terrain.setdefault(ep.terrain, []).append(i)
        self.sources = tuple(sources)

    def require(self, terrains: Sequence[str]) -> None:
        missing = sorted(set(terrains) - set(self.by_terrain))
        if missing:
            raise ValueError(f"Terrain(s) {', '.join(missing)} have no demonstrations (episodes with source in "
                             f"{self.sources}); z_demo needs at least one per terrain. Collect scripted episodes "
                             "there, or set EncoderConfig.demo_sources.")

    def sample_sets(self, n: int, max_demos: int, rng: np.random.Generator) -> ContextSets:
        terrains = sorted(self.by_terrain)
        members = np.zeros((n, max_demos), np.int64)  # padding repeats the first member
        mask = np.zeros((n, max_demos), np.float32)
        targets = np.zeros(n, np.int64)
        for s in range(n):
            pool = self.by_terrain[terrains[rng.integers(len(terrains))]]
            k = int(rng.integers(1, min(max_demos, len(pool)) + 1))
            members[s, :k] = rng.choice(pool, size=k, replace=False)
            members[s, k:] = members[s, 0]
            mask[s, :k] = 1.0
            targets[s] = pool[rng.integers(len(pool))]
        return ContextSets(torch.from_numpy(members), torch.from_numpy(mask), torch.from_numpy(targets))

    def subset(self, terrain: str, k: int, rng: np.random.Generator) -> list[int]:
        pool = self.by_terrain[terrain]
        return sorted(int(i) for i in rng.choice(pool, size=min(k, len(pool)), replace=False))


def sample_set_latents(vae: DemoVAE, demos: PaddedEpisodes, sets: ContextSets,
                       generator: torch.Generator | None = None) -> tuple[torch.Tensor, ...]:
    """z ~ prod_k q(z | demo_k) for every context set (reparameterised), with the product's
    mu and logvar (S, z). Each demo a set uses is encoded once, however many sets hold it."""
    used = torch.unique(sets.members[sets.mask > 0])
    where = torch.zeros(len(demos.lengths), dtype=torch.long)
    where[used] = torch.arange(len(used))
    encoded = demos.select(used)
    mu_d, logvar_d = vae.posterior(encoded.contexts, encoded.lengths)
    mu, logvar = product_of_gaussians(mu_d[where[sets.members]], logvar_d[where[sets.members]], sets.mask)
    return mu + torch.randn(mu.shape, generator=generator) * torch.exp(0.5 * logvar), mu, logvar


def demo_vae_loss(vae: DemoVAE, demos: PaddedEpisodes, sets: ContextSets, kl_weight: float,
                  generator: torch.Generator | None = None) -> tuple[torch.Tensor, dict]:
    """Per context set: z ~ prod_k q(z | demo_k); the target demo's transitions decoded from z:
    sum over its steps of ||c_t+1 - dec(z, c_t, a_t)||^2 (`action_response`: of the scaled
    change from dec(z, a_t)), + kl_weight * KL(prod || N(0, I)); averaged over the sets.
    `recon_per_step` is the error per decoded step."""
    z, mu, logvar = sample_set_latents(vae, demos, sets, generator)
    target = demos.select(sets.targets)
    steps = target.actions.shape[1]
    pred = vae.decode(z.unsqueeze(1).expand(-1, steps, -1), target.contexts[:, :-1], target.actions)
    err = (pred - vae.decode_target(target.contexts)).square().sum(-1)
    mask = target.step_mask()
    recon = (err * mask).sum(1).mean()
    kl = gaussian_kl(mu, logvar).mean()
    loss = recon + kl_weight * kl
    return loss, {"loss": loss, "recon": recon, "recon_per_step": (err * mask).sum() / mask.sum(), "kl": kl}


class ContextEncoders(nn.Module):
    """The trained pair with the context statistics they were trained on (frozen after training)."""

    def __init__(self, cfg: EncoderConfig, context_norm: Normalizer):
        super().__init__()
        if context_norm.names != OBS_NAMES:
            raise ValueError(f"ContextEncoders: context channels are {context_norm.names}, expected {OBS_NAMES}.")
        g = torch.Generator().manual_seed(cfg.seed)
        self.cfg = cfg
        self.context_norm = context_norm
        self.traj = TrajectoryVAE(cfg, g)
        self.demo = DemoVAE(cfg, g)

    @property
    def z_names(self) -> tuple[str, ...]:
        return z_traj_names(self.cfg.z_traj_dim) + z_demo_names(self.cfg.z_demo_dim)

    def config_json(self) -> dict:
        return {"encoder_config": to_json(self.cfg), "context_norm": self.context_norm.to_json()}

    def fingerprint(self) -> str:
        """sha256 of the config, the statistics and the weights: names this exact frozen encoder."""
        parts: list[str | bytes] = [json.dumps(self.config_json(), sort_keys=True)]
        for name, t in sorted(self.state_dict().items()):
            parts += [name, t.detach().contiguous().numpy().tobytes()]
        return short_hash(*parts)

    @torch.no_grad()
    def encode_prefixes(self, episodes: Sequence[Episode]) -> list[np.ndarray]:
        """z_t (posterior mean) for every prefix of every episode: a list of (T+1, z_traj) arrays."""
        padded = PaddedEpisodes.build(episodes, self.context_norm)
        mu, _, _ = self.traj.posterior(padded.contexts)
        return [mu[i, : ep.length + 1].numpy().astype(np.float32) for i, ep in enumerate(episodes)]

    @torch.no_grad()
    def demo_posteriors(self, demos: Sequence[Episode]) -> tuple[torch.Tensor, torch.Tensor]:
        """q_phi2 of each demo on its own: mu, logvar (N, z_demo)."""
        padded = PaddedEpisodes.build(demos, self.context_norm)
        return self.demo.posterior(padded.contexts, padded.lengths)

    @torch.no_grad()
    def z_demo(self, demos: Sequence[Episode]) -> np.ndarray:
        """The posterior mean of the product over `demos` (the paper uses 10 at test time)."""
        mu, logvar = self.demo_posteriors(demos)
        mean, _ = product_of_gaussians(mu, logvar)
        return mean.numpy().astype(np.float32)

    def trajectory_state(self) -> TrajectoryEncoderState:
        return TrajectoryEncoderState(self)


class TrajectoryEncoderState:
    """q_phi1 run one context at a time: `step(c)` gives z_t after c_0..c_t (posterior mean).

    Equals `ContextEncoders.encode_prefixes` on the whole prefix; `reset()` starts a new
    episode.
    """

    def __init__(self, encoders: ContextEncoders):
        self.encoders = encoders
        self.state: tuple[torch.Tensor, torch.Tensor] | None = None
        self.t = 0

    def reset(self) -> None:
        self.state = None
        self.t = 0

    @torch.no_grad()
    def step(self, context: np.ndarray) -> np.ndarray:
        c = np.asarray(context, dtype=np.float32)
        if c.shape != (OBS_DIM,):
            raise ValueError(f"TrajectoryEncoderState.step: context has shape {c.shape}, expected ({OBS_DIM},) "
                             f"with channels {OBS_NAMES}.")
        x = torch.from_numpy(self.encoders.context_norm.normalize(c)).view(1, 1, OBS_DIM)
        mu, _, self.state = self.encoders.traj.posterior(x, self.state)
        self.t += 1
        return mu[0, 0].numpy().astype(np.float32)

"""Episodes -> augmented observations s = (c_t, z_t, z_demo) -> transitions -> sampled batches.

For every episode the frozen encoders give z_t (posterior mean after c_0..c_t, for all
T+1 observations) and one z_demo: the posterior mean of the product over a random
subset of that terrain's demonstrations, K ~ U{1..max_demos} (so the K = 10 used at
test time is inside the training distribution). z_demo is constant within an episode
(it is a property of the terrain), so s_t and s_t+1 share it and the Bellman backup
stays within one task. Without encoders, s = c (the 9-float context).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import torch

from ..data.episodes import OBS_NAMES, Episode
from ..runtime.files import short_hash
from .encoders import ContextEncoders, DemoPool, product_of_gaussians
from .iql import Batch
from .normalization import Normalizer


def observation_names(encoders: ContextEncoders | None) -> tuple[str, ...]:
    """Channel names of s: the context, then z_t and z_demo when there are encoders."""
    return OBS_NAMES if encoders is None else OBS_NAMES + encoders.z_names


@dataclass(frozen=True)
class Transitions:
    """Flat (s, a, r, terminal, s') arrays, raw (unnormalised, unscaled), float32."""

    obs: np.ndarray  # (N, D)
    act: np.ndarray  # (N, 8)
    rew: np.ndarray  # (N,)
    terminal: np.ndarray  # (N,) 1.0 where the episode terminated at this step
    next_obs: np.ndarray  # (N, D)

    def __len__(self) -> int:
        return len(self.act)

    def fingerprint(self) -> str:
        return short_hash(*(np.ascontiguousarray(a).tobytes()
                            for a in (self.obs, self.act, self.rew, self.terminal, self.next_obs)))

    @classmethod
    def concat(cls, parts: Sequence[Transitions]) -> Transitions:
        return cls(*(np.concatenate([getattr(p, f) for p in parts]) for f in
                     ("obs", "act", "rew", "terminal", "next_obs")))


def augment_observations(episodes: Sequence[Episode], encoders: ContextEncoders | None,
                         demo_episodes: Sequence[Episode] | None = None,
                         seed: int = 0) -> list[np.ndarray]:
    """s for every observation of every episode: a list of (T+1, D) float32 arrays.

    `demo_episodes` is the pool z_demo is drawn from (default: `episodes` itself); each
    episode's terrain needs at least one demonstration there.
    """
    if encoders is None:
        return [np.asarray(ep.observations, np.float32) for ep in episodes]
    rng = np.random.default_rng(seed)
    pool = DemoPool(episodes if demo_episodes is None else demo_episodes, encoders.cfg.demo_sources)
    pool.require(sorted({ep.terrain for ep in episodes}))
    mu, logvar = encoders.demo_posteriors(pool.episodes)
    z_traj = encoders.encode_prefixes(episodes)
    out = []
    for ep, zt in zip(episodes, z_traj, strict=True):
        k = int(rng.integers(1, encoders.cfg.max_demos + 1))
        idx = torch.tensor(pool.subset(ep.terrain, k, rng))
        z_demo, _ = product_of_gaussians(mu[idx], logvar[idx])
        zd = np.broadcast_to(z_demo.numpy().astype(np.float32), (ep.length + 1, len(z_demo)))
        out.append(np.concatenate([ep.observations.astype(np.float32), zt, zd], axis=1))
    return out


def to_transitions(episodes: Sequence[Episode], observations: Sequence[np.ndarray]) -> Transitions:
    """Pair s_t with s_t+1 within each episode (augmented observations from `augment_observations`)."""
    parts = []
    for ep, s in zip(episodes, observations, strict=True):
        parts.append(Transitions(
            obs=s[:-1], act=ep.actions.astype(np.float32), rew=ep.rewards.astype(np.float32),
            terminal=ep.terminations.astype(np.float32), next_obs=s[1:]))
    return Transitions.concat(parts)


class ReplayBuffer:
    """Normalised, reward-scaled transitions in one packed tensor; uniform sampling with replacement.

    Row layout [s | a | r | mask | s'], so a batch is one `index_select` and slices of it.
    """

    def __init__(self, transitions: Transitions, obs_norm: Normalizer, reward_scale: float, seed: int = 0):
        self.obs_norm = obs_norm
        self.reward_scale = float(reward_scale)
        self.obs_dim = obs_norm.dim
        self.generator = torch.Generator().manual_seed(seed)
        self.data = self._pack(transitions)

    def _pack(self, t: Transitions) -> torch.Tensor:
        if t.obs.shape[1] != self.obs_dim:
            raise ValueError(f"ReplayBuffer: observations have {t.obs.shape[1]} channels, the normaliser "
                             f"{self.obs_dim} ({', '.join(self.obs_norm.names)}).")
        cols = [self.obs_norm.normalize(t.obs), t.act, (t.rew * self.reward_scale)[:, None],
                (1.0 - t.terminal)[:, None], self.obs_norm.normalize(t.next_obs)]
        return torch.from_numpy(np.concatenate([c.astype(np.float32) for c in cols], axis=1))

    def __len__(self) -> int:
        return len(self.data)

    def extend(self, transitions: Transitions) -> None:
        self.data = torch.cat([self.data, self._pack(transitions)])

    def sample(self, batch_size: int) -> Batch:
        idx = torch.randint(len(self.data), (batch_size,), generator=self.generator)
        return self.split(self.data.index_select(0, idx))

    def split(self, rows: torch.Tensor) -> Batch:
        d = self.obs_dim
        a = d + (rows.shape[1] - 2 - 2 * d)
        return Batch(obs=rows[:, :d], act=rows[:, d:a], rew=rows[:, a], mask=rows[:, a + 1], next_obs=rows[:, a + 2:])

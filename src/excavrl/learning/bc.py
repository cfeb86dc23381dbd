"""Behavioural cloning, the paper's baseline: an MLP from s = (c_t, z_t, z_demo) to the action.

Paper (Sec. IV-A.2): a two-layer ReLU MLP, learning rate 3e-4, the same auto-encoders
as the offline RL policy. Here: 2 x 256 ReLU, a tanh output (actions live in [-1, 1]),
trained by the mean squared error to the dataset action. MSE on a deterministic tanh
output is the Gaussian negative log-likelihood with a fixed unit std, i.e. IQL's actor
loss with every advantage weight equal to 1 and the std not learned: the two policies
then differ only in IQL's weighting, which is the comparison the paper makes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Literal

import torch

from .configs import validate
from .iql import Batch, make_adam
from .networks import MLP
from .normalization import Normalizer


@dataclass(frozen=True)
class BCConfig:
    """Behavioural cloning and its training loop."""

    lr: float = 3e-4  # Adam, constant (the paper's)
    hidden: tuple[int, ...] = (256, 256)  # ReLU hidden layers
    batch_size: int = 256  # transitions per update
    steps: int = 50_000  # gradient updates (as many as IQL's default)
    adam: Literal["fused", "foreach", "for-loop"] = "fused"  # torch.optim.Adam implementation
    seed: int = 0  # initialisation and batch sampling
    log_every: int = 1000  # updates between CSV rows
    checkpoint_every: int = 1000  # updates between checkpoints (0: only at the end); why 1000: IQLConfig's

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        validate(self, {
            "lr": (self.lr > 0, "> 0"),
            "hidden": (len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), "one or more sizes >= 1"),
            "batch_size": (self.batch_size >= 1, ">= 1"),
            "steps": (self.steps >= 0, ">= 0"),
            "adam": (self.adam in ("fused", "foreach", "for-loop"), "'fused', 'foreach' or 'for-loop'"),
            "seed": (self.seed >= 0, ">= 0"),
            "log_every": (self.log_every >= 1, ">= 1"),
            "checkpoint_every": (self.checkpoint_every >= 0, ">= 0 (0: only at the end)"),
        })


def bc_loss(pred: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
    """Mean over the batch of the squared error summed over action dimensions."""
    return (pred - act).square().sum(-1).mean(-1)


class BCAgent:
    """tanh(MLP(s)) regressed onto dataset actions; same interface as `IQLAgent` for the loops."""

    algo = "bc"

    def __init__(self, obs_names: Sequence[str], act_names: Sequence[str], cfg: BCConfig, obs_norm: Normalizer,
                 reward_scale: float = 1.0):
        if tuple(obs_norm.names) != tuple(obs_names):
            raise ValueError(f"BCAgent: obs_norm channels {obs_norm.names} differ from obs_names {tuple(obs_names)}.")
        self.cfg = cfg
        self.obs_names = tuple(obs_names)
        self.act_names = tuple(act_names)
        self.obs_norm = obs_norm
        self.reward_scale = float(reward_scale)  # unused by BC; kept so datasets are built alike
        g = torch.Generator().manual_seed(cfg.seed)
        self.policy = MLP(len(obs_names), cfg.hidden, len(act_names), g)
        self.opt = make_adam(self.policy.parameters(), cfg.lr, cfg.adam)
        self.step = 0

    def update(self, batch: Batch, stats: bool = False) -> dict[str, torch.Tensor]:
        pred = torch.tanh(self.policy(batch.obs))
        loss = bc_loss(pred, batch.act)
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        self.step += 1
        info = {"bc_loss": loss.detach()}
        if stats:
            info["abs_error_mean"] = (pred.detach() - batch.act).abs().mean()
        return info

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.policy(obs))

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"policy": self.policy}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"policy": self.opt}

    def state_json(self) -> dict:
        return {"step": self.step, "reward_scale": self.reward_scale}

    def load_state_json(self, d: dict) -> None:
        self.step = int(d["step"])
        self.reward_scale = float(d["reward_scale"])

"""Implicit Q-Learning (Kostrikov, Nair & Levine, ICLR 2022): its losses, and an agent wiring them.

Reference implementation: ikostrikov/implicit_q_learning (`learner.py`, `critic.py`,
`actor.py`), locomotion configuration (`configs/mujoco_config.py`). One update, in the
reference's order:

1. V: expectile regression toward the min of the twin *target* critics,
   L_V = E[ |tau - 1(u < 0)| u^2 ],  u = min_i Q_target_i(s, a) - V(s).
2. actor: advantage-weighted regression with the V just updated,
   L_pi = -E[ min(exp(beta (min_i Q_target_i(s, a) - V(s))), 100) log pi(a | s) ].
3. Q: toward r + gamma (1 - terminal) V(s') with the V just updated (no target V),
   L_Q = E[ sum_i (Q_i(s, a) - y)^2 ].
4. Polyak: Q_target <- (1 - tau_p) Q_target + tau_p Q.

The actor's and the critic's losses share no parameter and neither reads the other's
result (the actor uses the *target* critic), so steps 2 and 3 run as one backward pass
through disjoint parameters: the same gradients as two passes, less overhead. The
target critic's Q(s, a) is computed once and used by steps 1 and 2 (it does not change
in between).

Rewards are scaled as the reference does for locomotion, r * 1000 / (max trajectory
return - min trajectory return), with the scale of the offline dataset kept for
fine-tuning (`reward_scaling` offers the same range without jammed episodes, or 1).
A truncated episode bootstraps (mask 1); a terminated one does not.

Actor learning rate: cosine decay to 0 over the offline steps (optax's
cosine_decay_schedule: lr_k = lr_0 (1 + cos(pi min(k, K) / K)) / 2, not periodic), the
critics' constant. Fine-tuning replaces the schedule with a fresh constant one (never a
continued periodic cosine: CORL's bug, LR 0 when fine-tuning starts). The schedule is
the only writer of the actor LR, and an LR changed behind its back is an error (never
a scheduler silently overwriting a manual LR: d3rlpy's bug).
"""

from __future__ import annotations

import copy
import math
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch

from .configs import validate
from .networks import GaussianActor, TwinCritic, ValueNet
from .normalization import Normalizer


@dataclass(frozen=True)
class IQLConfig:
    """IQL hyperparameters (the reference's locomotion values) and its training loop."""

    actor_lr: float = 3e-4  # Adam; cosine-decayed to 0 over `steps` offline, constant when fine-tuning
    value_lr: float = 3e-4  # Adam, constant
    critic_lr: float = 3e-4  # Adam, constant
    hidden: tuple[int, ...] = (256, 256)  # ReLU hidden layers of actor, V and both Qs
    discount: float = 0.99  # gamma (per 0.1 s agent step)
    expectile: float = 0.7  # tau of the V expectile regression (antmaze 0.9)
    beta: float = 3.0  # inverse temperature of the advantage weights (antmaze 10)
    adv_weight_clip: float = 100.0  # advantage weights exp(beta A) are clipped at this
    polyak: float = 0.005  # target critic <- (1 - polyak) target + polyak critic, every update
    batch_size: int = 256  # transitions per update, sampled uniformly with replacement
    # Offline updates, also the cosine horizon. The reference's 1M updates of 256 on ~1M
    # D4RL transitions are ~256 passes; 50k updates give ~280 passes over the paper's
    # ~45k transitions. Too long hurts here: on the paper-scale sand and wood-blocks data no
    # longer count (20k, 50k, 100k) beat 10k on evaluation beds, and 50k and 100k were worse
    # (docs/learning.md, "How many offline updates?"), so the paper preset runs 10k.
    steps: int = 50_000
    actor_schedule: Literal["cosine", "constant"] = "cosine"  # offline actor LR schedule
    # 1000 / return range (the reference), the same over the trajectories that did not jam
    # (one jammed demo's penalty sets the reference's range: `dataset_reward_scale`), or 1.
    reward_scaling: Literal["trajectory_range", "unjammed_range", "none"] = "trajectory_range"
    # How s carries the encoders' latents: "data" standardises z_t and z_demo with the training
    # data's statistics like the context; "prior" leaves them on their prior's unit scale. On one
    # terrain z_demo varies only with the random subset of demos it is drawn from (std 0.01-0.16
    # per dimension against 0.2-0.6 across terrains), so "data" blows that noise up to unit
    # variance: a code that names each training episode (docs/learning.md, "z_demo on one terrain").
    latent_scaling: Literal["data", "prior"] = "data"
    adam: Literal["fused", "foreach", "for-loop"] = "fused"  # torch.optim.Adam implementation (same math)
    # torch.compile the update (same math, fused kernels): ~15% more updates/s in bench_train,
    # after 10-90 s of compilation; needs a C++ compiler at run time.
    compile: bool = False
    seed: int = 0  # network initialisation and batch sampling
    log_every: int = 1000  # updates between CSV rows
    # Updates between checkpoints (0: only at the end). 1000: at the 25-220 updates/s of a CPU
    # host (docs/learning.md) a kill loses under a minute of a CLI-length run (the default 50k
    # updates: 4-33 min), while a ~5 MB checkpoint costs tens of ms (<1% of the time; the newest
    # two are kept). The cadence never changes the weights (the sampler RNG is checkpointed).
    checkpoint_every: int = 1000

    def __post_init__(self) -> None:
        object.__setattr__(self, "hidden", tuple(int(h) for h in self.hidden))
        validate(self, {
            "actor_lr": (self.actor_lr > 0, "> 0"),
            "value_lr": (self.value_lr > 0, "> 0"),
            "critic_lr": (self.critic_lr > 0, "> 0"),
            "hidden": (len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden), "one or more sizes >= 1"),
            "discount": (0 <= self.discount < 1, "[0, 1)"),
            "expectile": (0 < self.expectile < 1, "(0, 1); 0.5 is plain regression"),
            "beta": (self.beta >= 0, ">= 0"),
            "adv_weight_clip": (self.adv_weight_clip > 0, "> 0"),
            "polyak": (0 < self.polyak <= 1, "(0, 1]"),
            "batch_size": (self.batch_size >= 1, ">= 1"),
            "steps": (self.steps >= 0, ">= 0"),
            "actor_schedule": (self.actor_schedule in ("cosine", "constant"), "'cosine' or 'constant'"),
            "reward_scaling": (self.reward_scaling in REWARD_SCALINGS, " or ".join(map(repr, REWARD_SCALINGS))),
            "latent_scaling": (self.latent_scaling in ("data", "prior"), "'data' or 'prior'"),
            "adam": (self.adam in ("fused", "foreach", "for-loop"), "'fused', 'foreach' or 'for-loop'"),
            "compile": (isinstance(self.compile, bool), "True or False"),
            "seed": (self.seed >= 0, ">= 0"),
            "log_every": (self.log_every >= 1, ">= 1"),
            "checkpoint_every": (self.checkpoint_every >= 0, ">= 0 (0: only at the end)"),
        })


class Batch(NamedTuple):
    """Normalised transitions: obs, next_obs (B, D); act (B, 8); rew, mask (B,)."""

    obs: torch.Tensor
    act: torch.Tensor
    rew: torch.Tensor  # scaled reward
    mask: torch.Tensor  # 1 - terminal
    next_obs: torch.Tensor


# --- the losses (pure functions of tensors; leading ensemble axes broadcast) -------------

def expectile_weight(u: torch.Tensor, expectile: float) -> torch.Tensor:
    """|tau - 1(u < 0)|: tau where u >= 0, 1 - tau where u < 0."""
    return torch.where(u < 0, 1.0 - expectile, expectile)


def expectile_loss(u: torch.Tensor, expectile: float) -> torch.Tensor:
    """Asymmetric squared loss of residuals u (..., B), mean over the batch axis."""
    return (expectile_weight(u, expectile) * u.square()).mean(-1)


def value_loss(v: torch.Tensor, q_target: torch.Tensor, expectile: float) -> torch.Tensor:
    """L_V: expectile regression of V(s) toward min_i Q_target_i(s, a) (both (..., B))."""
    return expectile_loss(q_target - v, expectile)


def advantage_weights(q_target: torch.Tensor, v: torch.Tensor, beta: float, clip: float) -> torch.Tensor:
    """min(exp(beta (Q - V)), clip), the AWR weights (no gradient flows through them)."""
    return torch.exp(beta * (q_target - v)).clamp(max=clip)


def actor_loss(log_prob: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """L_pi = -E[w log pi(a | s)] over the batch axis."""
    return -(weights * log_prob).mean(-1)


def q_backup(rew: torch.Tensor, mask: torch.Tensor, next_v: torch.Tensor, discount: float) -> torch.Tensor:
    """y = r + gamma * mask * V(s'), mask = 1 - terminal."""
    return rew + discount * mask * next_v


def critic_loss(q: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """L_Q = E[(Q1 - y)^2 + (Q2 - y)^2]: q (..., 2, B), target (..., B)."""
    return (q - target.unsqueeze(-2)).square().sum(-2).mean(-1)


@torch.no_grad()
def polyak_update_(target: Iterable[torch.Tensor], online: Iterable[torch.Tensor], tau: float) -> None:
    """target <- (1 - tau) target + tau online, in place."""
    for t, p in zip(target, online, strict=True):
        t.lerp_(p, tau)


def reward_scale(returns: Sequence[float]) -> float:
    """1000 / (max return - min return) over trajectories (the reference's locomotion scaling).

    1.0 when the returns do not spread (a single trajectory, or all equal).
    """
    if len(returns) == 0:
        raise ValueError("reward_scale: no trajectories.")
    spread = float(max(returns) - min(returns))
    return 1000.0 / spread if spread > 1e-8 else 1.0


REWARD_SCALINGS = ("trajectory_range", "unjammed_range", "none")


def dataset_reward_scale(episodes: Sequence, mode: str) -> float:
    """The reward scale of `IQLConfig.reward_scaling` for these episodes (`.episode_return`, `.jammed`).

    "unjammed_range" exists because a jam's horizon-long penalty dwarfs every other return:
    with the reference's rule one jammed demonstration sets the scale (sand's paper-scale data:
    1.03 with it, 12.6 without), and with it the advantage weights' effective temperature.
    Without an unjammed episode it falls back to all of them.
    """
    if mode not in REWARD_SCALINGS:
        raise ValueError(f"reward_scaling={mode!r}; valid: {', '.join(REWARD_SCALINGS)}.")
    if mode == "none":
        return 1.0
    returns = [ep.episode_return for ep in episodes]
    if mode == "unjammed_range":
        returns = [ep.episode_return for ep in episodes if not ep.jammed] or returns
    return reward_scale(returns)


# --- schedules ---------------------------------------------------------------------------

@dataclass(frozen=True)
class LRSchedule:
    """The actor LR as a function of the number of updates k made under this schedule."""

    kind: Literal["cosine", "constant"]
    base_lr: float
    total_steps: int = 0  # cosine horizon K: the LR is 0 from update K on

    def __post_init__(self) -> None:
        validate(self, {
            "kind": (self.kind in ("cosine", "constant"), "'cosine' or 'constant'"),
            "base_lr": (self.base_lr > 0, "> 0"),
            "total_steps": (self.total_steps >= 0, ">= 0"),
        })

    def lr(self, k: int) -> float:
        if self.kind == "constant":
            return self.base_lr
        if self.total_steps == 0:
            return 0.0
        return 0.5 * self.base_lr * (1.0 + math.cos(math.pi * min(k, self.total_steps) / self.total_steps))

    def to_json(self) -> dict:
        return {"kind": self.kind, "base_lr": self.base_lr, "total_steps": self.total_steps}

    @classmethod
    def from_json(cls, d: dict) -> LRSchedule:
        return cls(d["kind"], float(d["base_lr"]), int(d["total_steps"]))


def make_adam(params, lr: float, impl: str) -> torch.optim.Adam:
    """torch.optim.Adam with one of its implementations (the same update rule)."""
    kwargs = {"fused": {"fused": True}, "foreach": {"foreach": True}, "for-loop": {"foreach": False}}[impl]
    return torch.optim.Adam(params, lr=lr, **kwargs)


class ActorLRGuard(RuntimeError):
    """The actor LR was changed outside its schedule."""


class IQLAgent:
    """Actor, V, twin Q and target Q with their optimisers; `update(batch)` is one IQL step.

    Inputs are normalised observations (`obs_norm` is kept for the policy and the
    checkpoint); actions are in [-1, 1] (see `normalization`).
    """

    algo = "iql"

    def __init__(self, obs_names: Sequence[str], act_names: Sequence[str], cfg: IQLConfig,
                 obs_norm: Normalizer, reward_scale: float = 1.0):
        if tuple(obs_norm.names) != tuple(obs_names):
            raise ValueError(f"IQLAgent: obs_norm channels {obs_norm.names} differ from obs_names {tuple(obs_names)}.")
        self.cfg = cfg
        self.obs_names = tuple(obs_names)
        self.act_names = tuple(act_names)
        self.obs_norm = obs_norm
        self.reward_scale = float(reward_scale)
        obs_dim, act_dim = len(obs_names), len(act_names)
        g = torch.Generator().manual_seed(cfg.seed)
        self.actor = GaussianActor(obs_dim, act_dim, cfg.hidden, g)
        self.value = ValueNet(obs_dim, cfg.hidden, g)
        self.critic = TwinCritic(obs_dim, act_dim, cfg.hidden, g)
        self.target_critic = copy.deepcopy(self.critic).requires_grad_(False)
        self.actor_opt = make_adam(self.actor.parameters(), cfg.actor_lr, cfg.adam)
        self.value_opt = make_adam(self.value.parameters(), cfg.value_lr, cfg.adam)
        self.critic_opt = make_adam(self.critic.parameters(), cfg.critic_lr, cfg.adam)
        self.actor_schedule = LRSchedule(cfg.actor_schedule, cfg.actor_lr, cfg.steps)
        self.schedule_step = 0  # updates made under the current actor schedule
        self.step = 0  # updates made in total
        self.phase = "offline"
        self._critic_params = list(self.critic.parameters())
        self._target_params = list(self.target_critic.parameters())
        self._set_actor_lr(self.actor_schedule.lr(0))
        self._update = torch.compile(self._update_eager) if cfg.compile else self._update_eager

    # -- learning rates ---------------------------------------------------------------

    @property
    def actor_lr(self) -> float:
        return float(self.actor_opt.param_groups[0]["lr"])

    def _set_actor_lr(self, lr: float) -> None:
        for group in self.actor_opt.param_groups:
            group["lr"] = lr
        self._last_actor_lr = lr

    def start_finetuning(self, actor_lr: float | None = None) -> None:
        """Switch to online fine-tuning: a fresh constant actor LR (default: the configured actor_lr)."""
        self.actor_schedule = LRSchedule("constant", self.cfg.actor_lr if actor_lr is None else float(actor_lr))
        self.schedule_step = 0
        self.phase = "finetune"
        self._set_actor_lr(self.actor_schedule.lr(0))

    # -- the update -------------------------------------------------------------------

    def update(self, batch: Batch, stats: bool = False) -> dict[str, torch.Tensor]:
        """One IQL step (V, then actor and Q, then Polyak). Returns the losses (tensors) and,
        with `stats`, the batch means logged in training curves."""
        if self.actor_lr != self._last_actor_lr:
            raise ActorLRGuard(f"The actor LR is {self.actor_lr}, but its schedule last set {self._last_actor_lr}: "
                               "change it through IQLAgent.start_finetuning(actor_lr=...), not the optimiser.")
        info = self._update(batch, stats)
        if stats:  # outside the compiled update: a Python float read there would be a guard that changes every step
            info["actor_lr"] = torch.tensor(self.actor_lr)
        self.step += 1
        self.schedule_step += 1
        self._set_actor_lr(self.actor_schedule.lr(self.schedule_step))
        return info

    def _update_eager(self, batch: Batch, stats: bool) -> dict[str, torch.Tensor]:
        cfg = self.cfg
        with torch.no_grad():
            q_target = self.target_critic(batch.obs, batch.act).min(-2).values
        # 1. V toward the target critics.
        v = self.value(batch.obs)
        loss_v = value_loss(v, q_target, cfg.expectile)
        self.value_opt.zero_grad()
        loss_v.backward()
        self.value_opt.step()
        # 2 + 3. actor and Q, both with the V just updated (one backward, disjoint parameters).
        with torch.no_grad():
            n = batch.obs.shape[0]
            v_new = self.value(torch.cat([batch.obs, batch.next_obs]))
            v_s, v_next = v_new[:n], v_new[n:]
            weights = advantage_weights(q_target, v_s, cfg.beta, cfg.adv_weight_clip)
            y = q_backup(batch.rew, batch.mask, v_next, cfg.discount)
        loss_pi = actor_loss(self.actor.log_prob(batch.obs, batch.act), weights)
        q = self.critic(batch.obs, batch.act)
        loss_q = critic_loss(q, y)
        self.actor_opt.zero_grad()
        self.critic_opt.zero_grad()
        (loss_pi + loss_q).backward()
        self.actor_opt.step()
        self.critic_opt.step()
        # 4. target critic.
        polyak_update_(self._target_params, self._critic_params, cfg.polyak)
        info = {"value_loss": loss_v.detach(), "actor_loss": loss_pi.detach(), "critic_loss": loss_q.detach()}
        if stats:
            adv = q_target - v_s
            info.update({
                "v_mean": v.detach().mean(), "q1_mean": q[0].detach().mean(), "q2_mean": q[1].detach().mean(),
                "q_target_mean": q_target.mean(), "backup_mean": y.mean(),
                "adv_mean": adv.mean(), "adv_std": adv.std(),
                "weight_mean": weights.mean(), "weight_max": weights.max(),
                "weight_clipped_frac": (weights >= cfg.adv_weight_clip).float().mean(),
                "log_std_mean": self.actor.clipped_log_std().detach().mean(),
            })
        return info

    # -- acting -----------------------------------------------------------------------

    @torch.no_grad()
    def act(self, obs: torch.Tensor) -> torch.Tensor:
        """The actor's mean for normalised observations (B, D) -> (B, 8) in [-1, 1]."""
        return self.actor.mean(obs)

    # -- checkpoint contents ----------------------------------------------------------

    def modules(self) -> dict[str, torch.nn.Module]:
        return {"actor": self.actor, "value": self.value, "critic": self.critic, "target_critic": self.target_critic}

    def optimizers(self) -> dict[str, torch.optim.Optimizer]:
        return {"actor": self.actor_opt, "value": self.value_opt, "critic": self.critic_opt}

    def state_json(self) -> dict:
        return {"step": self.step, "schedule_step": self.schedule_step, "phase": self.phase,
                "actor_schedule": self.actor_schedule.to_json(), "reward_scale": self.reward_scale}

    def load_state_json(self, d: dict) -> None:
        self.step = int(d["step"])
        self.schedule_step = int(d["schedule_step"])
        self.phase = d["phase"]
        self.actor_schedule = LRSchedule.from_json(d["actor_schedule"])
        self.reward_scale = float(d["reward_scale"])
        self._set_actor_lr(self.actor_schedule.lr(self.schedule_step))

"""The networks every learner shares: MLPs, a fused twin critic, a value net, a Gaussian actor.

Reference: ikostrikov/implicit_q_learning (`common.py`, `value_net.py`, `policy.py`).
As there, every dense layer has an orthogonal weight with gain sqrt(2) (the output
layers too) and a zero bias; hidden activations are ReLU.

Ensembles (the twin critic, or several independent agents trained in one update) keep
their members' weights stacked in one tensor per layer, shape (members, in, out), so a
layer of all members is one batched matmul (`torch.baddbmm`) instead of one matmul per
member. Member i of a `StackedMLP` computes exactly what an `MLP` with member i's
weights computes.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn

LOG_STD_MIN = -5.0  # the reference's actor (learner.py passes log_std_min=-5)
LOG_STD_MAX = 2.0
_GAIN = math.sqrt(2.0)  # common.default_init


def _orthogonal(out_features: int, in_features: int, generator: torch.Generator | None) -> torch.Tensor:
    """An (out, in) orthogonal matrix with gain sqrt(2) (common.default_init), from `generator`."""
    return nn.init.orthogonal_(torch.empty(out_features, in_features), gain=_GAIN, generator=generator)


class MLP(nn.Module):
    """Dense layers `in -> hidden... -> out` with ReLU between them (none after the last)."""

    def __init__(self, in_dim: int, hidden: Sequence[int], out_dim: int,
                 generator: torch.Generator | None = None):
        super().__init__()
        dims = [in_dim, *hidden, out_dim]
        self.layers = nn.ModuleList()
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            layer = nn.Linear(d_in, d_out)
            with torch.no_grad():
                layer.weight.copy_(_orthogonal(d_out, d_in, generator))
                layer.bias.zero_()
            self.layers.append(layer)

    @property
    def dims(self) -> list[int]:
        return [self.layers[0].in_features] + [layer.out_features for layer in self.layers]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.layers[:-1]:
            x = torch.relu(layer(x))
        return self.layers[-1](x)


class StackedMLP(nn.Module):
    """`members` independent MLPs evaluated together: (members, B, in) -> (members, B, out).

    An input of shape (B, in) is shared by all members (the first layer then is one
    matmul against the members' weights side by side).
    """

    def __init__(self, members: int, in_dim: int, hidden: Sequence[int], out_dim: int,
                 generator: torch.Generator | None = None):
        super().__init__()
        if members < 1:
            raise ValueError(f"members={members} is invalid: expected >= 1.")
        self.members = members
        dims = [in_dim, *hidden, out_dim]
        self.dims = dims
        self.weights = nn.ParameterList()
        self.biases = nn.ParameterList()
        for d_in, d_out in zip(dims[:-1], dims[1:], strict=True):
            w = torch.stack([_orthogonal(d_out, d_in, generator).T for _ in range(members)])
            self.weights.append(nn.Parameter(w))  # (members, in, out)
            self.biases.append(nn.Parameter(torch.zeros(members, 1, d_out)))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        n = self.members
        w0, b0 = self.weights[0], self.biases[0]
        if x.dim() == 2:
            # Shared input: (B, in) @ (in, members*out) is one matmul for all members.
            d_out = w0.shape[-1]
            h = x @ w0.permute(1, 0, 2).reshape(w0.shape[1], n * d_out)
            x = h.view(x.shape[0], n, d_out).transpose(0, 1) + b0
        else:
            x = torch.baddbmm(b0, x, w0)
        for w, b in zip(self.weights[1:], self.biases[1:], strict=True):
            x = torch.baddbmm(b, torch.relu(x), w)
        return x

    def member(self, i: int) -> MLP:
        """Member i as a plain `MLP` (a copy), e.g. to check the stacked math."""
        mlp = MLP(self.dims[0], self.dims[1:-1], self.dims[-1])
        with torch.no_grad():
            for layer, w, b in zip(mlp.layers, self.weights, self.biases, strict=True):
                layer.weight.copy_(w[i].T)
                layer.bias.copy_(b[i, 0])
        return mlp


class TwinCritic(nn.Module):
    """Q1, Q2 of (s, a) in one stacked MLP: returns (2, B). Reference: value_net.DoubleCritic."""

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 generator: torch.Generator | None = None):
        super().__init__()
        self.net = StackedMLP(2, obs_dim + act_dim, hidden, 1, generator)

    def forward(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        return self.net(torch.cat([obs, act], dim=-1)).squeeze(-1)


class ValueNet(nn.Module):
    """V(s): (B, obs) -> (B,). Reference: value_net.ValueCritic."""

    def __init__(self, obs_dim: int, hidden: Sequence[int] = (256, 256),
                 generator: torch.Generator | None = None):
        super().__init__()
        self.net = MLP(obs_dim, hidden, 1, generator)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


class GaussianActor(nn.Module):
    """pi(a|s) = N(tanh(MLP(s)), exp(log_std)^2), log_std state-independent.

    As the reference's `NormalTanhPolicy(state_dependent_std=False,
    tanh_squash_distribution=False)`: the tanh is on the mean, not a squashed
    distribution, so log-probabilities of dataset actions need no Jacobian. log_std
    starts at 0 and is clipped to [LOG_STD_MIN, LOG_STD_MAX] where it is used.
    Evaluation uses the mean.
    """

    def __init__(self, obs_dim: int, act_dim: int, hidden: Sequence[int] = (256, 256),
                 generator: torch.Generator | None = None):
        super().__init__()
        self.net = MLP(obs_dim, hidden, act_dim, generator)
        self.log_std = nn.Parameter(torch.zeros(act_dim))

    def mean(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.tanh(self.net(obs))

    def clipped_log_std(self) -> torch.Tensor:
        return self.log_std.clamp(LOG_STD_MIN, LOG_STD_MAX)

    def log_prob(self, obs: torch.Tensor, act: torch.Tensor) -> torch.Tensor:
        """log pi(act | obs), summed over action dimensions: (B,)."""
        log_std = self.clipped_log_std()
        z = (act - self.mean(obs)) * torch.exp(-log_std)
        return (-0.5 * z.square() - log_std).sum(-1) - 0.5 * math.log(2 * math.pi) * act.shape[-1]

    def sample(self, obs: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        mean = self.mean(obs)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        return mean + noise * torch.exp(self.clipped_log_std())

    forward = mean

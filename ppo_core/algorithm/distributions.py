"""Factorised policies for MultiDiscrete and MultiBinary actions: one categorical / Bernoulli per component.

The joint log-probability of an action is the sum of its components' (they are independent given the
observation), and so is the entropy, as SB3's MultiCategoricalDistribution / BernoulliDistribution define
them. The actors have the interface of ``networks.GaussianActor`` / ``CategoricalActor`` (forward, sampling
from noise drawn before the rollout, deterministic action, log-prob + entropy), so rollouts, evaluation,
replays and ONNX export run them unchanged. Their heads are not hand-derived: the fused engine refuses them
by type (naming the class) and ``engine=auto`` trains them on autograd.

Rollout noise is Gumbel (rollout.draw_noise with a categorical policy's noise): per choice for a
MultiDiscrete (argmax of logits + Gumbel is an exact categorical sample per component), two per MultiBinary
bit (a bit is the choice between logit 0 and its logit). tests/test_custom_envs.py checks the maths
against torch.distributions.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import nn
from torch.nn import functional as F


def categorical_log_prob(logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log softmax(logits)[actions] -> shape [batch]."""
    log_p = torch.log_softmax(logits, dim=-1)
    return log_p.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)


def categorical_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy of each row's categorical distribution -> shape [batch]."""
    log_p = torch.log_softmax(logits, dim=-1)
    return -(log_p.exp() * log_p).sum(-1)


class MultiCategoricalActor(nn.Module):
    """A MultiDiscrete policy: ``net`` (networks.mlp) outputs every component's logits side by side (sizes = nvec)."""

    discrete = False

    def __init__(self, net: nn.Module, sizes: Sequence[int]) -> None:
        super().__init__()
        self.sizes = [int(n) for n in sizes]
        self.net = net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """All logits, [batch, sum(sizes)]."""
        return self.net(obs)

    def _split(self, values: torch.Tensor) -> tuple[torch.Tensor, ...]:
        return torch.split(values, self.sizes, dim=-1)

    def actions_from_noise(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Per component argmax(logits + Gumbel noise drawn beforehand) -> [batch, components]."""
        return torch.stack([part.argmax(-1) for part in self._split(self(obs) + noise)], dim=-1)

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        parts = self._split(self(obs))
        actions = torch.stack([torch.multinomial(torch.softmax(p, dim=-1), 1, generator=generator).squeeze(-1)
                               for p in parts], dim=-1)
        return actions, self._log_prob(parts, actions)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return torch.stack([part.argmax(-1) for part in self._split(self(obs))], dim=-1)

    def _log_prob(self, parts: tuple[torch.Tensor, ...], actions: torch.Tensor) -> torch.Tensor:
        return torch.stack([categorical_log_prob(p, actions[..., j]) for j, p in enumerate(parts)], -1).sum(-1)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Summed log-probs [batch] and the mean over the batch of the summed entropies (a scalar)."""
        parts = self._split(self(obs))
        entropy = torch.stack([categorical_entropy(p) for p in parts], -1).sum(-1).mean()
        return self._log_prob(parts, actions), entropy

    def action_std(self) -> float:
        return math.nan


class BernoulliActor(nn.Module):
    """A MultiBinary policy: ``net`` outputs one logit per bit, P(bit = 1) = sigmoid(logit)."""

    discrete = False

    def __init__(self, net: nn.Module, bits: int) -> None:
        super().__init__()
        self.bits = int(bits)
        self.net = net

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The logits, [batch, bits]."""
        return self.net(obs)

    def actions_from_noise(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """bit = argmax(0 + g0, logit + g1) with two Gumbel draws per bit -> [batch, bits] of 0/1."""
        return (self(obs) + noise[..., self.bits:] > noise[..., :self.bits]).to(torch.int64)

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self(obs)
        actions = torch.bernoulli(torch.sigmoid(logits), generator=generator)
        return actions.to(torch.int64), bernoulli_log_prob(logits, actions)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return (self(obs) > 0).to(torch.int64)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self(obs)
        return bernoulli_log_prob(logits, actions), bernoulli_entropy(logits).sum(-1).mean()

    def action_std(self) -> float:
        return math.nan


def bernoulli_log_prob(logits: torch.Tensor, bits: torch.Tensor) -> torch.Tensor:
    """log P(bits) summed over the bits -> [batch]: -BCE-with-logits, the numerically stable form."""
    return -F.binary_cross_entropy_with_logits(logits, bits.to(logits.dtype), reduction="none").sum(-1)


def bernoulli_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Each bit's entropy: p softplus(-l) + (1 - p) softplus(l) (= -p log p - (1-p) log(1-p))."""
    p = torch.sigmoid(logits)
    return p * F.softplus(-logits) + (1.0 - p) * F.softplus(logits)

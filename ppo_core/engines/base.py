"""The engine interface: a minibatch in, gradients in the parameters' .grad, one Adam step."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import nn

if TYPE_CHECKING:
    from ppo_core.networks import FlatAdam
    from ppo_core.ppo import LossSettings


@dataclass(frozen=True, slots=True)
class Minibatch:
    """Rows of a rollout batch for one gradient step. The actor's loss reads obs, actions, old_log_probs and
    advantages; the critic's obs, returns and old_values. Columns of a network not trained here are None."""

    obs: torch.Tensor  # [B, obs_dim]
    actions: torch.Tensor | None = None  # [B, action_dim] raw actions, or [B] int64
    old_log_probs: torch.Tensor | None = None  # [B] under the rollout's policy
    advantages: torch.Tensor | None = None  # [B], normalised if norm_adv
    returns: torch.Tensor | None = None  # [B] value targets
    old_values: torch.Tensor | None = None  # [B] the critic's estimates at rollout time

    def columns(self) -> tuple[torch.Tensor | None, ...]:
        return (self.obs, self.actions, self.old_log_probs, self.advantages, self.returns, self.old_values)

    def shuffled(self, order: torch.Tensor, size: int) -> list[Minibatch]:
        """These rows permuted by ``order`` and cut into minibatches of ``size`` rows: one gather per column,
        then contiguous slices (views)."""
        parts = [None if t is None else _rows(t, order).split(size) for t in self.columns()]
        count = len(parts[0])
        return [Minibatch(*(None if p is None else p[i] for p in parts)) for i in range(count)]


def _rows(t: torch.Tensor, order: torch.Tensor) -> torch.Tensor:
    """``t[order]``. Frames [B, C, H, W] are gathered as [B, C*H*W] rows by index_select: ten times faster than
    advanced indexing over four dimensions (0.023 s against 0.24 s per epoch for the atari preset's rollout)."""
    if t.dim() <= 2:
        return t[order]
    return t.reshape(t.shape[0], -1).index_select(0, order).view(-1, *t.shape[1:])


@dataclass(frozen=True, slots=True)
class MinibatchLosses:
    """What one gradient computation reports: detached 0-d losses (0 for a network not trained here) and the
    log-ratios new/old of the actor's log-probs, taken before the step (None without the actor)."""

    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor
    log_ratio: torch.Tensor | None


class Engine(ABC):
    """Gradients of the PPO loss of a minibatch for the networks given (actor, critic, or one of them when a
    second process trains the other), written into their .grad, and the Adam step over them.

    ``optimizer`` is the FlatAdam (or its part, parallel.py) over exactly these networks' parameters.
    """

    name: ClassVar[str]

    def __init__(self, actor: nn.Module | None, critic: nn.Module | None, optimizer: FlatAdam) -> None:
        self.actor, self.critic, self.optimizer = actor, critic, optimizer

    @abstractmethod
    def gradients(self, mb: Minibatch, settings: LossSettings) -> MinibatchLosses:
        """Overwrite the networks' .grad with the gradient of the minibatch's loss
        (policy loss + vf_coef * value loss - ent_coef * entropy)."""

    @abstractmethod
    def clip_grad_norm(self, max_norm: float,
                       combine: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
        """Scale the gradient to global L2 norm <= max_norm; ``combine`` makes this side's norm the global one
        when another process holds the other network's gradient."""

    def step(self, mb: Minibatch, settings: LossSettings,
             combine: Callable[[torch.Tensor], torch.Tensor] | None = None) -> MinibatchLosses:
        """One gradient step: gradients, clipping (max_grad_norm), Adam."""
        losses = self.gradients(mb, settings)
        if settings.max_grad_norm is not None:
            self.clip_grad_norm(settings.max_grad_norm, combine)
        self.optimizer.step()
        return losses

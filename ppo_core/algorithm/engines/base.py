"""The engine interface: a minibatch in, gradients in the parameters' .grad, one Adam step."""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import torch
from torch import nn

from ppo_core.algorithm.loss import Minibatch

if TYPE_CHECKING:
    from ppo_core.algorithm.loss import LossSettings
    from ppo_core.algorithm.networks import FlatAdam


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

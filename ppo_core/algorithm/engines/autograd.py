"""The reference engine: the PPO loss written as ordinary torch expressions on the modules' own forward,
differentiated by ``loss.backward()``, clipped by ``torch.nn.utils.clip_grad_norm_``. Any network runs.

The loss functions here are the definitions the fused engine is tested against (tests/test_engines.py).
"""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import nn

from ppo_core.algorithm.engines.base import Engine, Minibatch, MinibatchLosses

if TYPE_CHECKING:
    from ppo_core.algorithm.networks import FlatAdam
    from ppo_core.algorithm.ppo import LossSettings


def clipped_surrogate_loss(log_ratio: torch.Tensor, advantages: torch.Tensor,
                           clip_coef: float) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's clipped policy loss -mean(min(r A, clip(r, 1-eps, 1+eps) A)) and the ratio r.

    Once the ratio has left the clip range on the side the advantage pushes towards, the clipped term is
    the minimum and is constant in the parameters, so that sample contributes no gradient.
    """
    ratio = torch.exp(log_ratio)
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip_coef, 1.0 + clip_coef) * advantages
    return -torch.minimum(unclipped, clipped).mean(), ratio


def value_loss(values: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor,
               clip_coef: float | None) -> torch.Tensor:
    """Mean squared error to the returns; with clip_coef, the pessimistic max with a clipped update."""
    err = (values - returns).square()
    if clip_coef is None:
        return err.mean()
    clipped = old_values + torch.clamp(values - old_values, -clip_coef, clip_coef)
    return torch.maximum(err, (clipped - returns).square()).mean()


def policy_terms(actor: nn.Module, mb: Minibatch, settings: LossSettings
                 ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The actor's part of the loss: clipped surrogate, mean entropy and the log-ratios."""
    log_probs, entropy = actor.log_prob_entropy(mb.obs, mb.actions)
    log_ratio = log_probs - mb.old_log_probs
    pg_loss, _ = clipped_surrogate_loss(log_ratio, mb.advantages, settings.clip_coef)
    return pg_loss, entropy, log_ratio


def value_term(critic: nn.Module, mb: Minibatch, settings: LossSettings) -> torch.Tensor:
    """The critic's part of the loss (before vf_coef)."""
    return value_loss(critic(mb.obs), mb.returns, mb.old_values, settings.clip_coef if settings.clip_vloss else None)


def minibatch_loss(actor: nn.Module, critic: nn.Module, mb: Minibatch, settings: LossSettings
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The total loss of one minibatch, its detached [policy_loss, value_loss, entropy] and log-ratios."""
    pg_loss, entropy, log_ratio = policy_terms(actor, mb, settings)
    v_loss = value_term(critic, mb, settings)
    loss = pg_loss + settings.vf_coef * v_loss - settings.ent_coef * entropy
    with torch.no_grad():
        losses = torch.stack([pg_loss, v_loss, entropy])
    return loss, losses, log_ratio.detach()


class AutogradEngine(Engine):
    """loss.backward() on the modules' own forward; torch.nn.utils.clip_grad_norm_ over their parameters."""

    name = "autograd"

    def __init__(self, actor: nn.Module | None, critic: nn.Module | None, optimizer: FlatAdam) -> None:
        super().__init__(actor, critic, optimizer)
        self._params = [p for m in (actor, critic) if m is not None for p in m.parameters()]
        self._zero = torch.zeros(())

    def gradients(self, mb: Minibatch, settings: LossSettings) -> MinibatchLosses:
        # Backward adds into .grad (views of the flat gradient, never replaced), so clear them first.
        self.optimizer.zero_grad()
        pg_loss = entropy = v_loss = self._zero
        log_ratio = None
        with torch.enable_grad():
            if self.actor is not None and self.critic is not None:
                loss, losses, log_ratio = minibatch_loss(self.actor, self.critic, mb, settings)
                pg_loss, v_loss, entropy = losses.unbind()
            elif self.actor is not None:  # only one network here: its own terms of the same loss
                pg_loss, entropy, log_ratio = policy_terms(self.actor, mb, settings)
                loss = pg_loss - settings.ent_coef * entropy
                log_ratio = log_ratio.detach()
            else:
                v_loss = value_term(self.critic, mb, settings)
                loss = settings.vf_coef * v_loss
            loss.backward()
        return MinibatchLosses(pg_loss.detach(), v_loss.detach(), entropy.detach(), log_ratio)

    def clip_grad_norm(self, max_norm: float,
                       combine: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
        if combine is not None:  # config refuses workers=2 with this engine
            raise ValueError("the autograd engine clips over both networks in one process (workers=1)")
        return torch.nn.utils.clip_grad_norm_(self._params, max_norm)

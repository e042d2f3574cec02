"""The reference engine: the PPO loss of algorithm/loss.py on the modules' own forward, differentiated by
``loss.backward()``, clipped by ``torch.nn.utils.clip_grad_norm_``. Any network runs."""

from __future__ import annotations

from collections.abc import Callable
from typing import TYPE_CHECKING

import torch
from torch import nn

from ppo_core.algorithm.engines.base import Engine, MinibatchLosses
from ppo_core.algorithm.loss import Minibatch, minibatch_loss, policy_terms, value_term

if TYPE_CHECKING:
    from ppo_core.algorithm.loss import LossSettings
    from ppo_core.algorithm.networks import FlatAdam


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

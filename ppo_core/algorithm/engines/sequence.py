"""The autograd engine for recurrent policies: a minibatch is whole env sequences, run through the recurrent
layers from their stored start state (truncated backprop through the minibatch's steps), then the usual loss.

The loss terms are autograd.py's own (policy_terms / value_term) on the heads, with the recurrent features in
place of the observations; only where the heads' input comes from differs.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ppo_core.algorithm.engines.autograd import AutogradEngine
from ppo_core.algorithm.engines.base import MinibatchLosses
from ppo_core.algorithm.loss import Minibatch, policy_terms, value_term
from ppo_core.algorithm.recurrent import critic_head, sequence_features, state_sizes


@dataclass(frozen=True, slots=True)
class SequenceMinibatch(Minibatch):
    """Rows of ``units`` whole sequences of ``length`` steps, flattened time-major ([length * units]); ``starts``
    [length, units] marks episode starts, ``state0`` [units, S] is each sequence's state before its first step."""

    starts: torch.Tensor | None = None
    state0: torch.Tensor | None = None


class SequenceEngine(AutogradEngine):
    """loss.backward() through the recurrent layers over each minibatch's sequences."""

    name = "autograd"

    def gradients(self, mb: Minibatch, settings) -> MinibatchLosses:  # noqa: ANN001 - LossSettings (a circle)
        assert isinstance(mb, SequenceMinibatch), "a recurrent policy trains on sequence minibatches"
        self.optimizer.zero_grad()
        pg_loss = entropy = v_loss = self._zero
        log_ratio = None
        steps, units = mb.starts.shape
        split = state_sizes(self.actor, self.critic)[0] if self.actor is not None else 0
        obs = mb.obs.reshape(steps, units, -1)
        with torch.enable_grad():
            loss = self._zero
            if self.actor is not None:
                features = sequence_features(self.actor, obs, mb.starts, mb.state0[:, :split])
                pg_loss, entropy, log_ratio = policy_terms(
                    self.actor.head, Minibatch(features, mb.actions, mb.old_log_probs, mb.advantages), settings)
                loss = pg_loss - settings.ent_coef * entropy
                log_ratio = log_ratio.detach()
            if self.critic is not None:
                features = sequence_features(self.critic, obs, mb.starts, mb.state0[:, split:])
                v_loss = value_term(critic_head(self.critic),
                                    Minibatch(features, returns=mb.returns, old_values=mb.old_values), settings)
                loss = loss + settings.vf_coef * v_loss
            loss.backward()
        return MinibatchLosses(pg_loss.detach(), v_loss.detach(), entropy.detach(), log_ratio)

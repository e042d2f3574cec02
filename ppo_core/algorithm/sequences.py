"""Recurrent rollouts and sequence minibatches: what a recurrent policy (algorithm/recurrent.py) adds to a rollout.

- :class:`RolloutMemory` carries each env's recurrent state from step to step and from rollout to rollout,
  zeroed where an episode starts, and logs the state before every step and the episode-start flags;
- :func:`evaluate_sequences` fills the rollout's log-probs and values in one sequence pass per network from
  the state the rollout started with (RolloutBuffer.evaluate's job for feed-forward networks);
- :class:`SequenceBatch` is the rollout batch with those flags and states, and :func:`split_minibatches`
  cuts it into minibatches of whole env sequences, never shuffled steps: with num_minibatches <= num_envs a
  minibatch is num_envs / num_minibatches whole env columns of the rollout; with more, each column is cut into
  num_minibatches / num_envs equal contiguous pieces, each starting from the state the rollout had there.
  Backprop runs through each piece (truncated at its first step).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ppo_core.algorithm.buffer import RolloutBatch, RolloutBuffer
from ppo_core.algorithm.engines.sequence import SequenceMinibatch
from ppo_core.algorithm.loss import Minibatch
from ppo_core.algorithm.recurrent import act_step, critic_head, is_recurrent, sequence_features, state_sizes


class RolloutMemory:
    """The recurrent state of a run's envs across vector steps (rows = envs)."""

    def __init__(self, actor: nn.Module, critic: nn.Module, num_steps: int, num_envs: int) -> None:
        self.actor, self.critic = actor, critic
        self.split, critic_size = state_sizes(actor, critic)
        size = self.split + critic_size
        self.state = torch.zeros(num_envs, size)  # after each env's last step (not yet zeroed at a start)
        self.starts = torch.ones(num_envs)  # 1 where the next observation begins an episode
        self.states = torch.zeros(num_steps, num_envs, size)  # the state before each step of the rollout
        self.start_flags = torch.zeros(num_steps, num_envs)

    def reset(self) -> None:
        """Fresh episodes in every env (the envs were just reset)."""
        self.state.zero_()
        self.starts.fill_(1.0)

    def act(self, t: int, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Step t's raw actions from the observations [num_envs, obs_dim] and each env's state."""
        self.states[t] = self.state
        self.start_flags[t] = self.starts
        features, _, self.state = act_step(self.actor, self.critic, obs, self.state, self.starts)
        self.starts = torch.zeros_like(self.starts)
        return self.actor.head.actions_from_noise(features, noise)

    def episodes_ended(self, dones: np.ndarray) -> None:
        """Where an episode ended with this step, the next observation begins one (its state is zeroed then)."""
        self.starts = torch.from_numpy(np.asarray(dones, dtype=np.float32))

    def final_values(self, final_obs: torch.Tensor) -> torch.Tensor:
        """V(final_obs) of an episode a time limit cut, from the critic's state after the step (bootstrap)."""
        if not is_recurrent(self.critic):
            return self.critic(final_obs)
        features, _ = self.critic.core.step(final_obs, self.state[:, self.split:], torch.zeros(len(final_obs)))
        return self.critic.head(features)


def evaluate_sequences(buffer: RolloutBuffer, memory: RolloutMemory) -> None:
    """Log-probs and values of the whole rollout (and V(next_obs)) in one sequence pass per network."""
    actor, critic, split = memory.actor, memory.critic, memory.split
    steps, envs = memory.start_flags.shape
    state0 = memory.states[0]
    with torch.inference_mode():
        features = sequence_features(actor, buffer.obs, memory.start_flags, state0[:, :split])
        actions = buffer.actions.reshape(steps * envs, *buffer.actions.shape[2:])
        buffer.log_probs.copy_(actor.head.log_prob_entropy(features, actions)[0].reshape(steps, envs))
        obs = torch.cat([buffer.obs, buffer.next_obs.unsqueeze(0)])
        starts = torch.cat([memory.start_flags, memory.starts.unsqueeze(0)])
        values = critic_head(critic)(sequence_features(critic, obs, starts, state0[:, split:])).reshape(steps + 1,
                                                                                                       envs)
        buffer.values.copy_(values[:steps])
        buffer.last_value.copy_(values[steps])


@dataclass(frozen=True)
class SequenceBatch(RolloutBatch):
    """A rollout batch (rows time-major: row t * num_envs + n) with what sequence minibatches need."""

    starts: torch.Tensor | None = None  # [B] 1 where the row's observation begins an episode
    states: torch.Tensor | None = None  # [B, S] the recurrent state before the row's step
    num_envs: int = 1

    @classmethod
    def of(cls, batch: RolloutBatch, memory: RolloutMemory) -> SequenceBatch:
        steps, envs = memory.start_flags.shape
        return cls(batch.obs, batch.actions, batch.log_probs, batch.values, batch.advantages, batch.returns,
                   memory.start_flags.reshape(-1).clone(), memory.states.reshape(steps * envs, -1).clone(), envs)


def minibatch_units(batch: RolloutBatch, num_minibatches: int) -> int:
    """What an epoch's order permutes: rows, or for a SequenceBatch its sequences (config checks they divide)."""
    if not isinstance(batch, SequenceBatch):
        return batch.size
    return max(batch.num_envs, num_minibatches)


def split_minibatches(batch: RolloutBatch, rows: Minibatch, order: torch.Tensor, num_minibatches: int
                      ) -> list[Minibatch]:
    """One epoch's minibatches: shuffled rows, or whole sequences of a SequenceBatch (module docstring)."""
    if not isinstance(batch, SequenceBatch):
        return rows.shuffled(order, batch.size // num_minibatches)
    envs, units = batch.num_envs, len(order)
    pieces = units // envs
    length = batch.size // envs // pieces
    per_minibatch = units // num_minibatches
    minibatches: list[Minibatch] = []
    for group in order.split(per_minibatch):
        piece, env = group // envs, group % envs
        steps = piece.unsqueeze(0) * length + torch.arange(length).unsqueeze(1)  # [length, units]
        index = (steps * envs + env.unsqueeze(0)).reshape(-1)
        columns = [None if t is None else t[index] for t in rows.columns()]
        minibatches.append(SequenceMinibatch(*columns, starts=batch.starts[index].reshape(length, len(group)),
                                             state0=batch.states[index[:len(group)]]))
    return minibatches


__all__ = ["RolloutMemory", "SequenceBatch", "evaluate_sequences", "minibatch_units", "split_minibatches"]

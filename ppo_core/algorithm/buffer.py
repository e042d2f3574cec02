"""Preallocated rollout storage, and its conversion into the flat batch one PPO update trains on.

All tensors are allocated once per run and written in place every vector step: a rollout allocates
nothing, and ``torch.from_numpy`` shares memory with the numpy arrays the env hands back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ppo_core.algorithm.gae import compute_gae, standardize_rewards


@dataclass(frozen=True)
class RolloutBatch:
    """One rollout, flattened to [batch] rows: what ``ppo.ppo_update`` trains on."""

    obs: torch.Tensor  # [B, obs_dim], normalised if norm_obs
    actions: torch.Tensor  # [B, action_dim] float raw (unclipped) actions, or [B] int64
    log_probs: torch.Tensor  # [B] log-prob of the raw action under the rollout policy
    values: torch.Tensor  # [B] critic estimate at rollout time
    advantages: torch.Tensor  # [B] GAE, not yet normalised
    returns: torch.Tensor  # [B] advantages + values: the value targets

    @property
    def size(self) -> int:
        return self.obs.shape[0]

    def clone(self) -> RolloutBatch:
        return RolloutBatch(*(t.clone() for t in (self.obs, self.actions, self.log_probs, self.values,
                                                   self.advantages, self.returns)))


class RolloutBuffer:
    """[num_steps, num_envs] storage of one rollout."""

    def __init__(self, num_steps: int, num_envs: int, obs_dim: int, action_dim: int, discrete: bool) -> None:
        shape = (num_steps, num_envs)
        self.obs = torch.zeros(shape + (obs_dim,))
        self.actions = torch.zeros(shape, dtype=torch.int64) if discrete else torch.zeros(shape + (action_dim,))
        # The rollout's sampling noise, drawn before it starts (rollout.draw_noise): standard normal for a
        # Gaussian policy, Gumbel per choice for a categorical one.
        self.noise = torch.zeros(shape + (action_dim,))
        self.log_probs = torch.zeros(shape)
        self.values = torch.zeros(shape)
        self.rewards = torch.zeros(shape)  # env reward (already scaled when reward_mode is scale_returns)
        self.raw_rewards = torch.zeros(shape, dtype=torch.float64)  # the env's own, for episode returns
        self.dones = torch.zeros(shape)  # 1 when the episode ended with this step (terminated or truncated)
        self.bootstrap = torch.zeros(shape)  # gamma * V(final_obs) at truncations (bootstrap_truncation)
        self.next_obs = torch.zeros(num_envs, obs_dim)  # the observations after the last step
        self.last_value = torch.zeros(num_envs)  # V(next_obs)
        self.returns = torch.zeros(shape)  # the value targets, written by batch()
        self.num_steps = num_steps

    def tensors(self) -> dict[str, torch.Tensor]:
        """Every storage tensor by name (what a second process needs to write its columns)."""
        return {name: value for name, value in vars(self).items() if isinstance(value, torch.Tensor)}

    def share_memory_(self) -> RolloutBuffer:
        """Move the storage to shared memory, so that a second process can fill some env columns."""
        for tensor in self.tensors().values():
            tensor.share_memory_()
        vars(self).pop("_views", None)
        return self

    @classmethod
    def from_tensors(cls, tensors: dict[str, torch.Tensor]) -> RolloutBuffer:
        """A buffer over existing (e.g. shared) storage tensors, as returned by :meth:`tensors`."""
        buffer = object.__new__(cls)
        vars(buffer).update(tensors)
        buffer.num_steps = tensors["obs"].shape[0]
        return buffer

    def evaluate(self, actor: nn.Module | None, critic: nn.Module | None) -> None:
        """Fill log_probs (if given the actor) and values and last_value (if given the critic) of the
        whole rollout in one batched pass each.

        The weights do not change during a rollout, so this gives what per-step evaluation would (up to
        float rounding), for a fraction of the rollout's inference cost: at each vector step only the
        actor's forward and the sampling remain. With workers=2 the two processes take one network each.
        """
        num_steps, num_envs = self.log_probs.shape
        obs = self.obs.reshape(num_steps * num_envs, -1)
        with torch.inference_mode():
            if actor is not None:
                actions = self.actions.reshape(num_steps * num_envs, *self.actions.shape[2:])
                self.log_probs.copy_(actor.log_prob_entropy(obs, actions)[0].reshape(num_steps, num_envs))
            if critic is not None:
                self.values.copy_(critic(obs).reshape(num_steps, num_envs))
                self.last_value.copy_(critic(self.next_obs))

    def store_step(self, t: int, obs: torch.Tensor, actions: torch.Tensor, columns: slice = slice(None)) -> None:
        """What the agent saw and did at step t (log-probs and values are filled in per rollout)."""
        self.obs[t, columns] = obs
        self.actions[t, columns] = actions

    def store_outcome(self, t: int, rewards: np.ndarray, dones: np.ndarray, train_rewards: np.ndarray | None = None,
                      columns: slice = slice(None)) -> None:
        """What the env answered at step t: its rewards, and the ones to train on if they were transformed.

        Written through numpy views of the tensors: one cast-and-copy each, no temporary tensors.
        """
        raw, train, done, bootstrap = self._numpy_views()
        raw[t, columns] = rewards
        train[t, columns] = rewards if train_rewards is None else train_rewards
        done[t, columns] = dones
        bootstrap[t, columns] = 0.0

    def _numpy_views(self) -> tuple[np.ndarray, ...]:
        # Made once (a .numpy() call per tensor per step costs more than the write it serves); dropped by
        # share_memory_, which moves the storage they would still point at.
        views = vars(self).get("_views")
        if views is None:
            views = self._views = tuple(t.numpy() for t in (self.raw_rewards, self.rewards, self.dones,
                                                           self.bootstrap))
        return views

    def batch(self, *, gamma: float, gae_lambda: float, standardize: bool) -> RolloutBatch:
        """Transform rewards, add truncation bootstraps, run GAE and flatten everything.

        The bootstrap is added after standardisation because V(final_obs) already lives in the scale of
        the transformed rewards the critic was trained on.
        """
        rewards = standardize_rewards(self.rewards) if standardize else self.rewards
        rewards = rewards + self.bootstrap
        advantages, returns = compute_gae(rewards, self.values, self.dones, self.last_value, gamma, gae_lambda)
        self.returns.copy_(returns)  # where a second process training the critic reads its targets
        obs_dim = self.obs.shape[-1]
        actions = self.actions.reshape(-1) if self.actions.dim() == 2 else self.actions.reshape(-1,
                                                                                                self.actions.shape[-1])
        return RolloutBatch(self.obs.reshape(-1, obs_dim).clone(), actions.clone(),
                            self.log_probs.reshape(-1).clone(), self.values.reshape(-1).clone(),
                            advantages.reshape(-1), returns.reshape(-1))

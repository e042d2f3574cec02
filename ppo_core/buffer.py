"""Preallocated rollout storage, and its conversion into the flat batch one PPO update trains on.

All tensors are allocated once per run and written in place every vector step: a rollout allocates
nothing, and ``torch.from_numpy`` shares memory with the numpy arrays the env hands back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ppo_core.gae import compute_gae, standardize_rewards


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
        self.log_probs = torch.zeros(shape)
        self.values = torch.zeros(shape)
        self.rewards = torch.zeros(shape)  # env reward (already scaled when reward_mode is scale_returns)
        self.dones = torch.zeros(shape)  # 1 when the episode ended with this step (terminated or truncated)
        self.bootstrap = torch.zeros(shape)  # gamma * V(final_obs) at truncations (bootstrap_truncation)
        self.num_steps = num_steps

    def store_step(self, t: int, obs: torch.Tensor, actions: torch.Tensor) -> None:
        """What the agent saw and did at step t (log-probs and values are filled in per rollout)."""
        self.obs[t] = obs
        self.actions[t] = actions

    def evaluate(self, actor: nn.Module, critic: nn.Module) -> None:
        """Fill log_probs and values for the whole rollout in one batched pass.

        The weights do not change during a rollout, so this gives what per-step evaluation would (up to
        float rounding), for about a third of the rollout's inference cost: at each vector step only the
        actor's forward and the sampling remain.
        """
        num_steps, num_envs = self.log_probs.shape
        obs = self.obs.reshape(num_steps * num_envs, -1)
        actions = self.actions.reshape(num_steps * num_envs, *self.actions.shape[2:])
        with torch.inference_mode():
            log_probs, _ = actor.log_prob_entropy(obs, actions)
            values = critic(obs)
        self.log_probs.copy_(log_probs.reshape(num_steps, num_envs))
        self.values.copy_(values.reshape(num_steps, num_envs))

    def store_outcome(self, t: int, rewards: np.ndarray, dones: np.ndarray) -> None:
        """What the env answered at step t."""
        self.rewards[t] = torch.from_numpy(np.asarray(rewards, dtype=np.float32))
        self.dones[t] = torch.from_numpy(np.asarray(dones, dtype=np.float32))
        self.bootstrap[t] = 0.0

    def batch(self, last_value: torch.Tensor, *, gamma: float, gae_lambda: float,
              standardize: bool) -> RolloutBatch:
        """Transform rewards, add truncation bootstraps, run GAE and flatten everything.

        The bootstrap is added after standardisation because V(final_obs) already lives in the scale of
        the transformed rewards the critic was trained on.
        """
        rewards = standardize_rewards(self.rewards) if standardize else self.rewards
        rewards = rewards + self.bootstrap
        advantages, returns = compute_gae(rewards, self.values, self.dones, last_value, gamma, gae_lambda)
        obs_dim = self.obs.shape[-1]
        actions = self.actions.reshape(-1) if self.actions.dim() == 2 else self.actions.reshape(-1,
                                                                                                self.actions.shape[-1])
        return RolloutBatch(self.obs.reshape(-1, obs_dim).clone(), actions.clone(),
                            self.log_probs.reshape(-1).clone(), self.values.reshape(-1).clone(),
                            advantages.reshape(-1), returns.reshape(-1))

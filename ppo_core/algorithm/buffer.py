"""Preallocated rollout storage, and its conversion into the flat batch one PPO update trains on.

All tensors are allocated once per run and written in place every vector step: a rollout allocates
nothing, and ``torch.from_numpy`` shares memory with the numpy arrays the env hands back.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import nn

from ppo_core.algorithm.cnn import obs_storage
from ppo_core.algorithm.gae import compute_gae, standardize_rewards

#: Frames per CNN pass when a rollout's log-probs and values are filled in (RolloutBuffer.evaluate).
FRAMES_PER_PASS = 256


@dataclass(frozen=True)
class RolloutBatch:
    """One rollout, flattened to [batch] rows: what ``ppo.ppo_update`` trains on."""

    obs: torch.Tensor  # [B, obs_dim], normalised if norm_obs; uint8 [B, C, H, W] frames for image envs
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

    def __init__(self, num_steps: int, num_envs: int, obs_dim: int, action_dim: int, discrete: bool,
                 noise_dim: int | None = None, obs_shape: tuple[int, ...] | None = None) -> None:
        """``action_dim``: numbers per stored action (a Box's components, a MultiDiscrete's components...; unused
        for Discrete, stored as one int64); ``noise_dim``: sampling noise per action (default action_dim);
        ``obs_shape``: (C, H, W) of image observations, kept as uint8 (None: flat float32 rows)."""
        shape = (num_steps, num_envs)
        self.obs = obs_storage(shape, obs_dim, obs_shape)  # frames (obs_shape) stay uint8
        self.actions = torch.zeros(shape, dtype=torch.int64) if discrete else torch.zeros(shape + (action_dim,))
        # The rollout's sampling noise, drawn before it starts (rollout.draw_noise): standard normal for a
        # Gaussian policy, Gumbel per choice for a categorical one.
        self.noise = torch.zeros(shape + (noise_dim or action_dim,))
        self.log_probs = torch.zeros(shape)
        self.values = torch.zeros(shape)
        self.rewards = torch.zeros(shape)  # env reward (already scaled when reward_mode is scale_returns)
        self.raw_rewards = torch.zeros(shape, dtype=torch.float64)  # the env's own, for episode returns
        self.dones = torch.zeros(shape)  # 1 when the episode ended with this step (terminated or truncated)
        self.life_lost = torch.zeros(shape)  # 1 where an Atari life was lost mid-game (terminal_on_life_loss)
        self.bootstrap = torch.zeros(shape)  # gamma * V(final_obs) at truncations (bootstrap_truncation)
        self.next_obs = obs_storage((num_envs,), obs_dim, obs_shape)  # the observations after the last step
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
        obs = self.obs.reshape(num_steps * num_envs, *self.obs.shape[2:])
        actions = self.actions.reshape(num_steps * num_envs, *self.actions.shape[2:])
        # Frames go through the CNN a few steps at a time: one pass over a whole rollout would hold its
        # activations as float32 at once (hundreds of MB for Atari); a flat batch keeps its one pass.
        step = num_steps if self.obs.dim() == 3 else max(1, FRAMES_PER_PASS // num_envs)
        with torch.inference_mode():
            for first in range(0, num_steps, step):
                rows = slice(first * num_envs, min(first + step, num_steps) * num_envs)
                part = obs[rows]
                if actor is not None:
                    self.log_probs.view(-1)[rows] = actor.log_prob_entropy(part, actions[rows])[0]
                if critic is not None:
                    self.values.view(-1)[rows] = critic(part)
            if critic is not None:
                self.last_value.copy_(critic(self.next_obs))

    def store_step(self, t: int, obs: torch.Tensor, actions: torch.Tensor, columns: slice = slice(None)) -> None:
        """What the agent saw and did at step t (log-probs and values are filled in per rollout)."""
        self.obs[t, columns] = obs
        self.actions[t, columns] = actions

    def store_outcome(self, t: int, rewards: np.ndarray, dones: np.ndarray, train_rewards: np.ndarray | None = None,
                      columns: slice = slice(None), life_lost: np.ndarray | None = None) -> None:
        """What the env answered at step t: its rewards, and the ones to train on if they were transformed;
        ``life_lost`` marks the envs whose Atari life ended mid-game (terminal_on_life_loss).

        Written through numpy views of the tensors: one cast-and-copy each, no temporary tensors.
        """
        raw, train, done, bootstrap, lives = self._numpy_views()
        raw[t, columns] = rewards
        train[t, columns] = rewards if train_rewards is None else train_rewards
        done[t, columns] = dones
        bootstrap[t, columns] = 0.0
        lives[t, columns] = 0.0 if life_lost is None else life_lost

    def _numpy_views(self) -> tuple[np.ndarray, ...]:
        # Made once (a .numpy() call per tensor per step costs more than the write it serves); dropped by
        # share_memory_, which moves the storage they would still point at.
        views = vars(self).get("_views")
        if views is None:
            views = self._views = tuple(t.numpy() for t in (self.raw_rewards, self.rewards, self.dones,
                                                           self.bootstrap, self.life_lost))
        return views

    def batch(self, *, gamma: float, gae_lambda: float, standardize: bool) -> RolloutBatch:
        """Transform rewards, add truncation bootstraps, run GAE and flatten everything.

        The bootstrap is added after standardisation because V(final_obs) already lives in the scale of
        the transformed rewards the critic was trained on.
        """
        rewards = standardize_rewards(self.rewards) if standardize else self.rewards
        rewards = rewards + self.bootstrap
        ends = self.dones + self.life_lost  # a life lost ends the advantage there (never on a done step)
        advantages, returns = compute_gae(rewards, self.values, ends, self.last_value, gamma, gae_lambda)
        self.returns.copy_(returns)  # where a second process training the critic reads its targets
        obs_shape = self.obs.shape[2:]
        actions = self.actions.reshape(-1) if self.actions.dim() == 2 else self.actions.reshape(-1,
                                                                                                self.actions.shape[-1])
        return RolloutBatch(self.obs.reshape(-1, *obs_shape).clone(), actions.clone(),
                            self.log_probs.reshape(-1).clone(), self.values.reshape(-1).clone(),
                            advantages.reshape(-1), returns.reshape(-1))

"""A run's envs and rollouts: the share of envs stepped in this process, the second process's share with
workers=2 (parallel.py), a recurrent policy's memory and the exploration noise, filled into one buffer per
rollout; each env's running episode return and length, so the trainer can count the episodes a rollout ended.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator

import numpy as np
import torch

from ppo_core.algorithm.buffer import RolloutBatch, RolloutBuffer
from ppo_core.algorithm.networks import GSDEActor, num_parameters
from ppo_core.algorithm.normalization import ObsNormalizer, ReturnScaler, ValueNormalizer
from ppo_core.algorithm.rollout import RolloutShard, draw_noise, hold_noise
from ppo_core.algorithm.sequences import RolloutMemory, SequenceBatch, evaluate_sequences
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.envs.factory import SpaceSpec
from ppo_core.training.parallel import SecondWorker

#: One vector step that ended episodes: its index in the rollout, its wall clock (the shard's), and each ended
#: episode's (return, length) in env order.
FinishedStep = tuple[int, float, list[tuple[float, int]]]


class RolloutCollector:
    """Fills ``buffer`` with ``config.num_steps`` vector steps per :meth:`collect`; :meth:`batch` turns it into
    what an update trains on. ``second`` is the workers=2 process while the envs are open (updates and
    evaluations use it too)."""

    def __init__(self, config: PPOConfig, spec: SpaceSpec, actor: torch.nn.Module, critic: torch.nn.Module,
                 optimizer: torch.optim.Optimizer, action_generator: torch.Generator,
                 obs_normalizer: ObsNormalizer | None, return_scaler: ReturnScaler | None,
                 value_normalizer: ValueNormalizer | None) -> None:
        self.config, self.spec, self.actor, self.critic, self.optimizer = config, spec, actor, critic, optimizer
        self.action_generator = action_generator
        self.obs_normalizer, self.return_scaler, self.value_normalizer = obs_normalizer, return_scaler, value_normalizer
        self.sde = isinstance(actor, GSDEActor)  # its noise: an exploration matrix per env, held for steps
        self.buffer = RolloutBuffer(config.num_steps, config.num_envs, spec.obs_dim, spec.action_columns,
                                    spec.discrete, actor.noise_dim if self.sde else spec.noise_dim, spec.obs_shape)
        # Envs [0, own) are stepped here; with workers=2 the rest by a second process (parallel.py).
        own = config.num_envs if config.workers == 1 else config.num_envs // 2
        self.shard = RolloutShard(config, spec, self.buffer, actor, critic, 0, own, obs_normalizer=obs_normalizer,
                                  return_scaler=return_scaler)
        self.second: SecondWorker | None = None
        # A recurrent policy's per-env state, carried across steps and rollouts, fresh with every episode.
        self.memory = (RolloutMemory(actor, critic, config.num_steps, config.num_envs)
                       if config.recurrent != "none" else None)
        self.shard.memory = self.memory
        self.episode_returns = np.zeros(config.num_envs, dtype=np.float64)
        self.episode_lengths = np.zeros(config.num_envs, dtype=np.int64)

    @property
    def is_open(self) -> bool:
        return self.shard.is_open

    def open(self, reset_seed: int) -> None:
        """Create and reset the envs from ``reset_seed``; with workers=2 start the second process, which resets
        its share of them."""
        cfg = self.config
        if cfg.workers > 1:
            self.second = SecondWorker(cfg, self.spec, self.buffer, self.optimizer, num_parameters(self.actor),
                                       self.shard.count, reset_seed, self.obs_normalizer, self.return_scaler)
            self.shard.lockstep = self.second.lockstep
        self.shard.open(reset_seed)
        if self.second is not None:
            self.second.wait_ready()
        self.episode_returns[:] = 0.0
        self.episode_lengths[:] = 0

    def close(self) -> None:
        self.shard.close()
        self.shard.lockstep = None
        if self.second is not None:
            self.second.close()
            self.second = None

    def collect(self, stop_requested: Callable[[], bool]) -> bool:
        """Step the envs num_steps times and compute the rollout's log-probs and values (one batched pass);
        False if a stop was requested (polled before every vector step), the rollout then being unusable."""
        cfg, second = self.config, self.second
        assert self.shard.is_open, "call open_envs() first"
        draw_noise(self.buffer, self.action_generator, self.spec.gumbel_noise)
        if self.sde:
            hold_noise(self.buffer.noise, cfg.sde_sample_freq)
        if second is not None:
            second.begin_collect()
        complete = self.shard.collect(stop_requested)
        if second is not None:
            complete = second.end_collect(stop=not complete) and complete
        if not complete:
            return False
        if self.memory is not None:
            evaluate_sequences(self.buffer, self.memory)
        elif second is None:
            self.buffer.evaluate(self.actor, self.critic)
        else:
            second.begin_values()
            self.buffer.evaluate(self.actor, None)
            second.end_values()
        return True

    def finished_episodes(self) -> Iterator[FinishedStep]:
        """The collected rollout's ended episodes, step by step in env order (so they do not depend on which
        process stepped which env); each env's running return and length move on as this is read."""
        rewards, dones = self.buffer.raw_rewards.numpy(), self.buffer.dones.numpy() > 0.5
        for t in range(self.config.num_steps):
            self.episode_returns += rewards[t]
            self.episode_lengths += 1
            if not dones[t].any():
                continue
            ended = np.flatnonzero(dones[t])  # finished episodes only (rare), not a loop over envs
            yield t, float(self.shard.step_clock[t]), [(float(self.episode_returns[i]), int(self.episode_lengths[i]))
                                                       for i in ended]
            self.episode_returns[ended] = 0.0
            self.episode_lengths[ended] = 0

    def batch(self) -> RolloutBatch | SequenceBatch:
        """The collected rollout's advantages and returns, as an update trains on them."""
        cfg = self.config
        batch = self.buffer.batch(gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                                  standardize=cfg.reward_mode == "standardize_rollout")
        if self.value_normalizer is not None:  # the update trains the critic on these targets, standardised
            self.value_normalizer.update(batch.returns, self.critic)
        return batch if self.memory is None else SequenceBatch.of(batch, self.memory)


__all__ = ["FinishedStep", "RolloutCollector"]

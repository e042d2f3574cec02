"""Generalised advantage estimation over a [num_steps, num_envs] rollout, and the rollout reward transform.

Conventions (the same as the notebook's compute_gae): ``dones[t]`` is 1 when the episode ended with the
transition of step t (terminated or truncated), so ``values[t + 1]`` belongs to a new episode and must not
be bootstrapped from. Truncations that should still count the future are handled before GAE, by adding
``gamma * V(final_obs)`` to ``rewards[t]`` (see buffer.RolloutBuffer.bootstrap).
"""

from __future__ import annotations

import torch


def compute_gae(rewards: torch.Tensor, values: torch.Tensor, dones: torch.Tensor, last_value: torch.Tensor,
                gamma: float, gae_lambda: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Advantages and returns (= advantages + values), both [num_steps, num_envs].

    ``last_value`` [num_envs] is V of the observation after the last step (0 weight where dones[-1]).
    """
    num_steps = rewards.shape[0]
    not_done = 1.0 - dones.to(rewards.dtype)
    # V(s_{t+1}): the next row of values, and last_value after the final step.
    next_values = torch.cat([values[1:], last_value.unsqueeze(0)], dim=0)
    # The deltas need no loop: one vectorised expression over the whole rollout.
    deltas = rewards + gamma * next_values * not_done - values
    decay = gamma * gae_lambda * not_done
    advantages = torch.empty_like(rewards)
    running = torch.zeros_like(last_value, dtype=rewards.dtype)
    for t in range(num_steps - 1, -1, -1):  # the recursion itself is sequential in t (vectorised over envs)
        running = deltas[t] + decay[t] * running
        advantages[t] = running
    return advantages, advantages + values


def standardize_rewards(rewards: torch.Tensor) -> torch.Tensor:
    """The notebook's per-rollout reward z-score: (r - mean) / (std + 1e-8) over all steps and envs."""
    return (rewards - rewards.mean()) / (rewards.std() + 1e-8)

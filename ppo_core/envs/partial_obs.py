"""``mask_velocity``: partially observed variants of classic tasks, as RL Zoo's ``*NoVel`` envs.

The velocity components of the observation are zeroed (sb3-contrib's MaskVelocityWrapper does the same, so
the observation space keeps its shape and a masked run compares with RL Zoo's numbers): an agent sees
positions and angles only, and must infer motion from its memory of earlier steps (``recurrent``).
Every place that makes an env for a policy (training's vector envs, evaluation, replay) goes through
:func:`maybe_masked`, reading the flag from the run's config, so a masked run is evaluated and replayed masked.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ppo_core.common.choices import VELOCITY_INDICES


class MaskVelocity(gym.ObservationWrapper):
    """Zero the observation's velocity components (``VELOCITY_INDICES`` of the env)."""

    def __init__(self, env: gym.Env, indices: tuple[int, ...]) -> None:
        super().__init__(env)
        self._mask = np.ones(env.observation_space.shape, dtype=env.observation_space.dtype)
        self._mask[list(indices)] = 0

    def observation(self, observation: Any) -> np.ndarray:
        return observation * self._mask


def maybe_masked(env: gym.Env, env_id: str, mask_velocity: bool) -> gym.Env:
    """``env`` with its velocities masked when asked (config validation refused envs it cannot mask)."""
    if not mask_velocity:
        return env
    return MaskVelocity(env, VELOCITY_INDICES[env_id])


def masks_velocity(policy_or_config: Any) -> bool:
    """Whether a policy's (or a config's) run observed its env with the velocities masked."""
    config = getattr(policy_or_config, "config", policy_or_config)
    return bool(getattr(config, "mask_velocity", False))

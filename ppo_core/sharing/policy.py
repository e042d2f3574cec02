"""A trained policy as a plain callable: observation(s) in, valid env action(s) out.

A Policy owns copies of the weights and a frozen copy of the observation statistics, so it neither
changes while training goes on nor needs the run's folder: a checkpoint file alone is enough.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppo_core.algorithm.cnn import image_batch
from ppo_core.algorithm.networks import Actor, Critic, build_networks
from ppo_core.algorithm.normalization import ObsNormalizer
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.envs.factory import SpaceSpec, check_env_supported, to_env_actions
from ppo_core.envs.names import resolve_env_id
from ppo_core.store.checkpoint import CheckpointError, load_checkpoint


class Policy:
    """Acts in ``env_id`` the way the trained actor does, with the saved observation normalisation."""

    def __init__(self, actor: Actor, critic: Critic, spec: SpaceSpec, config: PPOConfig,
                 obs_normalizer: ObsNormalizer | None = None, global_step: int = 0, seed: int = 0) -> None:
        self.actor = actor.eval()
        self.critic = critic.eval()
        self.spec = spec
        self.config = config
        self.env_id = resolve_env_id(config.env_id)[0]
        self.obs_normalizer = obs_normalizer
        self.global_step = global_step
        self._generator = torch.Generator().manual_seed(seed)  # for deterministic=False sampling only

    def _obs_tensor(self, obs: Any) -> tuple[torch.Tensor, bool]:
        if self.spec.obs_shape is not None:  # frames, preprocessed as the run's config says (ppo_core/envs/pixels.py)
            return image_batch(obs, self.spec.obs_shape, self.env_id)
        arr = np.asarray(obs, dtype=np.float64)
        single = arr.ndim == 1
        batch = arr.reshape(1, -1) if single else arr
        if batch.ndim != 2 or batch.shape[1] != self.spec.obs_dim:
            raise ValueError(f"obs has shape {arr.shape}; this policy expects ({self.spec.obs_dim},) or "
                             f"(batch, {self.spec.obs_dim}) for {self.env_id}")
        if self.obs_normalizer is not None:
            batch = self.obs_normalizer.normalize(batch)
        return torch.from_numpy(np.ascontiguousarray(batch, dtype=np.float32)), single

    def __call__(self, obs: Any, deterministic: bool = True) -> np.ndarray | int:
        """Actions for one observation (returns one action: an array, or an int for Discrete) or a batch.

        deterministic=True takes the Gaussian mean / the most likely discrete action; False samples.
        Box actions come back rescaled to and clipped within the action space's bounds.
        """
        obs_t, single = self._obs_tensor(obs)
        with torch.inference_mode():
            raw = self.actor.deterministic(obs_t) if deterministic else self.actor.sample(obs_t, self._generator)[0]
        actions = to_env_actions(raw.numpy(), self.spec)
        if single:
            return int(actions[0]) if self.spec.discrete else actions[0]
        return actions

    def value(self, obs: Any) -> np.ndarray | float:
        """The critic's estimate (in the scale of the rewards it was trained on) for one obs or a batch."""
        obs_t, single = self._obs_tensor(obs)
        with torch.inference_mode():
            values = self.critic(obs_t).numpy()
        return float(values[0]) if single else values

    @classmethod
    def from_checkpoint(cls, payload: dict[str, Any], seed: int = 0) -> Policy:
        """Build from a loaded checkpoint dict (see checkpoint.load_checkpoint)."""
        try:
            config = PPOConfig.from_dict(payload["config"], validate=False)
            spaces = payload.get("spaces")
            spec = SpaceSpec.from_dict(spaces) if spaces else check_env_supported(config.env_id)
            with torch.random.fork_rng(devices=[]):  # the throwaway initial weights must not move the caller's RNG
                actor, critic = build_networks(spec, config)
            actor.load_state_dict(payload["actor"])
            critic.load_state_dict(payload["critic"])
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            raise CheckpointError(f"checkpoint weights do not match its config: {type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
        normalizer = ObsNormalizer.from_state_dict(payload["obs_rms"]) if payload.get("obs_rms") else None
        return cls(actor, critic, spec, config, normalizer, int(payload["global_step"]), seed)


def load_policy(path: Path | str, seed: int = 0) -> Policy:
    """The policy stored in a checkpoint file (latest.pt, best.pt, final.pt); CheckpointError if unreadable."""
    return Policy.from_checkpoint(load_checkpoint(path), seed=seed)

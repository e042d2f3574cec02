"""A run's weights and the statistics that give them meaning, as one part: what a checkpoint saves, a resume
restores and a weight load replaces (and puts back if it fails half-way), and the checks that a checkpoint's
weights fit the networks they are loaded into (resume, fork, PBT's weight loads).
"""

from __future__ import annotations

import hashlib
from collections.abc import Callable
from typing import Any

import torch

from ppo_core.algorithm.normalization import ObsNormalizer, ReturnScaler, ValueNormalizer
from ppo_core.config.env_aliases import current_env_id
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import ConfigError, format_layers
from ppo_core.store.checkpoint import CheckpointError


def check_same_networks(saved: dict[str, Any], cfg: PPOConfig, env_id: str, what: str = "being resumed") -> None:
    """A resume (or a weight load) must be of the same env, resolved (``env_id``), and build the networks (and the
    observation statistics) the checkpoint holds. Checkpoints from before actor_layers/critic_layers/layer_norm
    describe them by hidden_size x num_layers."""
    if current_env_id(str(saved.get("env_id"))) != env_id:
        raise ConfigError("env_id", cfg.env_id, f"must match the checkpoint {what} ({saved.get('env_id')!r})")
    old = PPOConfig.from_dict({k: v for k, v in saved.items() if k in cfg.to_dict()}, validate=False)
    rnn = ("rnn_hidden_size", "rnn_layers", "critic_rnn") if cfg.recurrent != "none" else ()
    # the pixel fields: the frames the network was trained on (ppo_core/envs/pixels.py)
    for name in ("norm_obs", "normalize_value", "gaussian_mean", "use_sde", "activation", "layer_norm", "recurrent",
                 *rnn, "shared_encoder", "frame_skip", "resize", "grayscale", "frame_stack"):
        if getattr(old, name) != getattr(cfg, name):
            raise ConfigError(name, getattr(cfg, name), f"must match the checkpoint {what} "
                                                        f"({getattr(old, name)!r})")
    for side in ("actor", "critic"):
        before, now = getattr(old, f"{side}_hidden"), getattr(cfg, f"{side}_hidden")
        if before != now:
            explicit = getattr(cfg, f"{side}_layers") is not None or getattr(old, f"{side}_layers") is not None
            name = (f"{side}_layers" if explicit else "hidden_size" if old.hidden_size != cfg.hidden_size
                    else "num_layers")
            raise ConfigError(name, getattr(cfg, name), f"must match the checkpoint {what} (its {side} has "
                                                        f"hidden layers {format_layers(before)})")


def parameters_sha256(*modules: torch.nn.Module) -> str:
    """SHA-256 of the modules' parameter values (in ``parameters()`` order): equal iff the weights are bit-equal."""
    digest = hashlib.sha256()
    for module in modules:
        for p in module.parameters():
            digest.update(p.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()


def cloned_state(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    # clones: the parameters are views into one flat vector, and saving a view would save it all
    return {key: value.detach().clone() for key, value in state.items()}


class NetworkWeights:
    """The actor, the critic, their optimiser and the normalisers a run's networks are read through.

    ``config`` is called for the run's settings as they are now (live changes replace the trainer's config).
    """

    def __init__(self, actor: torch.nn.Module, critic: torch.nn.Module, optimizer: Any,
                 obs_normalizer: ObsNormalizer | None, return_scaler: ReturnScaler | None,
                 value_normalizer: ValueNormalizer | None, config: Callable[[], PPOConfig]) -> None:
        self.actor, self.critic, self.optimizer = actor, critic, optimizer
        self.obs_normalizer, self.return_scaler, self.value_normalizer = obs_normalizer, return_scaler, value_normalizer
        self._config = config

    def state(self) -> dict[str, Any]:
        """The weights and statistics, copied (the checkpoint keys ``actor`` ... ``value_rms``)."""
        return {"actor": cloned_state(self.actor.state_dict()), "critic": cloned_state(self.critic.state_dict()),
                "optimizer": self.optimizer.state_dict(),
                "obs_rms": self.obs_normalizer.state_dict() if self.obs_normalizer is not None else None,
                "return_rms": self.return_scaler.state_dict() if self.return_scaler is not None else None,
                "value_rms": self.value_normalizer.state_dict() if self.value_normalizer is not None else None}

    def load(self, state: dict[str, Any]) -> None:
        """Put ``state`` (a checkpoint, or what :meth:`state` returned) into the networks and statistics."""
        # load_state_dict copies into the parameters in place, so they stay views into the optimizer's flat
        # vector, which with workers=2 is shared with the second process: it trains the loaded critic too.
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.optimizer.eps = self._config().adam_eps  # this run's setting; the moments and step count carry over
        if self.obs_normalizer is not None:
            self.obs_normalizer.load_state_dict(state["obs_rms"])
        if self.return_scaler is not None and state.get("return_rms") is not None:
            self.return_scaler.load_state_dict(state["return_rms"])
        if self.value_normalizer is not None:  # normalize_value matches (check_same_networks): the donor has them
            self.value_normalizer.load_state_dict(state["value_rms"])

    def check_fits(self, payload: dict[str, Any]) -> None:
        """CheckpointError unless ``payload``'s tensors have these networks' shapes (a foreign or edited file
        can name the same settings and still hold other tensors)."""
        for side, module in (("actor", self.actor), ("critic", self.critic)):
            own = {k: tuple(v.shape) for k, v in module.state_dict().items()}
            theirs = {k: tuple(v.shape) for k, v in payload[side].items()}
            if own != theirs:
                raise CheckpointError(f"its {side} has other shapes ({theirs}) than this run's ({own})")
        if tuple(payload["optimizer"]["exp_avg"].shape) != tuple(self.optimizer.exp_avg.shape):
            raise CheckpointError("its optimizer state does not match these networks")
        if self.obs_normalizer is not None and payload.get("obs_rms") is None:
            raise CheckpointError("it has no observation statistics and this run normalises observations")

    def sha256(self) -> str:
        """The parameters' hash (``parameters_sha256``): what a ``weights_loaded`` event names."""
        return parameters_sha256(self.actor, self.critic)


__all__ = ["NetworkWeights", "check_same_networks", "cloned_state", "parameters_sha256"]

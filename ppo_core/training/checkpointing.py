"""What a run's checkpoint holds and how a run comes back from one: the payload (weights, optimiser, statistics,
counters, RNG states), latest/best/final and the history copies, a resume's restore, and the checks that a
checkpoint fits the networks it is loaded into (resume, fork, PBT's weight loads).
"""

from __future__ import annotations

import hashlib
import random
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppo_core.common.records import (
    CheckpointKind,
    CheckpointRecord,
    EvaluationRecord,
)
from ppo_core.common.version import __version__
from ppo_core.config.env_aliases import current_env_id
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import ConfigError, format_layers
from ppo_core.store.checkpoint import FORMAT, FORMAT_VERSION, CheckpointError, save_checkpoint
from ppo_core.store.history import history_path, prune_history


def check_same_networks(saved: dict[str, Any], cfg: PPOConfig, what: str = "being resumed") -> None:
    """A resume must build the networks (and the observation statistics) the checkpoint holds. Checkpoints
    from before actor_layers/critic_layers/layer_norm describe them by hidden_size x num_layers."""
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
    return {key: value.detach().clone() for key, value in state.items()}


def plain_state(value: Any) -> Any:
    """numpy's bit-generator state as plain dicts/ints (loadable with weights_only=True)."""
    if isinstance(value, dict):
        return {k: plain_state(v) for k, v in value.items()}
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


class RunCheckpoints:
    """The Trainer's checkpoints: the payload, latest/best/final and history files, and a resume's restore."""

    def checkpoint_payload(self) -> dict[str, Any]:
        """Everything needed to resume this run or replay its policy (see DESIGN.md, Checkpoints)."""
        return {
            "format": FORMAT, "format_version": FORMAT_VERSION, "library_version": __version__,
            "config": self.config.to_dict(), "spaces": self.spec.to_dict(), "engine": self.engine_choice.name,
            # clones: the parameters are views into one flat vector, and saving a view would save it all
            **self.weight_state(), "adaptive_lr": self.adaptive_lr,
            "global_step": self.global_step, "update": self.update, "episodes": self.episodes,
            "wall_time": self.wall_time(), "best_mean_return": self.best_mean_return,
            "mean_return_100": self.mean_return_100(), "recent_returns": list(self.recent_returns),
            "borrowed_returns": self.borrowed_returns, "selection": self.evaluations.selection,
            "eval_seconds": self.eval_seconds, "health": self.health.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "action_generator": self.action_generator.get_state(),
                    "shuffle_generator": self.shuffle_generator.get_state(),
                    "numpy": plain_state(self.np_rng.bit_generator.state), "python": random.getstate()},
        }

    def save(self, kind: CheckpointKind, payload: dict[str, Any] | None = None,
             evaluation: EvaluationRecord | None = None) -> Path:
        """Write run_dir/<kind>.pt (``payload``: one already taken, to write the same bytes) and tell the sinks
        (``evaluation``: of exactly these weights, see CheckpointRecord)."""
        path = save_checkpoint(self.run_dir / f"{kind}.pt", payload or self.checkpoint_payload())
        if kind == "latest":
            self._latest_update = self.update
        mean = None if self.borrowed_returns else self.mean_return_100()  # a borrowed window is not this file's
        self._emit("on_checkpoint", CheckpointRecord(kind, path, self.global_step, mean, evaluation))
        return path

    def save_history(self) -> Path:
        """Keep a copy of the policy in history/step_<N>.pt and thin the history to checkpoint_history_max.

        Not reported through ``on_checkpoint`` (the store keeps one row per run and kind): readers list the
        files with ``ppo_core.store.history.list_history``.
        """
        path = save_checkpoint(history_path(self.run_dir, self.global_step), self.checkpoint_payload())
        prune_history(self.run_dir, self.config.checkpoint_history_max)
        return path

    def _checkpoint_after_update(self, mean100: float | None) -> None:
        # deliver='best_eval': best.pt is the best periodic evaluation's weights. Chosen before latest.pt is written,
        # so a resume from it knows this choice too.
        selected = self.evaluations.improves_selection(self.global_step)
        if self.update % self.config.checkpoint_every == 0:
            self.save("latest")
        floor = self.config.best_min_return
        improved = (mean100 is not None and not self.borrowed_returns
                    and (self.best_mean_return is None or mean100 > self.best_mean_return))
        if improved and (floor is None or mean100 > floor):
            self.best_mean_return = mean100
            if not self.evaluations.delivering:
                self.save("best")
        if selected:  # best.pt of the selection just made, keeping its periodic evaluation as the file's
            self.save("best", None, self.evaluations.kept_record(self.global_step, "best"))

    def _restore(self, payload: dict[str, Any]) -> None:
        saved = payload["config"]
        # What the saved weights and statistics mean; everything else may change on resume or fork.
        if current_env_id(str(saved.get("env_id"))) != self.env_id:
            raise ConfigError("env_id", self.config.env_id,
                              f"must match the checkpoint being resumed ({saved.get('env_id')!r})")
        check_same_networks(saved, self.config)
        try:
            self.set_weight_state(payload)
            if payload.get("adaptive_lr") is not None:  # absent from checkpoints of older versions
                self.adaptive_lr = float(payload["adaptive_lr"])
            rng = payload["rng"]
            self.action_generator.set_state(rng["action_generator"])
            self.shuffle_generator.set_state(rng["shuffle_generator"])
            self.np_rng.bit_generator.state = rng["numpy"]
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            raise CheckpointError(f"cannot resume from this checkpoint: {type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
        self.global_step = int(payload["global_step"])
        self.update = int(payload["update"])
        self.episodes = int(payload["episodes"])
        self._wall_offset = float(payload["wall_time"])
        self.evaluations.offset_seconds = float(payload.get("eval_seconds") or 0.0)  # absent before evaluations
        self.health.load_state_dict(payload.get("health"))
        self.best_mean_return = payload["best_mean_return"]
        self.recent_returns.extend(float(r) for r in payload["recent_returns"])
        self.evaluations.selection = payload.get("selection")  # absent before deliver='best_eval'
        self.borrowed_returns = int(payload.get("borrowed_returns") or 0)  # absent from checkpoints of older versions
        self.resumed_from_step = self.global_step

    def weight_state(self) -> dict[str, Any]:
        """The weights and the statistics that give them meaning (observations, returns, values), copied: what a
        checkpoint saves, a resume restores and a weight load replaces (and puts back if it fails half-way)."""
        return {"actor": cloned_state(self.actor.state_dict()), "critic": cloned_state(self.critic.state_dict()),
                "optimizer": self.optimizer.state_dict(),
                "obs_rms": self.obs_normalizer.state_dict() if self.obs_normalizer is not None else None,
                "return_rms": self.return_scaler.state_dict() if self.return_scaler is not None else None,
                "value_rms": self.value_normalizer.state_dict() if self.value_normalizer is not None else None}

    def set_weight_state(self, state: dict[str, Any]) -> None:
        # load_state_dict copies into the parameters in place, so they stay views into the optimizer's flat
        # vector, which with workers=2 is shared with the second process: it trains the loaded critic too.
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.optimizer.eps = self.config.adam_eps  # this run's setting; the moments and step count carry over
        if self.obs_normalizer is not None:
            self.obs_normalizer.load_state_dict(state["obs_rms"])
        if self.return_scaler is not None and state.get("return_rms") is not None:
            self.return_scaler.load_state_dict(state["return_rms"])
        if self.value_normalizer is not None:  # normalize_value matches (check_same_networks): the donor has them
            self.value_normalizer.load_state_dict(state["value_rms"])

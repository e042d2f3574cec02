"""A run's checkpoint files: latest/best/final.pt and the history copies in its folder, each written from a
payload the trainer assembles (Trainer.checkpoint_payload says what one holds) and reported to the sinks; and
the header and RNG states every payload carries.
"""

from __future__ import annotations

import random
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppo_core.common.records import CheckpointKind, CheckpointRecord, EvaluationRecord
from ppo_core.common.version import __version__
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.envs.factory import SpaceSpec
from ppo_core.store.checkpoint import FORMAT, FORMAT_VERSION, save_checkpoint
from ppo_core.store.history import history_path, prune_history

EmitFn = Callable[..., None]


class CheckpointFiles:
    """The checkpoint files of one run folder. ``latest_update``: the update latest.pt was written at in this
    session (None before), which a collapsed run's message names."""

    def __init__(self, run_dir: Path, emit: EmitFn) -> None:
        self.run_dir = run_dir
        self._emit = emit
        self.latest_update: int | None = None

    def write(self, kind: CheckpointKind, payload: dict[str, Any], mean: float | None,
              evaluation: EvaluationRecord | None = None) -> Path:
        """Write <kind>.pt and tell the sinks (``mean``: the 100-episode mean that is this file's, None when the
        window is borrowed; ``evaluation``: of exactly these weights, see CheckpointRecord)."""
        path = save_checkpoint(self.run_dir / f"{kind}.pt", payload)
        if kind == "latest":
            self.latest_update = int(payload["update"])
        self._emit("on_checkpoint", CheckpointRecord(kind, path, int(payload["global_step"]), mean, evaluation))
        return path

    def write_history(self, payload: dict[str, Any], keep: int) -> Path:
        """A copy in history/step_<N>.pt, the history thinned to ``keep`` files. Not reported through
        ``on_checkpoint`` (the store keeps one row per run and kind): readers list the files with
        ``ppo_core.store.history.list_history``."""
        path = save_checkpoint(history_path(self.run_dir, int(payload["global_step"])), payload)
        prune_history(self.run_dir, keep)
        return path


def payload_header(config: PPOConfig, spec: SpaceSpec, engine: str) -> dict[str, Any]:
    """What every checkpoint starts with: its format, the library that wrote it, the run's settings and spaces."""
    return {"format": FORMAT, "format_version": FORMAT_VERSION, "library_version": __version__,
            "config": config.to_dict(), "spaces": spec.to_dict(), "engine": engine}


def rng_state(action_generator: torch.Generator, shuffle_generator: torch.Generator,
              np_rng: np.random.Generator) -> dict[str, Any]:
    """The run's random states (loadable with weights_only=True): a resume continues them."""
    return {"torch": torch.get_rng_state(), "action_generator": action_generator.get_state(),
            "shuffle_generator": shuffle_generator.get_state(), "numpy": plain_state(np_rng.bit_generator.state),
            "python": random.getstate()}


def plain_state(value: Any) -> Any:
    """numpy's bit-generator state as plain dicts/ints (loadable with weights_only=True)."""
    if isinstance(value, dict):
        return {k: plain_state(v) for k, v in value.items()}
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


__all__ = ["CheckpointFiles", "payload_header", "plain_state", "rng_state"]

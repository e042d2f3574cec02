"""Another run's checkpoint taken in at an update boundary (PBT's exploit), or refused with the reason while
training goes on: read, checked against this run's env and networks, and swapped in whole or not at all.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

from ppo_core.common.records import WeightLoad
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import ConfigError
from ppo_core.store.checkpoint import CheckpointError, load_checkpoint
from ppo_core.training.weights import NetworkWeights, check_same_networks

EventFn = Callable[[str, str, dict[str, Any]], None]


class WeightLoader:
    """Loads a :class:`WeightLoad` request into ``weights``; the run's own side of a load (its episode window,
    its events' step, its live changes, latest.pt) stays with the trainer (Trainer.load_weights)."""

    def __init__(self, weights: NetworkWeights, env_id: str, config: Callable[[], PPOConfig],
                 event: EventFn) -> None:
        self.weights = weights
        self.env_id = env_id
        self._config = config
        self._event = event

    def load(self, request: WeightLoad) -> dict[str, Any] | None:
        """The checkpoint's payload once its weights are in; None, after a ``load_rejected`` event (``reason``),
        for a checkpoint of another env or network shape, an unreadable or incomplete file, or workers=2 with
        normalisers: then the weights in memory are this run's own, as before the request."""
        try:
            payload = load_checkpoint(request.checkpoint)
            self._check_loadable(payload)
        except (CheckpointError, ConfigError) as exc:
            return self._rejected(request, str(exc))
        except (KeyError, TypeError, AttributeError) as exc:  # a checkpoint dict missing a piece
            return self._rejected(request, f"an incomplete checkpoint ({type(exc).__name__}: {exc})")
        before = self.weights.state()
        try:
            self.weights.load(payload)
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            self.weights.load(before)
            first_line = str(exc).splitlines()[0] if str(exc) else ""
            return self._rejected(request, f"{type(exc).__name__}: {first_line}")
        return payload

    def report(self, request: WeightLoad, payload: dict[str, Any], at_step: int) -> None:
        """The ``weights_loaded`` event: the request's data, ``request_id``, ``checkpoint_step``,
        ``checkpoint_update``, ``checkpoint_mean`` and ``weights_sha256`` of the weights now in memory."""
        step, mean = int(payload["global_step"]), payload.get("mean_return_100")
        mean_text = f"{mean:.1f}" if isinstance(mean, (int, float)) else "none yet"
        self._event("weights_loaded", f"loaded the weights of {Path(request.checkpoint).name} (its step {step:,}, "
                                      f"100-episode mean {mean_text}) at step {at_step:,}",
                    {**_request_data(request), "checkpoint_step": step, "checkpoint_update": int(payload["update"]),
                     "checkpoint_mean": mean, "weights_sha256": self.weights.sha256()})

    def _rejected(self, request: WeightLoad, reason: str) -> None:
        self._event("load_rejected", f"did not load {Path(request.checkpoint).name}: {reason}; training goes on "
                                     "with this run's own weights", {**_request_data(request), "reason": reason})
        return None

    def _check_loadable(self, payload: dict[str, Any]) -> None:
        """ConfigError / CheckpointError unless ``payload``'s weights and statistics fit this trainer."""
        cfg = self._config()
        check_same_networks(payload["config"], cfg, self.env_id, "being loaded")
        self.weights.check_fits(payload)
        if cfg.workers > 1 and (self.weights.obs_normalizer is not None or self.weights.return_scaler is not None):
            raise ConfigError("workers", cfg.workers,
                              "1 for a live weight load with norm_obs or scale_returns: the second process keeps "
                              "its own copy of those statistics, which a load cannot reach (fork instead)")


def _request_data(request: WeightLoad) -> dict[str, Any]:
    return {"checkpoint": str(request.checkpoint), **request.data, "request_id": request.request_id,
            "changes": dict(request.changes)}


__all__ = ["WeightLoader"]

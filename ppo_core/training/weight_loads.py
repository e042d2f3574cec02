"""The Trainer's weight loads: another run's checkpoint taken in at an update boundary (PBT's exploit),
    or refused with the reason while training goes on.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from ppo_core.common.records import (
    WeightLoad,
)
from ppo_core.config.env_aliases import current_env_id
from ppo_core.config.values import ConfigError
from ppo_core.store.checkpoint import CheckpointError, load_checkpoint
from ppo_core.training.checkpointing import check_same_networks, parameters_sha256


class WeightLoads:
    """The Trainer's weight loads: another run's checkpoint taken in at an update boundary (PBT's exploit),
    or refused with the reason while training goes on."""

    def _take_load(self) -> None:
        take = getattr(self.control, "take_load", None)  # optional in the Control protocol
        request = take() if take is not None else None
        if request is not None:
            self.load_weights(request)

    def load_weights(self, request: WeightLoad) -> bool:
        """Continue from another run's checkpoint, at an update boundary: actor, critic, optimiser (moments and
        step count) and the observation / return statistics come from ``request.checkpoint``; this run's
        global step, update count, episodes, RNG, best, health state and budget stay its own. Then the live
        ``request.changes`` are applied and latest.pt is written (a resume continues the loaded weights). The
        100-episode training mean restarts from the checkpoint's recent episodes, as a fork's would.

        Events: ``weights_loaded`` (data: the request's data, ``request_id``, ``checkpoint_step``,
        ``checkpoint_update``, ``checkpoint_mean``, ``weights_sha256`` of the weights now in memory) or
        ``load_rejected`` (``reason``; a checkpoint of another env or network shape, an unreadable file,
        workers=2 with normalisers), after which training goes on unchanged. Returns whether it loaded."""
        base = {"checkpoint": str(request.checkpoint), **request.data, "request_id": request.request_id,
                "changes": dict(request.changes)}
        try:
            payload = load_checkpoint(request.checkpoint)
            self._check_loadable(payload)
        except (CheckpointError, ConfigError) as exc:
            return self._load_rejected(request, base, str(exc))
        except (KeyError, TypeError, AttributeError) as exc:  # a checkpoint dict missing a piece
            return self._load_rejected(request, base, f"an incomplete checkpoint ({type(exc).__name__}: {exc})")
        before = self.weight_state()
        try:
            self.set_weight_state(payload)
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            self.set_weight_state(before)
            first_line = str(exc).splitlines()[0] if str(exc) else ""
            return self._load_rejected(request, base, f"{type(exc).__name__}: {first_line}")
        # The 100-episode mean follows the weights, as a fork's does: the donor's recent episodes replace this
        # run's, which another policy played (else a copied PBT member is ranked, and screened for "solved",
        # by its old returns until 100 new episodes have pushed them out).
        self.recent_returns.clear()
        self.recent_returns.extend(float(r) for r in payload.get("recent_returns") or [])
        self.evaluations.last_step = None  # the last evaluation no longer describes the weights in memory
        self.borrowed_returns = len(self.recent_returns)
        step, mean = int(payload["global_step"]), payload.get("mean_return_100")
        mean_text = f"{mean:.1f}" if isinstance(mean, (int, float)) else "none yet"
        self._event("weights_loaded", f"loaded the weights of {Path(request.checkpoint).name} (its step {step:,}, "
                                      f"100-episode mean {mean_text}) at step {self.global_step:,}",
                    {**base, "checkpoint_step": step, "checkpoint_update": int(payload["update"]),
                     "checkpoint_mean": mean, "weights_sha256": parameters_sha256(self.actor, self.critic)})
        self._apply_live_changes(dict(request.changes))
        self.save("latest")
        return True

    def _load_rejected(self, request: WeightLoad, base: dict[str, Any], reason: str) -> bool:
        self._event("load_rejected", f"did not load {Path(request.checkpoint).name}: {reason}; training goes on "
                                     "with this run's own weights", {**base, "reason": reason})
        return False

    def _check_loadable(self, payload: dict[str, Any]) -> None:
        """ConfigError / CheckpointError unless ``payload``'s weights and statistics fit this trainer."""
        saved = payload["config"]
        if current_env_id(str(saved.get("env_id"))) != self.env_id:
            raise ConfigError("env_id", self.config.env_id,
                              f"must match the checkpoint being loaded ({saved.get('env_id')!r})")
        check_same_networks(saved, self.config, "being loaded")
        for side, module in (("actor", self.actor), ("critic", self.critic)):
            own = {k: tuple(v.shape) for k, v in module.state_dict().items()}
            theirs = {k: tuple(v.shape) for k, v in payload[side].items()}
            if own != theirs:
                raise CheckpointError(f"its {side} has other shapes ({theirs}) than this run's ({own})")
        if tuple(payload["optimizer"]["exp_avg"].shape) != tuple(self.optimizer.exp_avg.shape):
            raise CheckpointError("its optimizer state does not match these networks")
        if self.obs_normalizer is not None and payload.get("obs_rms") is None:
            raise CheckpointError("it has no observation statistics and this run normalises observations")
        if self.config.workers > 1 and (self.obs_normalizer is not None or self.return_scaler is not None):
            raise ConfigError("workers", self.config.workers,
                              "1 for a live weight load with norm_obs or scale_returns: the second process keeps "
                              "its own copy of those statistics, which a load cannot reach (fork instead)")

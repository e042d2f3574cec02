"""Changes to a running run's hyperparameters, checked one by one the way the run will take them: a change to a
field that cannot change live, or to a value its ``hp()`` declaration refuses, is rejected alone, and the
others still apply.
"""

from __future__ import annotations

from typing import Any

from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import LIVE_FIELDS, ConfigError

Rejection = tuple[str, Any, ConfigError]  # the field and value asked for, and why not


def apply_live_changes(config: PPOConfig, changes: dict[str, Any]) -> tuple[PPOConfig, dict[str, Any],
                                                                            list[Rejection]]:
    """``config`` with each acceptable change applied in order, the accepted values (as validated), and the
    rejected changes with their reasons."""
    accepted: dict[str, Any] = {}
    rejected: list[Rejection] = []
    for name, value in changes.items():
        try:
            if name not in LIVE_FIELDS:
                raise ConfigError(name, value, "not changeable during a run; live fields: " + ", ".join(LIVE_FIELDS))
            candidate = config.replace(**{name: value}).validate()
        except ConfigError as exc:
            rejected.append((name, value, exc))
            continue
        accepted[name] = getattr(candidate, name)
        config = candidate
    return config, accepted, rejected


__all__ = ["Rejection", "apply_live_changes"]

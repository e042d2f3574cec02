"""PPO Lab's core library: configuration, PPO training, checkpoints and policies. No Streamlit here.

Public API: ``from ppo_core import PPOConfig, train, load_policy``.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from ppo_core.common.version import __version__

__all__ = ["PPOConfig", "ConfigError", "train", "load_policy", "__version__"]

if TYPE_CHECKING:
    from ppo_core.config.ppo_config import PPOConfig
    from ppo_core.config.values import ConfigError
    from ppo_core.sharing.policy import load_policy
    from ppo_core.training.trainer import train


def __getattr__(name: str) -> Any:
    # Lazy imports keep `import ppo_core` cheap (torch and gymnasium take seconds to import).
    if name in ("PPOConfig", "ConfigError"):
        from ppo_core.config import ppo_config as config

        return getattr(config, name)
    if name == "train":
        from ppo_core.training.trainer import train

        return train
    if name == "load_policy":
        from ppo_core.sharing.policy import load_policy

        return load_policy
    raise AttributeError(name)

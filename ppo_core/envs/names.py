"""What an env is called: the id a config names, mapped to the id Gymnasium knows (old ids keep working)."""

from __future__ import annotations

from ppo_core.config.ppo_config import ENV_ALIASES


def resolve_env_id(env_id: str) -> tuple[str, str | None]:
    """The id to hand Gymnasium, plus a note to show the user when an old id was mapped to a new one."""
    target = ENV_ALIASES.get(env_id)
    if target is None:
        return env_id, None
    return target, (f"env_id {env_id!r} is an old name that Gymnasium 1.x no longer registers; "
                    f"using {target!r} instead")

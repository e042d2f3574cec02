"""Where runs live: ``$PPO_LAB_HOME`` or ``./checkpoints``, shared by the CLI and the dashboard."""

from __future__ import annotations

import os
import re
from pathlib import Path

from ppo_core.untrusted import quote

HOME_ENV_VAR = "PPO_LAB_HOME"
_SAFE_NAME = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,79}$")


def lab_home() -> Path:
    """The folder holding the run store and every run's checkpoints (created if missing)."""
    home = Path(os.environ.get(HOME_ENV_VAR) or Path.cwd() / "checkpoints").expanduser().resolve()
    home.mkdir(parents=True, exist_ok=True)
    return home


def check_run_name(name: str) -> str:
    """Return ``name`` if it is safe as a folder name, else raise ValueError saying what is allowed.

    Run names end up as directories under the lab home, so no separators, no '..', nothing hidden.
    """
    if not isinstance(name, str) or not _SAFE_NAME.match(name) or ".." in name:
        raise ValueError(
            f"run name {quote(name)} is not allowed: 1-80 characters of letters, digits, '.', '_' or '-', "
            "starting with a letter or digit, and no '..'"
        )
    return name


def run_dir(home: Path, name: str) -> Path:
    """The folder of run ``name`` inside ``home``; never outside it."""
    path = (home / check_run_name(name)).resolve()
    if path.parent != home.resolve():
        raise ValueError(f"run name {quote(name)} would leave {home}")
    return path

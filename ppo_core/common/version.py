"""Which code produced a number: the library version plus, in a git checkout, the commit (and "+dirty").

Kept with every evaluation so an old score can be told from one made by today's engine.
"""

from __future__ import annotations

import functools
import subprocess
from pathlib import Path

#: The library version, declared here once: ``ppo_core.__version__`` and pyproject.toml read it.
__version__ = "0.1.0"


@functools.lru_cache(maxsize=1)
def code_version() -> str:
    """``0.1.0`` outside a git checkout, ``0.1.0+g1a2b3c4`` (``.dirty`` with uncommitted changes) inside."""
    root = Path(__file__).resolve().parents[2]
    try:
        commit = subprocess.run(["git", "-C", str(root), "rev-parse", "--short=8", "HEAD"], capture_output=True,
                                text=True, timeout=5, check=True).stdout.strip()
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5, check=True).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return __version__
    if not commit:
        return __version__
    return f"{__version__}+g{commit}{'.dirty' if dirty else ''}"

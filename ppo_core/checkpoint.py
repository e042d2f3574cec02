"""Checkpoint files: one self-contained ``.pt`` dict, written atomically, read safely.

Reading always uses ``torch.load(weights_only=True)``: a checkpoint is plain data (tensors, numbers,
strings, lists, dicts), so loading one can never run code from the file. Every way a file can be wrong
ends in one CheckpointError with a one-line message saying what is wrong with which file.
"""

from __future__ import annotations

import pickle
import re
import zipfile
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch

from ppo_core.atomic import atomic_write

FORMAT = "ppo-lab-checkpoint"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "library_version", "config", "actor", "critic", "optimizer",
                 "obs_rms", "return_rms", "global_step", "update", "episodes", "wall_time",
                 "best_mean_return", "mean_return_100", "recent_returns", "rng")


class CheckpointError(ValueError):
    """A file that is missing, truncated, corrupt or not a PPO Lab checkpoint."""


def save_checkpoint(path: Path | str, payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically: readers see the old file or the new one, never half."""
    path = Path(path)
    with atomic_write(path) as handle:
        torch.save(dict(payload), handle)
    return path


def load_checkpoint(path: Path | str) -> dict[str, Any]:
    """Read and check a checkpoint; raise CheckpointError saying what is wrong otherwise."""
    path = Path(path)
    if not path.exists():
        raise CheckpointError(f"no checkpoint at {path}")
    if not path.is_file():
        raise CheckpointError(f"{path} is not a file")
    if path.stat().st_size == 0:
        raise CheckpointError(f"{path} is empty (0 bytes): not a checkpoint")
    if not zipfile.is_zipfile(path):  # torch.save always writes a zip archive; anything else is damaged
        raise CheckpointError(f"{path} is truncated or corrupt (not a torch zip archive)")
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as exc:
        found = re.search(r"Unsupported global: GLOBAL (\S+)", str(exc))
        what = f"it contains a {found.group(1)}" if found else _first_line(exc)
        raise CheckpointError(f"{path} holds objects other than plain data and tensors; refusing to unpickle "
                              f"it ({what})") from None
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, KeyError, IndexError) as exc:
        raise CheckpointError(f"{path} is truncated or corrupt ({_first_line(exc)})") from None
    return check_payload(data, path)


def check_payload(data: Any, path: Path | str = "<checkpoint>") -> dict[str, Any]:
    """Make sure a loaded object is a PPO Lab checkpoint we can read."""
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise CheckpointError(f"{path} is not a PPO Lab checkpoint ({_describe_foreign(data)})")
    version = data.get("format_version")
    if not isinstance(version, int) or version > FORMAT_VERSION:
        raise CheckpointError(f"{path} has checkpoint format version {version!r}; this PPO Lab reads up to "
                              f"{FORMAT_VERSION} (written by ppo_core {data.get('library_version')!r})")
    missing = [key for key in REQUIRED_KEYS if key not in data]
    if missing:
        raise CheckpointError(f"{path} is an incomplete PPO Lab checkpoint: missing {', '.join(missing)}")
    return data


def _first_line(exc: BaseException) -> str:
    text = str(exc).strip()
    return f"{type(exc).__name__}: {text.splitlines()[0]}" if text else type(exc).__name__


def _describe_foreign(data: Any) -> str:
    if isinstance(data, Mapping):
        keys = list(data)[:4]
        if keys and all(isinstance(v, torch.Tensor) for v in data.values()):
            return f"it is a plain state_dict with keys {', '.join(map(str, keys))}...; " \
                   "train with PPO Lab to get a full checkpoint"
        return f"a dict without format={FORMAT!r}; keys {', '.join(map(str, keys))}"
    return f"it holds a {type(data).__name__}"

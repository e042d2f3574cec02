"""Checkpoint files: one self-contained ``.pt`` dict, written atomically, read safely.

Reading always uses ``torch.load(weights_only=True)``: a checkpoint is plain data (tensors, numbers,
strings, lists, dicts), so loading one can never run code from the file. Every way a file can be wrong
ends in one CheckpointError with a one-line message saying what is wrong with which file.
"""

from __future__ import annotations

import pickle
import pickletools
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
    except pickle.UnpicklingError:
        # torch's own message advises re-running with weights_only=False, which is exactly what must never be
        # done with such a file (issue 14); name the offending global from the pickle itself instead.
        code = ", ".join(foreign_globals(path)[:3]) or "objects other than plain data and tensors"
        raise CheckpointError(f"{path} is not a PPO Lab checkpoint: it contains code ({code}), which is never "
                              "run") from None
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


#: Modules whose globals a plain checkpoint pickles (tensor rebuilding, OrderedDict, numpy's bit-generator
#: state as plain ints) and torch's weights_only unpickler accepts; anything else in a pickle is code.
_DATA_MODULES = ("torch", "collections", "_codecs", "builtins")


def foreign_globals(path: Path | str) -> list[str]:
    """The globals (``module.name``) a torch zip archive's pickles reference outside plain data, in order.

    Read with pickletools, without unpickling anything: ``GLOBAL`` / ``INST`` name theirs inline and
    ``STACK_GLOBAL`` takes the two strings pushed (or fetched from the memo) just before it.
    """
    found: list[str] = []
    try:
        with zipfile.ZipFile(path) as archive:
            pickles = [archive.read(n) for n in archive.namelist() if n.endswith(".pkl")]
    except (OSError, zipfile.BadZipFile):
        return found
    for data in pickles:
        recent: list[Any] = []
        memo: dict[int, Any] = {}
        try:
            for opcode, arg, _ in pickletools.genops(data):
                name = opcode.name
                if name in ("GLOBAL", "INST"):
                    found.append(str(arg).replace(" ", "."))
                elif name == "STACK_GLOBAL" and len(recent) >= 2:
                    found.append(f"{recent[-2]}.{recent[-1]}")
                elif name in ("SHORT_BINUNICODE", "BINUNICODE", "BINUNICODE8", "UNICODE", "SHORT_BINSTRING",
                              "BINSTRING", "STRING"):
                    recent.append(arg)
                elif name == "MEMOIZE" and recent:
                    memo[len(memo)] = recent[-1]
                elif name in ("PUT", "BINPUT", "LONG_BINPUT") and recent:
                    memo[int(arg)] = recent[-1]
                elif name in ("GET", "BINGET", "LONG_BINGET"):
                    recent.append(memo.get(int(arg)))
        except (ValueError, EOFError):  # a damaged pickle: report what was read before the damage
            pass
    unique = list(dict.fromkeys(found))
    return [g for g in unique if str(g).split(".", 1)[0] not in _DATA_MODULES]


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

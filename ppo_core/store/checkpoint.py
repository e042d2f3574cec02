"""Checkpoint files: one self-contained ``.pt`` dict, written atomically, read safely, verified.

Reading always uses ``torch.load(weights_only=True)``: a checkpoint is plain data (tensors, numbers,
strings, lists, dicts), so loading one can never run code from the file. Every way a file can be wrong
ends in one CheckpointError with a one-line message saying what is wrong with which file.

Verified on every load (one flipped bit in a tensor was evaluated and kept as if sound): the zip's
own CRC-32 of every member (torch never checks them), and the SHA-256 of the content (every tensor's bytes
and every value, :func:`content_sha256`) that :func:`save_checkpoint` records inside the file itself. Inside,
not beside it: the digest travels with every copy (a fork's origin, an upload, a bundle), with no sidecar to
lose or to race a rewrite of latest.pt. Older files carry no digest: the CRCs still hold.

Bounded before any of that: torch.save writes every record stored (uncompressed), but torch.load also reads
deflated ones, so a 400 KB file can declare a 256 MB tensor whose zeros deflate to nothing and have torch
allocate all of it (at the 50 MB upload limit, tens of GB). :func:`check_unpacked_sizes` reads the zip's directory
alone, before the CRC check or torch unpack any member, and refuses a compressed member, one whose declared
sizes differ, and members that declare more bytes in all than the file holds (entries sharing one record).
"""

from __future__ import annotations

import hashlib
import io
import os
import pickle
import pickletools
import zipfile
import zlib
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ppo_core.common.atomic import atomic_write
from ppo_core.common.zip_directory import directory_problem, format_size, read_directory

FORMAT = "ppo-lab-checkpoint"
FORMAT_VERSION = 1
REQUIRED_KEYS = ("format", "format_version", "library_version", "config", "actor", "critic", "optimizer",
                 "obs_rms", "return_rms", "global_step", "update", "episodes", "wall_time",
                 "best_mean_return", "mean_return_100", "recent_returns", "rng")


class CheckpointError(ValueError):
    """A file that is missing, truncated, corrupt or not a PPO Lab checkpoint."""


#: The payload key holding :func:`content_sha256` of the rest, written by save_checkpoint.
DIGEST_KEY = "content_sha256"


def save_checkpoint(path: Path | str, payload: Mapping[str, Any]) -> Path:
    """Write ``payload`` to ``path`` atomically (readers see the old file or the new one, never half), with
    the SHA-256 of its content recorded inside for :func:`load_checkpoint` to check."""
    path = Path(path)
    data = {key: value for key, value in payload.items() if key != DIGEST_KEY}
    data[DIGEST_KEY] = content_sha256(data)
    import torch  # late: the processes that only list, check and copy checkpoint files never load torch (seconds)

    with atomic_write(path) as handle:
        torch.save(data, handle)
    return path


def content_sha256(payload: Mapping[str, Any]) -> str:
    """SHA-256 over a payload's content: every tensor's dtype, shape and bytes, every other value's repr,
    in order (a loaded payload hashes as the saved one did; the digest key itself is left out)."""
    digest = hashlib.sha256()
    import torch  # late, see save_checkpoint

    def walk(value: Any) -> None:
        if isinstance(value, torch.Tensor):
            flat = value.detach().cpu().contiguous().reshape(-1)
            digest.update(f"T{value.dtype}{tuple(value.shape)}:".encode())
            digest.update(flat.view(torch.uint8).numpy().tobytes() if flat.numel() else b"")
        elif isinstance(value, Mapping):
            digest.update(b"{")
            for key, item in value.items():
                if key != DIGEST_KEY:
                    digest.update(repr(key).encode() + b":")
                    walk(item)
            digest.update(b"}")
        elif isinstance(value, (list, tuple)):
            digest.update(b"[")
            for item in value:
                walk(item)
            digest.update(b"]")
        else:
            digest.update(repr(value).encode() + b",")

    walk(payload)
    return digest.hexdigest()


def _crc_problem(path: Path) -> str | None:
    """The first zip member whose bytes fail their recorded CRC-32 (or why the archive cannot be read)."""
    try:
        with zipfile.ZipFile(path) as archive:
            bad = archive.testzip()
    except (OSError, zipfile.BadZipFile, zlib.error, ValueError, EOFError) as exc:
        return _first_line(exc)
    return None if bad is None else f"its member {bad} fails the zip's CRC check"


#: The pickled structure (names, numbers, lists; tensors live in their own records) of a checkpoint is a few
#: KB; memo references let a larger one unpickle into many times its size, so it is bounded before torch reads it.
MAX_PICKLE_BYTES = 4 << 20


def check_unpacked_sizes(source: Path | str | bytes, name: Path | str | None = None) -> None:
    """Refuse (CheckpointError, one sentence) a torch zip that would unpack to more than the file holds, read
    from its directory alone: torch.save writes every member stored, so each member's bytes are in the file.

    ``source``: the file, or its bytes (a checkpoint shipped from a Ray worker, before it is written);
    ``name``: how the message names it (the path by default).
    """
    in_memory = isinstance(source, bytes | bytearray | memoryview)
    path = name if name is not None else "the checkpoint" if in_memory else source
    try:
        with io.BytesIO(source) if in_memory else Path(source).open("rb") as handle:
            problem = directory_problem(handle)
            size = handle.seek(0, os.SEEK_END)
            members = [] if problem else read_directory(handle)
    except (OSError, zipfile.BadZipFile, ValueError, EOFError) as exc:
        raise CheckpointError(f"{path} is truncated or corrupt ({_first_line(exc)})") from None
    if problem is not None:
        raise CheckpointError(f"{path} is not a PPO Lab checkpoint ({problem}): use a checkpoint the lab saved")
    for info in members:
        if info.compress_type != zipfile.ZIP_STORED:
            raise CheckpointError(
                f"{path} holds a compressed member {info.filename} ({format_size(info.file_size)} unpacked from "
                f"{format_size(info.compress_size)}): PPO Lab checkpoints are written uncompressed, so this file "
                "was not written by PPO Lab; use a checkpoint the lab saved")
        if info.file_size != info.compress_size:
            raise CheckpointError(f"{path} is damaged (its member {info.filename} declares {info.file_size} bytes "
                                  f"unpacked from {info.compress_size} stored): use another checkpoint of the run "
                                  "or a sound copy")
    pickles = [info for info in members if info.filename.endswith(".pkl") and info.file_size > MAX_PICKLE_BYTES]
    if pickles:
        raise CheckpointError(f"{path} is not a PPO Lab checkpoint (its record {pickles[0].filename} is "
                              f"{format_size(pickles[0].file_size)}; a checkpoint's is a few KB and at most "
                              f"{format_size(MAX_PICKLE_BYTES)} is read): use a checkpoint the lab saved")
    declared = sum(info.file_size for info in members)
    if declared > size:
        raise CheckpointError(f"{path} is damaged (its members declare {format_size(declared)} in all, more than "
                              f"the file's own {format_size(size)}): use another checkpoint of the run or a sound "
                              "copy")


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
    check_unpacked_sizes(path)  # before any member is unpacked, by the CRC check or by torch
    problem = _crc_problem(path)
    if problem is not None:
        raise CheckpointError(f"{path} is damaged ({problem}): use another checkpoint of the run or a sound copy")
    import torch  # late, see save_checkpoint

    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError:
        # torch's own message advises re-running with weights_only=False, which is exactly what must never be
        # done with such a file; name the offending global from the pickle itself instead.
        code = ", ".join(foreign_globals(path)[:3]) or "objects other than plain data and tensors"
        raise CheckpointError(f"{path} is not a PPO Lab checkpoint: it contains code ({code}), which is never "
                              "run") from None
    except (RuntimeError, EOFError, OSError, zipfile.BadZipFile, ValueError, KeyError, IndexError) as exc:
        raise CheckpointError(f"{path} is truncated or corrupt ({_first_line(exc)})") from None
    data = check_payload(data, path)
    recorded = data.get(DIGEST_KEY)
    if recorded is not None and recorded != content_sha256(data):
        raise CheckpointError(f"{path} is damaged (its content does not match the SHA-256 recorded when it was "
                              "written): use another checkpoint of the run or a sound copy")
    return data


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
    import torch  # late, see save_checkpoint

    if isinstance(data, Mapping):
        keys = list(data)[:4]
        if keys and all(isinstance(v, torch.Tensor) for v in data.values()):
            return f"it is a plain state_dict with keys {', '.join(map(str, keys))}...; " \
                   "train with PPO Lab to get a full checkpoint"
        return f"a dict without format={FORMAT!r}; keys {', '.join(map(str, keys))}"
    return f"it holds a {type(data).__name__}"

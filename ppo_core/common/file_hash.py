"""The SHA-256 of a file's bytes: how a kept evaluation, a checkpoint row and a result name the exact file
they describe (a path can be overwritten, the content hash cannot lie)."""

from __future__ import annotations

import functools
import hashlib
import os
from pathlib import Path


def file_sha256(path: str | Path) -> str | None:
    """The hex SHA-256 of a file's bytes (None if it cannot be read); cached by (path, mtime, size)."""
    try:
        stat = os.stat(path)
    except OSError:
        return None
    return _sha256(str(Path(path).resolve()), stat.st_mtime_ns, stat.st_size)


@functools.lru_cache(maxsize=1024)
def _sha256(path: str, mtime_ns: int, size: int) -> str | None:
    digest = hashlib.sha256()
    try:
        with open(path, "rb") as handle:
            for block in iter(lambda: handle.read(1 << 20), b""):
                digest.update(block)
    except OSError:
        return None
    return digest.hexdigest()

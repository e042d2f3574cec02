"""Atomic file writes: a reader (or a process killed mid-write) sees the old file or the new one, never half.

A write that fails because the disk is full ends in :class:`NoSpaceError`, one sentence naming the file and
what to do, whatever the writer's own error looked like (torch.save raises a RuntimeError whose chained
45-line message says "No space left on device" only in its middle).
"""

from __future__ import annotations

import errno
import os
import tempfile
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO

_NO_SPACE_ERRNOS = (errno.ENOSPC, errno.EDQUOT)
_NO_SPACE_WORDS = ("no space left on device", "disk quota exceeded", "database or disk is full")


class NoSpaceError(OSError):
    """Writing ``path`` failed because its filesystem is full (or over quota)."""

    def __init__(self, path: Path | str, then: str = "resume") -> None:
        self.path = Path(path)
        super().__init__(errno.ENOSPC, f"no space left on {self.path}: free some space, then {then}")

    def __str__(self) -> str:
        return self.strerror or ""


def is_no_space(exc: BaseException | None) -> bool:
    """Whether ``exc`` (or anything in its cause / context chain) means the disk is full."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, NoSpaceError):
            return True
        if isinstance(exc, OSError) and exc.errno in _NO_SPACE_ERRNOS:
            return True
        if any(word in str(exc).lower() for word in _NO_SPACE_WORDS):
            return True
        exc = exc.__cause__ or exc.__context__
    return False


def no_space_in(exc: BaseException | None) -> NoSpaceError | None:
    """The NoSpaceError in ``exc``'s chain, if one is there."""
    seen: set[int] = set()
    while exc is not None and id(exc) not in seen:
        seen.add(id(exc))
        if isinstance(exc, NoSpaceError):
            return exc
        exc = exc.__cause__ or exc.__context__
    return None


@contextmanager
def atomic_write(path: Path | str) -> Iterator[BinaryIO]:
    """Open a temp file beside ``path`` for writing; on success fsync it and rename it onto ``path``.

    Beside the target so that ``os.replace`` is a rename within one filesystem; the fsync puts the bytes on
    disk before the name points at them, so a crash cannot leave an empty or truncated file under the name.
    On any error the temp file is removed and ``path`` is untouched.
    """
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    except OSError as exc:
        if is_no_space(exc):
            raise NoSpaceError(path) from None
        raise
    try:
        with os.fdopen(fd, "wb") as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, path)
    except BaseException as exc:
        Path(tmp_name).unlink(missing_ok=True)
        if not isinstance(exc, NoSpaceError) and is_no_space(exc):
            raise NoSpaceError(path) from None
        raise


def writable_problem(path: Path | str) -> str | None:
    """Why nothing could be written beside ``path`` (its folder is created; a scratch file is made and
    removed), or None when it can: lets a long job (an export, a bundle) fail at once with the path's name."""
    path = Path(path)
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path.parent):
            pass
    except OSError as exc:
        return exc.strerror or str(exc)
    return None

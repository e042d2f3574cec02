"""Checkpoints people upload: checked by loading them as a policy, then kept next to the runs.

An upload is written to a temporary file first and only kept if ``load_policy`` accepts it (which loads with
``torch.load(weights_only=True)``: no pickled code runs). Kept files live in ``<lab home>/_uploads``; a run
name can never start with "_", so that folder can never collide with a run's.

An agent bundle (``.zip``, ``ppo_core.sharing.bundle``) is unpacked by ``read_bundle`` into a hidden staging folder
inside the uploads folder (checked member by member); its checkpoint is kept like a ``.pt`` upload and its
evaluation is kept in the store, so Replay and Checkpoints show the score it came with.
"""

from __future__ import annotations

import functools
import os
import re
import shutil
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

UPLOAD_DIR = "_uploads"
MAX_UPLOAD_BYTES = 50 * 1024 * 1024  # same as server.maxUploadSize; a LunarLander checkpoint is ~100 KB
#: What the Checkpoints page's file_uploader accepts: a checkpoint, or an agent bundle (ppo_core.sharing.bundle).
UPLOAD_TYPES = ("pt", "zip")
_UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")


class UploadError(ValueError):
    """An upload that is refused; the message says why."""


@dataclass(frozen=True)
class UploadedCheckpoint:
    name: str
    path: Path
    size: int
    modified: float
    env_id: str
    global_step: int


def uploads_dir(home: Path) -> Path:
    return Path(home) / UPLOAD_DIR


def safe_filename(name: str) -> str:
    """A harmless file name ending in .pt from whatever the browser sent (no folders, no hidden files)."""
    stem = Path(str(name)).name
    stem = stem[:-4] if is_bundle_name(stem) else stem
    stem = stem[:-3] if stem.lower().endswith(".pt") else stem
    stem = _UNSAFE.sub("-", stem).strip(".-_")[:60] or "checkpoint"
    return f"{stem}.pt"


def is_bundle_name(filename: str) -> bool:
    """True for an agent bundle's file name (``.zip``); anything else is treated as a checkpoint."""
    return str(filename).lower().endswith(".zip")


def save_upload(home: Path, filename: str, data: bytes, max_bytes: int = MAX_UPLOAD_BYTES, *,
                store: Any = None) -> UploadedCheckpoint:
    """Check ``data`` is a readable PPO Lab checkpoint (or agent bundle) and keep it; UploadError otherwise.

    An existing upload of the same name gets a numbered sibling rather than being overwritten silently.
    A ``.zip`` is an agent bundle: see :func:`save_bundle_upload` (``store``: where its evaluation is kept).
    """
    if not data:
        raise UploadError(f"{filename!r} is empty (0 bytes): not a checkpoint")
    if len(data) > max_bytes:
        raise UploadError(f"{filename!r} is {len(data) / 1e6:.1f} MB; uploads are limited to {max_bytes / 1e6:.0f} MB")
    if is_bundle_name(filename):
        return save_bundle_upload(home, filename, data, store=store)
    folder = uploads_dir(home)
    folder.mkdir(parents=True, exist_ok=True)
    fd, temp_name = tempfile.mkstemp(prefix=".upload-", suffix=".pt", dir=folder)
    try:
        with os.fdopen(fd, "wb") as handle:
            handle.write(data)
        _check_loadable(Path(temp_name), filename)
        target = _free_name(folder, filename)
        os.replace(temp_name, target)
    finally:
        Path(temp_name).unlink(missing_ok=True)
    return describe(target)


def save_bundle_upload(home: Path, filename: str, data: bytes, *, store: Any = None) -> UploadedCheckpoint:
    """Keep an agent bundle's checkpoint as an upload and its evaluation in the store; UploadError if refused.

    ``ppo_core.sharing.bundle.read_bundle`` checks every member (names, sizes, the checkpoint with weights_only, the
    evaluation against the checkpoint's SHA-256) inside a hidden staging folder of the uploads folder, which
    is removed afterwards: only ``<stem>.pt`` is kept (the video and ONNX file can be made again from it).
    ``store`` defaults to the lab home's RunStore.
    """
    from ppo_core.sharing.bundle import BundleError, keep_evaluation_document, read_bundle

    folder = uploads_dir(home)
    folder.mkdir(parents=True, exist_ok=True)
    staging = Path(tempfile.mkdtemp(prefix=".bundle-", dir=folder))
    try:
        try:
            info = read_bundle(bytes(data), staging)
        except BundleError as exc:
            raise UploadError(f"{filename!r} is refused: {exc}") from None
        target = _free_name(folder, filename)
        os.replace(info.checkpoint, target)
        if info.evaluation is not None:
            if store is None:
                from ppo_core.store.run_store import RunStore

                store = RunStore(home)
            keep_evaluation_document(store, target, info.evaluation, checkpoint_kind="uploaded")
    finally:
        shutil.rmtree(staging, ignore_errors=True)
    return describe(target)


def _free_name(folder: Path, filename: str) -> Path:
    """``<safe stem>.pt`` in ``folder``, numbered (``-2``, ``-3`` ...) if taken."""
    stem = safe_filename(filename)[:-3]
    target, counter = folder / f"{stem}.pt", 2
    while target.exists():
        target, counter = folder / f"{stem}-{counter}.pt", counter + 1
    return target


def _check_loadable(path: Path, shown_name: str) -> None:
    from ppo_core.sharing.policy import load_policy
    from ppo_core.store.checkpoint import CheckpointError

    try:
        load_policy(path)
    except (CheckpointError, ValueError) as exc:
        raise UploadError(str(exc).replace(str(path), repr(shown_name))) from None


def describe(path: Path) -> UploadedCheckpoint:
    """Name, size and what the checkpoint says about itself (env, step)."""
    stat = path.stat()
    return _describe(str(path), stat.st_mtime, stat.st_size)


@functools.lru_cache(maxsize=256)
def _describe(path: str, modified: float, size: int) -> UploadedCheckpoint:
    # Keyed by mtime and size too: pages list uploads on every rerun, and reading a file with torch each
    # time would be wasted work; a replaced file has a new mtime and is read again.
    from ppo_core.store.checkpoint import load_checkpoint

    payload = load_checkpoint(path)
    env_id = str((payload.get("config") or {}).get("env_id", "?"))
    return UploadedCheckpoint(Path(path).name, Path(path), size, modified, env_id, int(payload.get("global_step", 0)))


def list_uploads(home: Path) -> list[UploadedCheckpoint]:
    """Kept uploads, newest first; files that no longer load are skipped rather than breaking the page."""
    folder = uploads_dir(home)
    if not folder.is_dir():
        return []
    out = []
    for path in folder.glob("*.pt"):
        if path.name.startswith("."):
            continue
        try:
            out.append(describe(path))
        except (ValueError, OSError):
            continue
    return sorted(out, key=lambda u: u.modified, reverse=True)


def delete_upload(home: Path, name: str) -> None:
    """Remove one kept upload by its file name (never anything outside the uploads folder)."""
    folder = uploads_dir(home).resolve()
    target = (folder / Path(name).name).resolve()
    if target.parent != folder or target.suffix != ".pt":
        raise UploadError(f"{name!r} is not an uploaded checkpoint")
    target.unlink(missing_ok=True)

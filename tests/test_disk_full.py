"""A full disk: the run ends interrupted with one sentence, nothing half-written is left, and it resumes.

On a real 3 MB tmpfs (needs root, as CI has; skipped with the reason otherwise) and with ENOSPC injected at
the write sites that a tiny disk cannot reach in a test's time.
"""

from __future__ import annotations

import errno
import os
import sqlite3
import subprocess
import sys
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from ppo_core.common.atomic import NoSpaceError, atomic_write, is_no_space
from ppo_core.config.presets import get_preset
from ppo_core.runs.manager import RunManager
from ppo_core.sharing.video import encode_mp4
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.store.run_store import RunStore

pytestmark = pytest.mark.slow  # real runs on a real full disk

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def tiny_disk(tmp_path: Path) -> Iterator[Path]:
    """A real 3 MB filesystem, unmounted afterwards."""
    mount_point = tmp_path / f"disk-{uuid.uuid4().hex[:6]}"
    mount_point.mkdir()
    mounted = subprocess.run(["mount", "-t", "tmpfs", "-o", "size=3m", "tmpfs", str(mount_point)],
                             capture_output=True, text=True)
    if mounted.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mounted.stderr.strip() or 'not root'}): the injected tests "
                    "below still cover the write sites")
    try:
        yield mount_point
    finally:
        subprocess.run(["umount", "-l", str(mount_point)], check=False)


def leftovers(folder: Path) -> list[Path]:
    return [p for p in folder.rglob("*") if p.name.startswith(".") and p.name.endswith(".tmp")]


def test_a_run_on_a_full_disk_ends_interrupted_in_one_sentence_and_resumes(tiny_disk: Path) -> None:
    env = {**os.environ, "PPO_LAB_HOME": str(tiny_disk), "PYTHONPATH": str(REPO), "SDL_VIDEODRIVER": "dummy"}
    # Wide networks: each checkpoint is ~1.7 MB, so the second or third file no longer fits.
    proc = subprocess.run([sys.executable, "-m", "ppo_core", "train", "--preset", "fast", "--set", "hidden_size=256",
                           "--set", "checkpoint_every=1", "--total-timesteps", "200000", "--no-progress",
                           "--name", "full"], env=env, capture_output=True, text=True, timeout=300)
    store = RunStore(tiny_disk)
    run = store.find_run("full")
    assert run["status"] == "interrupted", run["message"]
    assert run["message"].startswith(f"no space left on {tiny_disk / 'full'}") and run["message"].endswith(
        ": free some space, then resume")
    assert not run["traceback"]
    assert proc.returncode != 0
    stderr = [line for line in proc.stderr.splitlines() if line.strip()]
    assert stderr and "no space left on" in stderr[-1] and "Traceback" not in proc.stderr
    assert leftovers(tiny_disk) == []  # no half-written file left behind
    latest = load_checkpoint(tiny_disk / "full" / "latest.pt")  # the last good checkpoint is intact
    store.close()

    subprocess.run(["mount", "-o", "remount,size=64m", str(tiny_disk)], check=True)  # "free some space"
    manager = RunManager(tiny_disk, executor="thread")
    try:
        config = manager.store.get_run(run["id"])["config"]  # a short rest of the budget keeps the test quick
        config["total_timesteps"] = int(latest["global_step"]) + 4096
        manager.store.update_run(run["id"], config=config, total_timesteps=config["total_timesteps"])
        manager.resume(run["id"])
        done = manager.wait(run["id"], timeout=120)
        assert done["status"] == "completed", done["message"]
        assert done["global_step"] > latest["global_step"]
    finally:
        manager.shutdown()


def test_a_video_on_a_full_disk_is_one_sentence_and_leaves_nothing(tiny_disk: Path) -> None:
    frames = (np.random.default_rng(i).integers(0, 255, (400, 600, 3), dtype=np.uint8) for i in range(400))
    with pytest.raises(NoSpaceError, match=r"^no space left on .*replay\.mp4: free some space, then try again$"):
        encode_mp4(frames, tiny_disk / "replay.mp4")
    assert list(tiny_disk.iterdir()) == []


def test_the_store_on_a_full_disk_says_no_space(tiny_disk: Path) -> None:
    store = RunStore(tiny_disk)
    run_id = store.create_run(get_preset("cartpole"), "rows")
    with open(tiny_disk / "filler", "wb") as filler:
        try:
            while True:
                filler.write(b"\0" * 65536)
                filler.flush()
        except OSError as exc:
            assert exc.errno == errno.ENOSPC
    with pytest.raises(NoSpaceError, match="no space left on .*ppo_lab.sqlite3"):
        for i in range(10_000):  # until the WAL can grow no more
            store.record_event(run_id, "note", "x" * 2000, i)
    (tiny_disk / "filler").unlink()
    store.record_event(run_id, "note", "space again", 0)  # the store is fine once space is back
    assert store.events(run_id, kinds=("note",))[-1]["message"] == "space again"


def test_every_shape_of_a_no_space_error_is_recognised(tmp_path: Path) -> None:
    assert is_no_space(OSError(errno.ENOSPC, "No space left on device"))
    assert is_no_space(OSError(errno.EDQUOT, "Disk quota exceeded"))
    assert is_no_space(sqlite3.OperationalError("database or disk is full"))
    try:
        try:
            raise OSError(errno.ENOSPC, "No space left on device")
        except OSError as inner:  # torch.save wraps the write error in a RuntimeError of its own
            raise RuntimeError("[enforce fail at inline_container.cc:672] . unexpected pos") from inner
    except RuntimeError as wrapped:
        assert is_no_space(wrapped)
    assert not is_no_space(OSError(errno.EACCES, "Permission denied"))

    target = tmp_path / "checkpoint.pt"
    target.write_bytes(b"the previous, good file")
    with pytest.raises(NoSpaceError) as info, atomic_write(target) as handle:
        handle.write(b"half of a new file")
        raise OSError(errno.ENOSPC, "No space left on device")
    assert str(info.value) == f"no space left on {target}: free some space, then resume"
    assert target.read_bytes() == b"the previous, good file" and leftovers(tmp_path) == []

"""Backups of the run store and the way back from a damaged one.

Why: the store is one SQLite file; if it is overwritten or truncated, every page and command would fail and
the runs' curves would be gone. So a few consistent copies are kept (SQLite's online backup API, safe while
runs write), made every :data:`BACKUP_EVERY_S` by whichever process looks after runs (a dashboard's run
manager, a CLI run's watcher), at most :data:`BACKUP_KEEP` of them. Recovery never touches the damaged file
in place: it is moved aside to ``_damaged/``, the newest sound backup is copied in, and every run folder
the backup does not know (config.json + checkpoints are on disk) is rebuilt as an ``interrupted`` run, so a
damaged file loses at most the curve rows written after the last backup, never a run or a checkpoint.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path

from ppo_core.records import CheckpointRecord
from ppo_core.store import DB_FILENAME, RunStore, StoreDamagedError, StoreError

BACKUP_DIR = "_backups"
DAMAGED_DIR = "_damaged"
BACKUP_EVERY_S = 300.0
BACKUP_KEEP = 5
_PREFIX = "ppo_lab-"


@dataclass
class RecoveryReport:
    """What :func:`recover_store` did, for one line of output each."""

    moved_aside: list[Path] = field(default_factory=list)
    restored_from: Path | None = None
    rebuilt: list[str] = field(default_factory=list)
    refreshed: list[str] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [f"moved the damaged file aside to {p}" for p in self.moved_aside]
        out.append(f"restored {self.restored_from}" if self.restored_from else
                   "no sound backup found: started a new store")
        out += [f"rebuilt run {name} from its folder (its checkpoints; curves gone)" for name in self.rebuilt]
        out += [f"brought run {name} up to its newest checkpoint" for name in self.refreshed]
        return out


def backup_dir(home: Path) -> Path:
    return Path(home) / BACKUP_DIR


def list_backups(home: Path) -> list[Path]:
    """The kept backups, newest first."""
    folder = backup_dir(home)
    if not folder.is_dir():
        return []
    found = [p for p in folder.glob(f"{_PREFIX}*.sqlite3") if p.is_file()]
    return sorted(found, key=lambda p: (p.stat().st_mtime, p.name), reverse=True)


def _sound(path: Path) -> bool:
    """Whether ``path`` is a SQLite file that passes quick_check."""
    try:
        conn = sqlite3.connect(f"file:{path}?mode=ro", uri=True)
        try:
            return [row[0] for row in conn.execute("PRAGMA quick_check(1)")] == ["ok"]
        finally:
            conn.close()
    except sqlite3.DatabaseError:
        return False


def backup_store(store: RunStore, keep: int = BACKUP_KEEP) -> Path:
    """A consistent copy of the store in ``<home>/_backups/``; the oldest beyond ``keep`` are removed.

    The copy is written under a temporary name and checked before it takes its place, so a damaged store
    never replaces a good backup (StoreDamagedError instead).
    """
    folder = backup_dir(store.home)
    folder.mkdir(parents=True, exist_ok=True)
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S-%f")
    final = folder / f"{_PREFIX}{stamp}-{os.getpid()}.sqlite3"
    temp = folder / f".tmp-{os.getpid()}-{time.monotonic_ns()}.sqlite3"
    try:
        target = sqlite3.connect(temp)
        try:
            store.connection().backup(target)
        except sqlite3.DatabaseError as exc:
            raise StoreDamagedError(store.path, str(exc)) from None
        finally:
            target.close()
        if not _sound(temp):
            raise StoreDamagedError(store.path, "its backup copy fails SQLite's integrity check")
        os.replace(temp, final)
    finally:
        temp.unlink(missing_ok=True)
    for old in list_backups(store.home)[keep:]:
        old.unlink(missing_ok=True)
    return final


def backup_if_due(store: RunStore, every_s: float = BACKUP_EVERY_S, keep: int = BACKUP_KEEP) -> Path | None:
    """:func:`backup_store` when the newest backup is older than ``every_s`` and the store changed since."""
    newest = next(iter(list_backups(store.home)), None)
    if newest is not None:
        age = time.time() - newest.stat().st_mtime
        changed = max((p.stat().st_mtime for p in _db_files(store.path) if p.exists()), default=0.0)
        if age < every_s or changed <= newest.stat().st_mtime:
            return None
    return backup_store(store, keep)


def _db_files(path: Path) -> list[Path]:
    return [path, path.with_name(path.name + "-wal"), path.with_name(path.name + "-shm")]


def recover_store(home: Path | str) -> RecoveryReport:
    """Move a damaged store aside, restore the newest sound backup, rebuild runs from their folders.

    Safe to run on a sound store too: nothing is moved then, and only runs missing from it are rebuilt.
    """
    home = Path(home).expanduser().resolve()
    path = home / DB_FILENAME
    report = RecoveryReport()
    if path.exists() and not _sound(path):
        aside = home / DAMAGED_DIR
        aside.mkdir(exist_ok=True)
        stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
        for part in _db_files(path):
            if part.exists():
                target = aside / f"{part.name}.{stamp}"
                os.replace(part, target)
                report.moved_aside.append(target)
        backup = next((b for b in list_backups(home) if _sound(b)), None)
        if backup is not None:
            shutil.copy2(backup, path)
            report.restored_from = backup
    store = RunStore(home)
    try:
        _rebuild_runs(store, report)
    finally:
        store.close()
    return report


def _rebuild_runs(store: RunStore, report: RecoveryReport) -> None:
    """Every run folder with a config.json becomes a run again if the store lacks it; known runs get the
    checkpoints written after the backup."""
    from ppo_core.checkpoint import CheckpointError, load_checkpoint
    from ppo_core.config import ConfigError, PPOConfig

    for folder in sorted(p for p in store.home.iterdir() if p.is_dir() and not p.name.startswith(("_", "."))):
        checkpoints = {}
        for kind in ("latest", "best", "final"):
            try:
                checkpoints[kind] = load_checkpoint(folder / f"{kind}.pt")
            except CheckpointError:
                continue
        if not (folder / "config.json").is_file() and not checkpoints:
            continue
        known = store.find_run(folder.name)
        if known is None:
            try:
                config = (PPOConfig.load(folder / "config.json") if (folder / "config.json").is_file()
                          else PPOConfig.from_dict(next(iter(checkpoints.values()))["config"]))
                run_id = store.create_run(config, folder.name, status="running")
            except (ConfigError, StoreError, ValueError):
                continue  # not a run folder of ours (a name the store refuses, a foreign config)
            report.rebuilt.append(folder.name)
        else:
            run_id = known["id"]
        refreshed = False
        for kind, payload in checkpoints.items():
            rows = {row["kind"]: row for row in store.checkpoints(run_id)}
            if kind in rows and rows[kind]["global_step"] >= int(payload["global_step"]):
                continue
            store.record_checkpoint(run_id, CheckpointRecord(kind, folder / f"{kind}.pt",  # type: ignore[arg-type]
                                                             int(payload["global_step"]), payload["mean_return_100"]))
            refreshed = True
        if known is None:
            steps = max((int(p["global_step"]) for p in checkpoints.values()), default=0)
            finished = "final" in checkpoints and steps >= store.get_run(run_id)["total_timesteps"]
            store.set_status(run_id, "completed" if finished else "interrupted",
                             "rebuilt from its folder by store recovery (its curves are gone)" if finished else
                             "rebuilt from its folder by store recovery (its curves are gone); resume it to "
                             "continue from latest.pt", global_step=steps)
        elif refreshed:
            report.refreshed.append(folder.name)


def store_main(argv: Sequence[str] | None = None) -> int:
    """``python -m ppo_core store check|backup|recover``: exit 0 ok, 2 damaged / bad input."""
    from ppo_core.paths import lab_home

    args = list(sys.argv[1:] if argv is None else argv)
    action = args[0] if args else ""
    if action not in ("check", "backup", "recover") or len(args) > 1:
        print("usage: python -m ppo_core store check|backup|recover", file=sys.stderr)
        return 2
    home = lab_home()
    if action == "recover":
        for line in recover_store(home).lines():
            print(line)
        return 0
    try:
        store = RunStore(home)
        try:
            print(backup_store(store) if action == "backup" else f"{store.path} is sound")
        finally:
            store.close()
    except StoreDamagedError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(store_main())

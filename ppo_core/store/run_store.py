"""The embedded run store: one SQLite file shared by the dashboard, its worker processes and the CLI.

Why SQLite: every process that trains (a dashboard worker, a CLI run) writes its own rows, and every page
reads them, without a server to run. WAL mode lets readers and one writer work at the same time; the busy
timeout makes concurrent writers wait instead of failing. Connections are never shared between threads or
processes (sqlite3 objects are not safe to share), so each thread of each process opens its own.

Rows, in short (all timestamps are Unix seconds, floats):

- ``runs``: one row per run: identity, config JSON, lifecycle status, progress summary, process bookkeeping.
- ``episodes``, ``metrics``: the curves (one row per finished episode / per PPO update).
- ``events``: status changes, live hyperparameter changes, notes; the charts mark them.
- ``checkpoints``: the newest file of each kind (latest / best / final) per run.
- ``live_changes``: hyperparameter changes waiting for a running run to take them (the worker polls).
- ``weight_loads``: requests that a running run load another checkpoint's weights at its next update (PBT).
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
import os
import socket
import sqlite3
import threading
import time
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import fields
from pathlib import Path
from typing import Any

from ppo_core.common.atomic import NoSpaceError, is_no_space
from ppo_core.common.file_hash import file_sha256
from ppo_core.common.paths import check_run_name, make_home, run_dir
from ppo_core.common.processes import process_identity
from ppo_core.common.records import (
    ACTIVE_STATUSES,
    CheckpointRecord,
    EpisodeRecord,
    EvaluationRecord,
    TrainResult,
    UpdateRecord,
)
from ppo_core.common.untrusted import quote
from ppo_core.config.ppo_config import PPOConfig

DB_FILENAME = "ppo_lab.sqlite3"
SCHEMA_VERSION = 1
BUSY_TIMEOUT_S = 30.0
FINISHED_STATUSES = ("completed", "stopped", "failed", "diverged", "interrupted", "pruned")
SOURCES = ("dashboard", "cli")
CHECKPOINT_KINDS = ("latest", "best", "final")

#: UpdateRecord fields stored as metrics columns ("extra" is stored as JSON next to them).
METRIC_FIELDS = tuple(f.name for f in fields(UpdateRecord) if f.name != "extra")
_METRIC_COLUMNS_SQL = ", ".join(f'"{name}"' for name in METRIC_FIELDS)  # quoted: "update" is an SQL keyword
EPISODE_FIELDS = tuple(f.name for f in fields(EpisodeRecord))

#: Columns of list_runs(): what a runs table needs, without the bulky config / traceback text.
# best_mean_return raised to the bound value when that is larger (NULL leaves it alone); binds it 3 times.
_RAISE_BEST_SQL = ("CASE WHEN ? IS NULL THEN best_mean_return "
                   "WHEN best_mean_return IS NULL OR ? > best_mean_return THEN ? ELSE best_mean_return END")
SUMMARY_COLUMNS = ("id", "name", "env_id", "status", "global_step", "best_mean_return", "last_mean_return",
                   "sps", "created", "started", "ended", "updated", "group_id", "parent_run_id",
                   "parent_checkpoint", "source", "executor", "message", "attempt", "total_timesteps")

_SCHEMA = f"""
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS runs (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    name TEXT NOT NULL UNIQUE,
    env_id TEXT NOT NULL,
    config TEXT NOT NULL,
    total_timesteps INTEGER NOT NULL,
    status TEXT NOT NULL,
    created REAL NOT NULL,
    queued REAL,
    started REAL,
    ended REAL,
    updated REAL,
    parent_run_id INTEGER,
    parent_checkpoint TEXT,
    group_id INTEGER,
    executor TEXT NOT NULL,
    source TEXT NOT NULL,
    message TEXT,
    traceback TEXT,
    global_step INTEGER NOT NULL DEFAULT 0,
    best_mean_return REAL,
    last_mean_return REAL,
    sps REAL,
    pid INTEGER,
    pid_start TEXT,
    owner_pid INTEGER,
    owner_start TEXT,
    owner_manager TEXT,
    host TEXT,
    heartbeat REAL,
    attempt INTEGER NOT NULL DEFAULT 0,
    resume_from TEXT,
    stop_requested INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS runs_status ON runs (status);
CREATE TABLE IF NOT EXISTS episodes (
    run_id INTEGER NOT NULL, episode INTEGER NOT NULL, global_step INTEGER NOT NULL,
    wall_time REAL NOT NULL, ret REAL, length INTEGER NOT NULL
);
CREATE INDEX IF NOT EXISTS episodes_run_step ON episodes (run_id, global_step);
CREATE TABLE IF NOT EXISTS metrics (run_id INTEGER NOT NULL, {_METRIC_COLUMNS_SQL}, extra TEXT);
CREATE INDEX IF NOT EXISTS metrics_run_step ON metrics (run_id, global_step);
CREATE TABLE IF NOT EXISTS events (
    id INTEGER PRIMARY KEY AUTOINCREMENT, run_id INTEGER NOT NULL, kind TEXT NOT NULL, message TEXT NOT NULL,
    global_step INTEGER, data TEXT NOT NULL, created REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS events_run ON events (run_id, id);
CREATE TABLE IF NOT EXISTS checkpoints (
    run_id INTEGER NOT NULL, kind TEXT NOT NULL, path TEXT NOT NULL, global_step INTEGER NOT NULL,
    mean_return_100 REAL, created REAL NOT NULL, PRIMARY KEY (run_id, kind)
);
CREATE TABLE IF NOT EXISTS live_changes (
    id INTEGER PRIMARY KEY AUTOINCREMENT, run_id INTEGER NOT NULL, changes TEXT NOT NULL,
    requested REAL NOT NULL, taken REAL
);
CREATE INDEX IF NOT EXISTS live_changes_run ON live_changes (run_id, taken);
CREATE TABLE IF NOT EXISTS weight_loads (
    id INTEGER PRIMARY KEY AUTOINCREMENT, run_id INTEGER NOT NULL, checkpoint TEXT NOT NULL, changes TEXT NOT NULL,
    data TEXT NOT NULL, requested REAL NOT NULL, taken REAL, cancelled INTEGER NOT NULL DEFAULT 0
);
CREATE INDEX IF NOT EXISTS weight_loads_run ON weight_loads (run_id, taken);
CREATE TABLE IF NOT EXISTS evaluations (
    id INTEGER PRIMARY KEY AUTOINCREMENT, run_id INTEGER, checkpoint TEXT, checkpoint_sha256 TEXT,
    checkpoint_kind TEXT, global_step INTEGER NOT NULL, env_id TEXT NOT NULL, seed INTEGER NOT NULL,
    episodes INTEGER NOT NULL, deterministic INTEGER NOT NULL, returns TEXT NOT NULL, lengths TEXT NOT NULL,
    mean REAL, std REAL, seconds REAL, source TEXT NOT NULL, code_version TEXT, created REAL NOT NULL
);
CREATE INDEX IF NOT EXISTS evaluations_run ON evaluations (run_id, id);
CREATE INDEX IF NOT EXISTS evaluations_sha ON evaluations (checkpoint_sha256, id);
"""


#: (column, type) of runs columns newer than the first schema; _add_missing_columns adds them to old files.
_ADDED_RUN_COLUMNS = (("owner_manager", "TEXT"),)


class StoreError(ValueError):
    """A request the store cannot satisfy (unknown run, duplicate name, ...); the message says why."""


class StoreDamagedError(StoreError):
    """The database file is not a readable SQLite database (overwritten, truncated, malformed)."""

    def __init__(self, path: Path, reason: str) -> None:
        self.path = path
        self.reason = reason
        super().__init__(f"the run store {path} is damaged ({reason}): run `python -m ppo_core store recover` "
                         "(or press Recover in the dashboard) to move it aside, restore its newest backup and "
                         "rebuild the missing runs from their folders")


class StoreReadOnlyError(StoreError):
    """A write to a store this process may only read (file or folder without write permission)."""

    def __init__(self, path: Path) -> None:
        self.path = path
        super().__init__(f"the run store {path} is read-only (no permission to write the file or its folder): "
                         "it can be looked at, not changed; make both writable (e.g. chmod u+w) to train, "
                         "evaluate or change runs")


class StoreUnavailableError(StoreError):
    """The store cannot be opened at all (a folder where its file should be, a file it cannot read)."""


#: What SQLite says of a file that is not (or no longer) a database; "database is locked" and the like are
#: sqlite3.OperationalError, a subclass, and mean a busy file, not a damaged one.
_DAMAGE_WORDS = ("not a database", "malformed", "disk image", "file is encrypted", "corrupt")


def _is_damage(exc: BaseException) -> bool:
    return (isinstance(exc, sqlite3.DatabaseError) and not isinstance(exc, sqlite3.OperationalError)
            and any(word in str(exc).lower() for word in _DAMAGE_WORDS))


def _is_read_only(exc: BaseException) -> bool:
    """SQLITE_READONLY and its kin ("attempt to write a readonly database")."""
    return isinstance(exc, sqlite3.OperationalError) and "readonly" in str(exc).lower()


class _GuardedConnection(sqlite3.Connection):
    """A connection whose statements turn SQLite's "file is not a database" into a StoreDamagedError.

    SQLite reads the file's header when a statement is prepared, so a damaged file fails here, at the first
    query of a page or a CLI command, and the caller gets one sentence naming the file and what to do.
    """

    store_path: Path

    def execute(self, sql: str, parameters: Any = (), /) -> sqlite3.Cursor:  # type: ignore[override]
        try:
            return super().execute(sql, parameters)
        except sqlite3.DatabaseError as exc:
            self._translate(exc)
            raise

    def executemany(self, sql: str, parameters: Any, /) -> sqlite3.Cursor:  # type: ignore[override]
        try:
            return super().executemany(sql, parameters)
        except sqlite3.DatabaseError as exc:
            self._translate(exc)
            raise

    def executescript(self, script: str, /) -> sqlite3.Cursor:  # type: ignore[override]
        try:
            return super().executescript(script)
        except sqlite3.DatabaseError as exc:
            self._translate(exc)
            raise

    def _translate(self, exc: sqlite3.DatabaseError) -> None:
        """Raise the one-sentence error for a damaged file or a full disk (SQLITE_FULL); else return."""
        if _is_damage(exc):
            raise StoreDamagedError(self.store_path, str(exc)) from None
        if is_no_space(exc):
            raise NoSpaceError(self.store_path) from None
        if _is_read_only(exc):
            raise StoreReadOnlyError(self.store_path) from None


def _finite_or_none(value: float | None) -> float | None:
    # SQLite stores NaN as NULL anyway; doing it here keeps JSON / CSV output consistent with the rows.
    if value is None:
        return None
    value = float(value)
    return value if math.isfinite(value) else None


def _json_default(value: Any) -> Any:
    if isinstance(value, Path):
        return str(value)
    if hasattr(value, "item"):  # numpy scalars
        return value.item()
    return str(value)


def _dumps(data: Any) -> str:
    return json.dumps(data, default=_json_default, allow_nan=True)


def _inode(path: Path) -> int | None:
    try:
        return path.stat().st_ino
    except OSError:
        return None


_checked: set[tuple[str, int, int, int]] = set()
_checked_lock = threading.Lock()


def check_integrity(path: Path) -> None:
    """Raise StoreDamagedError unless ``path`` is missing (a new store) or a sound SQLite database.

    Done once per process and file version (inode, size, mtime): SQLite's ``quick_check`` reads every page, so a
    damaged file is found when a store is opened rather than half-way through a write.
    """
    try:
        stat = path.stat()
    except FileNotFoundError:
        return
    key = (str(path), stat.st_ino, stat.st_size, stat.st_mtime_ns)
    with _checked_lock:
        if key in _checked:
            return
    # Only through SQLite: opening and closing the file with plain open() would drop the POSIX locks this
    # process's connections hold on it (a documented way to corrupt a SQLite file under concurrent writers).
    try:
        conn = sqlite3.connect(path, timeout=BUSY_TIMEOUT_S)
        try:
            problems = [row[0] for row in conn.execute("PRAGMA quick_check(3)")]
        finally:
            conn.close()
    except sqlite3.DatabaseError as exc:
        if _is_damage(exc):
            raise StoreDamagedError(path, str(exc)) from None
        raise
    if problems != ["ok"]:
        raise StoreDamagedError(path, "; ".join(problems))
    with _checked_lock:
        _checked.add(key)


class RunStore:
    """All reads and writes of the run database at ``home / ppo_lab.sqlite3``.

    Cheap to construct; safe to use from many threads and processes (one connection per thread per process).
    Read methods return plain ``dict``s / lists of ``dict``s (see docs/DESIGN.md, Store).
    """

    def __init__(self, home: Path | str) -> None:

        self.home = make_home(Path(home))
        self.path = self.home / DB_FILENAME
        self._local = threading.local()
        #: True when the store could only be opened for reading (issue 21): pages and ``list`` show it as it
        #: is, and every write is a StoreReadOnlyError (one sentence) instead of a traceback.
        self.read_only = False
        self._uri: str | None = None  # a read-only store's connection URI
        if self.path.is_dir():
            raise StoreUnavailableError(f"the run store {self.path} is a folder, not a SQLite file: move it away "
                                        "(or set PPO_LAB_HOME to another lab home)")
        try:
            self._init_schema()
        except (sqlite3.OperationalError, StoreReadOnlyError) as exc:
            self.close()
            if not self.path.is_file() or not (isinstance(exc, StoreReadOnlyError) or _is_read_only(exc)):
                raise StoreUnavailableError(f"the run store {self.path} cannot be opened right now ({exc}): "
                                            "nothing was changed; retry in a moment (a run writing it may hold "
                                            "its -wal), and check that it and its folder can be read and "
                                            "written") from None
            self._open_read_only()

    def _open_read_only(self) -> None:
        """Open for reading only: ``mode=ro`` (sees the -wal), else ``immutable`` (a read-only folder without
        the -shm SQLite needs; nothing can write there, so nothing changes under it)."""
        from urllib.parse import quote

        stat = self.path.stat()
        key = (str(self.path), stat.st_ino, stat.st_size, stat.st_mtime_ns)  # checked once, as check_integrity does
        problem: Exception | None = None
        for option in ("mode=ro", "immutable=1"):
            self._uri = f"file:{quote(str(self.path))}?{option}"
            check = "SELECT 'ok' FROM meta LIMIT 1" if key in _checked else "PRAGMA quick_check(3)"
            try:
                problems = [row[0] for row in self._conn().execute(check)]
            except (sqlite3.OperationalError, StoreReadOnlyError) as exc:  # (mode=ro in a read-only folder)
                problem = exc
                self.close()
                continue
            if problems != ["ok"]:
                raise StoreDamagedError(self.path, "; ".join(problems))
            with _checked_lock:
                _checked.add(key)
            self.read_only = True
            return
        raise StoreUnavailableError(f"the run store {self.path} cannot be read ({problem}): check its permissions")

    # ------------------------------------------------------------------ connections
    def _conn(self) -> sqlite3.Connection:
        conn = getattr(self._local, "conn", None)
        inode = _inode(self.path)
        if conn is not None and inode != self._local.inode:
            # The file was replaced (a store recovery moved a damaged one aside): reopen on the new file.
            conn.close()
            conn = None
        if conn is None or self._local.pid != os.getpid():
            # isolation_level=None: we issue BEGIN/COMMIT ourselves, so every write is one explicit transaction.
            conn = sqlite3.connect(self._uri or self.path, timeout=BUSY_TIMEOUT_S, isolation_level=None,
                                   factory=_GuardedConnection, uri=self._uri is not None)
            conn.store_path = self.path
            conn.row_factory = sqlite3.Row
            conn.execute(f"PRAGMA busy_timeout = {int(BUSY_TIMEOUT_S * 1000)}")
            conn.execute("PRAGMA synchronous = NORMAL")  # WAL + NORMAL: durable at checkpoints, fast commits
            self._local.conn, self._local.pid, self._local.inode = conn, os.getpid(), _inode(self.path)
        return conn

    def ping(self) -> None:
        """One tiny read: raises StoreDamagedError if the file stopped being a database since it was opened."""
        self._conn().execute("SELECT COUNT(*) FROM meta").fetchone()

    def connection(self) -> sqlite3.Connection:
        """This thread's connection, for modules that keep their own tables in the same file (sweeps)."""
        return self._conn()

    def close(self) -> None:
        """Close this thread's connection (others close when their thread ends)."""
        conn = getattr(self._local, "conn", None)
        if conn is not None:
            conn.close()
            self._local.conn = None

    @contextmanager
    def _write(self) -> Iterator[sqlite3.Connection]:
        """One write transaction; BEGIN IMMEDIATE takes the write lock up front so it cannot deadlock later."""
        conn = self._conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            yield conn
        except BaseException:
            try:
                conn.execute("ROLLBACK")
            except sqlite3.OperationalError:
                pass  # SQLite already rolled back (a full disk does that): the original error is what matters
            raise
        conn.execute("COMMIT")

    def _init_schema(self) -> None:
        check_integrity(self.path)
        conn = self._conn()
        if conn.execute("PRAGMA journal_mode").fetchone()[0].lower() != "wal":
            conn.execute("PRAGMA journal_mode = WAL")
        # executescript commits any open transaction first, so the script brings its own BEGIN/COMMIT.
        conn.executescript(f"BEGIN IMMEDIATE; {_SCHEMA} INSERT OR IGNORE INTO meta (key, value) "
                           f"VALUES ('schema_version', '{SCHEMA_VERSION}'); COMMIT;")
        self._add_missing_columns(conn)
        # A write that changes nothing, rolled back: a file SQLite opened read-only (mode 444) passes every
        # statement above when the schema exists, and would only fail at the first real write.
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.execute("UPDATE meta SET value = value WHERE key = 'schema_version'")
        finally:
            conn.execute("ROLLBACK")

    @staticmethod
    def _add_missing_columns(conn: sqlite3.Connection) -> None:
        """Columns added after a database was first created (additive migrations, safe to race)."""
        for column, kind in _ADDED_RUN_COLUMNS:
            present = {row[1] for row in conn.execute("PRAGMA table_info(runs)")}
            if column not in present:
                try:
                    conn.execute(f"ALTER TABLE runs ADD COLUMN {column} {kind}")
                except sqlite3.OperationalError as exc:  # another process added it a moment ago
                    if "duplicate column" not in str(exc):
                        raise

    # ------------------------------------------------------------------ runs: writes
    def create_run(
        self,
        config: PPOConfig,
        name: str,
        *,
        source: str = "cli",
        executor: str = "inline",
        status: str = "queued",
        group_id: int | None = None,
        parent_run_id: int | None = None,
        parent_checkpoint: str | None = None,
        resume_from: Path | str | None = None,
        owner_pid: int | None = None,
        owner_manager: str | None = None,
    ) -> int:
        """Insert a run (not started) and return its id. ``name`` must be a safe, unused run name.

        The CLI calls ``create_run(cfg, name)`` then ``ppo_core.runs.execute_run(home, run_id)``;
        ``owner_pid`` (default: this process) tells dashboards the run is looked after by a live process;
        ``owner_manager`` is the token of the RunManager that will start it (None: none, e.g. the CLI).
        """
        check_run_name(name)
        if source not in SOURCES:
            raise StoreError(f"source={quote(source)} is not allowed: one of {', '.join(SOURCES)}")
        if status not in ACTIVE_STATUSES:
            raise StoreError(f"status={quote(status)} is not allowed for a new run: 'queued' or 'running'")
        owner_pid = os.getpid() if owner_pid is None else owner_pid
        now = time.time()
        with self._write() as conn:
            if conn.execute("SELECT 1 FROM runs WHERE name = ?", (name,)).fetchone():
                raise StoreError(f"run name {name!r} is already taken; choose another or delete that run")
            cur = conn.execute(
                "INSERT INTO runs (name, env_id, config, total_timesteps, status, created, queued, group_id, "
                "parent_run_id, parent_checkpoint, executor, source, owner_pid, owner_start, owner_manager, host,"
                " resume_from, heartbeat) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (name, config.env_id, _dumps(config.to_dict()), config.total_timesteps, status, now, now,
                 group_id, parent_run_id, parent_checkpoint, executor, source, owner_pid,
                 process_identity(owner_pid), owner_manager, socket.gethostname(), self._relative(resume_from),
                 now),
            )
            run_id = int(cur.lastrowid)
            self._event(conn, run_id, "status", f"created ({status})", 0, {"status": status})
        return run_id

    def next_group_id(self) -> int:
        row = self._conn().execute("SELECT COALESCE(MAX(group_id), 0) + 1 FROM runs").fetchone()
        return int(row[0])

    def update_run(self, run_id: int, **columns: Any) -> None:
        """Set columns of one run (no status bookkeeping; see set_status for that)."""
        if not columns:
            return
        if "config" in columns and not isinstance(columns["config"], str):
            columns["config"] = _dumps(columns["config"])
        if "resume_from" in columns:
            columns["resume_from"] = self._relative(columns["resume_from"])
        assignments = ", ".join(f"{key} = ?" for key in columns)
        with self._write() as conn:
            conn.execute(f"UPDATE runs SET {assignments} WHERE id = ?", (*columns.values(), run_id))

    def set_status(self, run_id: int, status: str, message: str | None = None, *,
                   expect: Sequence[str] | None = None, **columns: Any) -> bool:
        """Change a run's status (and other columns) and record a status event, in one transaction.

        With ``expect``, only if the current status is one of those (returns False otherwise): this is how
        two processes avoid both claiming the same queued run.
        """
        now = time.time()
        columns = {"status": status, "message": message, **columns}
        if "resume_from" in columns:
            columns["resume_from"] = self._relative(columns["resume_from"])
        if status in FINISHED_STATUSES:
            columns.setdefault("ended", now)
        assignments = ", ".join(f"{key} = ?" for key in columns)
        where, params = "id = ?", [run_id]
        if expect is not None:
            where += f" AND status IN ({', '.join('?' for _ in expect)})"
            params += list(expect)
        with self._write() as conn:
            cur = conn.execute(f"UPDATE runs SET {assignments} WHERE {where}", (*columns.values(), *params))
            if cur.rowcount == 0:
                return False
            step = conn.execute("SELECT global_step FROM runs WHERE id = ?", (run_id,)).fetchone()[0]
            text = status if not message else f"{status}: {message}"
            self._event(conn, run_id, "status", text, step, {"status": status})
        return True

    def request_stop(self, run_id: int, value: int = 1) -> None:
        """Raise the stop flag that the process running ``run_id`` polls (works for CLI runs too).

        ``value`` 1 = the user's stop (ends "stopped"), 2 = the server is shutting down (ends "interrupted").
        """
        with self._write() as conn:
            # The first reason wins: a user's stop followed by a server shutdown still ends "stopped".
            conn.execute("UPDATE runs SET stop_requested = ? WHERE id = ? AND stop_requested = 0",
                         (int(value), run_id))

    def stop_flag_value(self, run_id: int) -> int:
        row = self._conn().execute("SELECT stop_requested FROM runs WHERE id = ?", (run_id,)).fetchone()
        return int(row[0]) if row else 0

    def heartbeat(self, run_id: int) -> None:
        with self._write() as conn:
            conn.execute("UPDATE runs SET heartbeat = ? WHERE id = ?", (time.time(), run_id))

    def delete_run(self, run_id: int) -> None:
        """Remove a run's rows and its folder. Refuses while the run is queued or running."""
        run = self.get_run(run_id)
        if run["status"] in ACTIVE_STATUSES:
            raise StoreError(f"run {run['name']!r} is {run['status']}; stop it before deleting it")
        folder = run_dir(self.home, run["name"])  # validated: never outside the home
        with self._write() as conn:
            for table in ("episodes", "metrics", "events", "checkpoints", "live_changes", "weight_loads",
                          "evaluations"):
                conn.execute(f"DELETE FROM {table} WHERE run_id = ?", (run_id,))
            conn.execute("DELETE FROM runs WHERE id = ?", (run_id,))
        if folder.is_dir():
            import shutil

            shutil.rmtree(folder)

    # ------------------------------------------------------------------ live changes
    def add_live_change(self, run_id: int, changes: dict[str, Any]) -> None:
        with self._write() as conn:
            conn.execute("INSERT INTO live_changes (run_id, changes, requested) VALUES (?, ?, ?)",
                         (run_id, _dumps(changes), time.time()))

    def take_live_changes(self, run_id: int) -> dict[str, Any]:
        """Pending changes merged in request order (later wins), marked taken so they come back only once."""
        conn = self._conn()
        # A read first: the common case (nothing pending) must not take the write lock.
        if not conn.execute("SELECT 1 FROM live_changes WHERE run_id = ? AND taken IS NULL LIMIT 1",
                            (run_id,)).fetchone():
            return {}
        merged: dict[str, Any] = {}
        with self._write() as conn:
            rows = conn.execute("SELECT id, changes FROM live_changes WHERE run_id = ? AND taken IS NULL "
                                "ORDER BY id", (run_id,)).fetchall()
            for row in rows:
                merged.update(json.loads(row["changes"]))
            conn.execute("UPDATE live_changes SET taken = ? WHERE run_id = ? AND taken IS NULL",
                         (time.time(), run_id))
        return merged

    # ------------------------------------------------------------------ weight loads (PBT's in-process copy)
    def add_weight_load(self, run_id: int, checkpoint: Path | str, changes: dict[str, Any] | None = None,
                        data: dict[str, Any] | None = None) -> int:
        """Ask running run ``run_id`` to load ``checkpoint``'s weights at its next update (then apply the live
        ``changes``); ``data`` is echoed in the trainer's ``weights_loaded`` / ``load_rejected`` event. Returns
        the request id (the events carry it as ``data["request_id"]``)."""
        with self._write() as conn:
            cur = conn.execute("INSERT INTO weight_loads (run_id, checkpoint, changes, data, requested) "
                               "VALUES (?, ?, ?, ?, ?)", (run_id, self._relative(checkpoint), _dumps(changes or {}),
                                                          _dumps(data or {}), time.time()))
            return int(cur.lastrowid)

    def take_weight_load(self, run_id: int) -> dict[str, Any] | None:
        """The newest pending load request of ``run_id`` (id, checkpoint as an absolute path, changes, data),
        marked taken so it comes back only once; older pending ones are superseded (marked cancelled)."""
        conn = self._conn()
        if not conn.execute("SELECT 1 FROM weight_loads WHERE run_id = ? AND taken IS NULL LIMIT 1",
                            (run_id,)).fetchone():
            return None  # the common case, every update: a read, no write lock
        with self._write() as conn:
            rows = conn.execute("SELECT * FROM weight_loads WHERE run_id = ? AND taken IS NULL ORDER BY id",
                                (run_id,)).fetchall()
            if not rows:
                return None
            now = time.time()
            conn.execute("UPDATE weight_loads SET taken = ?, cancelled = 1 WHERE run_id = ? AND taken IS NULL "
                         "AND id < ?", (now, run_id, rows[-1]["id"]))
            conn.execute("UPDATE weight_loads SET taken = ? WHERE id = ?", (now, rows[-1]["id"]))
        return self._weight_load_row(rows[-1])

    def cancel_weight_load(self, request_id: int) -> bool:
        """Withdraw a request nobody has taken yet; False if it was taken (its outcome event is coming)."""
        with self._write() as conn:
            cur = conn.execute("UPDATE weight_loads SET taken = ?, cancelled = 1 WHERE id = ? AND taken IS NULL",
                               (time.time(), int(request_id)))
            return cur.rowcount == 1

    def release_weight_load(self, request_id: int) -> None:
        """Put a taken request back (the Ray bridge could not deliver it); a cancelled one stays cancelled."""
        with self._write() as conn:
            conn.execute("UPDATE weight_loads SET taken = NULL WHERE id = ? AND cancelled = 0", (int(request_id),))

    def weight_load(self, request_id: int) -> dict[str, Any] | None:
        """One request's row (``taken`` None while pending, ``cancelled`` bool), or None."""
        row = self._conn().execute("SELECT * FROM weight_loads WHERE id = ?", (int(request_id),)).fetchone()
        return self._weight_load_row(row) if row else None

    def _weight_load_row(self, row: sqlite3.Row) -> dict[str, Any]:
        item = dict(row)
        item["checkpoint"] = self._absolute(item["checkpoint"])
        item["changes"], item["data"] = json.loads(item["changes"]), json.loads(item["data"])
        item["cancelled"] = bool(item["cancelled"])
        return item

    # ------------------------------------------------------------------ curve writes (used by StoreSink)
    def write_update(self, run_id: int, episodes: Sequence[EpisodeRecord], record: UpdateRecord | None) -> None:
        """Episodes since the last call plus one update's metrics and the run summary: one transaction."""
        with self._write() as conn:
            self._insert_episodes(conn, run_id, episodes)
            if record is None:
                return
            values = [_finite_or_none(v) if isinstance(v, float) else v
                      for v in (getattr(record, name) for name in METRIC_FIELDS)]
            conn.execute(
                f"INSERT INTO metrics (run_id, {_METRIC_COLUMNS_SQL}, extra) "
                f"VALUES (?, {', '.join('?' for _ in METRIC_FIELDS)}, ?)",
                (run_id, *values, _dumps(record.extra or {})),
            )
            mean = _finite_or_none(record.mean_return_100)
            # a window still holding a fork parent's / PBT donor's episodes ranks the run but is not its best
            best = None if (record.extra or {}).get("borrowed_returns") else mean
            # The run's own speed: all its steps over all its training time (evaluations excluded), not the
            # last update's, which a moment's load (a browser redrawing charts) dips.
            sps = record.global_step / record.wall_time if record.wall_time and record.wall_time > 0 else record.sps
            conn.execute(
                "UPDATE runs SET global_step = ?, last_mean_return = ?, sps = ?, updated = ?, heartbeat = ?, "
                f"best_mean_return = {_RAISE_BEST_SQL} WHERE id = ?",
                (record.global_step, mean, _finite_or_none(sps), time.time(), time.time(),
                 best, best, best, run_id),
            )

    @staticmethod
    def _insert_episodes(conn: sqlite3.Connection, run_id: int, episodes: Sequence[EpisodeRecord]) -> None:
        conn.executemany(
            "INSERT INTO episodes (run_id, episode, global_step, wall_time, ret, length) VALUES (?, ?, ?, ?, ?, ?)",
            [(run_id, e.episode, e.global_step, e.wall_time, _finite_or_none(e.ret), e.length) for e in episodes],
        )

    def truncate_after(self, run_id: int, global_step: int) -> None:
        """Forget curve rows after ``global_step``: a resumed run re-plays from its checkpoint's step, so
        rows written after that checkpoint would otherwise appear twice."""
        with self._write() as conn:
            conn.execute("DELETE FROM episodes WHERE run_id = ? AND global_step > ?", (run_id, global_step))
            conn.execute("DELETE FROM metrics WHERE run_id = ? AND global_step > ?", (run_id, global_step))
            # The periodic evaluations of the replayed steps are part of the curve (checkpoint ones stay).
            conn.execute("DELETE FROM evaluations WHERE run_id = ? AND source = 'training' AND global_step > ?",
                         (run_id, global_step))
            conn.execute("UPDATE runs SET best_mean_return = (SELECT MAX(mean_return_100) FROM metrics "
                         "WHERE run_id = ?) WHERE id = ?", (run_id, run_id))

    def record_checkpoint(self, run_id: int, record: CheckpointRecord) -> None:
        with self._write() as conn:
            conn.execute(
                "INSERT INTO checkpoints (run_id, kind, path, global_step, mean_return_100, created) "
                "VALUES (?, ?, ?, ?, ?, ?) ON CONFLICT (run_id, kind) DO UPDATE SET path = excluded.path, "
                "global_step = excluded.global_step, mean_return_100 = excluded.mean_return_100, "
                "created = excluded.created",
                (run_id, record.kind, self._relative(record.path), record.global_step,
                 _finite_or_none(record.mean_return_100), time.time()),
            )
            # A checkpoint written at a stop covers episodes that finished after the last update: let the
            # run's summary agree with it (the runs table showed a best below its own final checkpoint).
            mean = _finite_or_none(record.mean_return_100)
            if mean is not None:
                conn.execute(f"UPDATE runs SET last_mean_return = ?, best_mean_return = {_RAISE_BEST_SQL} "
                             "WHERE id = ? AND global_step <= ?", (mean, mean, mean, mean, run_id, record.global_step))

    def record_event(self, run_id: int, kind: str, message: str, global_step: int | None = None,
                     data: dict[str, Any] | None = None) -> None:
        with self._write() as conn:
            self._event(conn, run_id, kind, message, global_step, data or {})
            if kind == "hparam_change" and (data or {}).get("changes"):
                # Keep the stored config current, so a resume or a fork continues with the changed values.
                row = conn.execute("SELECT config FROM runs WHERE id = ?", (run_id,)).fetchone()
                if row:
                    config = json.loads(row["config"])
                    config.update(data["changes"])
                    conn.execute("UPDATE runs SET config = ? WHERE id = ?", (_dumps(config), run_id))

    @staticmethod
    def _event(conn: sqlite3.Connection, run_id: int, kind: str, message: str, global_step: int | None,
               data: dict[str, Any]) -> None:
        conn.execute("INSERT INTO events (run_id, kind, message, global_step, data, created) VALUES (?, ?, ?, ?, ?, ?)",
                     (run_id, kind, message, global_step, _dumps(data), time.time()))

    # ------------------------------------------------------------------ evaluations
    def record_evaluation(self, record: EvaluationRecord, run_id: int | None = None,
                          checkpoint_sha256: str | None = None) -> int:
        """Keep one evaluation (see :class:`EvaluationRecord`); returns its id. ``checkpoint_sha256`` is the
        evaluated file's content hash (``ppo_core.sharing.kept_evaluations.file_sha256``): what a later reader
        matches, so an overwritten latest.pt is never shown with its old score."""
        with self._write() as conn:
            cur = conn.execute(
                "INSERT INTO evaluations (run_id, checkpoint, checkpoint_sha256, checkpoint_kind, global_step, "
                "env_id, seed, episodes, deterministic, returns, lengths, mean, std, seconds, source, "
                "code_version, created) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (run_id, self._relative(record.checkpoint), checkpoint_sha256, record.checkpoint_kind,
                 int(record.global_step), record.env_id, int(record.seed), record.episodes,
                 int(bool(record.deterministic)), _dumps([_finite_or_none(r) for r in record.returns]),
                 _dumps([int(n) for n in record.lengths]), _finite_or_none(record.mean),
                 _finite_or_none(record.std), _finite_or_none(record.seconds), record.source,
                 record.code_version, time.time()))
            return int(cur.lastrowid)

    def evaluations(self, run_id: int | None = None, *, checkpoint_sha256: str | None = None,
                    source: str | None = None, episodes: int | None = None, seed: int | None = None,
                    deterministic: bool | None = None) -> list[dict[str, Any]]:
        """Kept evaluations, oldest first, filtered by any of the arguments given. Each row: id, run_id,
        checkpoint (absolute path or None), checkpoint_sha256, checkpoint_kind, global_step, env_id, seed,
        episodes, deterministic (bool), returns / lengths (lists), mean, std, seconds, source, code_version,
        created."""
        clauses, params = [], []
        for column, value in (("run_id", run_id), ("checkpoint_sha256", checkpoint_sha256), ("source", source),
                              ("episodes", episodes), ("seed", seed)):
            if value is not None:
                clauses.append(f"{column} = ?")
                params.append(value)
        if deterministic is not None:
            clauses.append("deterministic = ?")
            params.append(int(bool(deterministic)))
        where = f" WHERE {' AND '.join(clauses)}" if clauses else ""
        rows = self._conn().execute(f"SELECT * FROM evaluations{where} ORDER BY id", params)
        return [self._evaluation_row(row) for row in rows]

    def latest_evaluation(self, checkpoint_sha256: str, *, episodes: int | None = None, seed: int | None = None,
                          deterministic: bool | None = True) -> dict[str, Any] | None:
        """The newest kept evaluation of the file with this content hash (any copy of it), or None."""
        rows = self.evaluations(checkpoint_sha256=checkpoint_sha256, episodes=episodes, seed=seed,
                                deterministic=deterministic)
        return rows[-1] if rows else None

    def _evaluation_row(self, row: sqlite3.Row) -> dict[str, Any]:
        item = dict(row)
        item["deterministic"] = bool(item["deterministic"])
        item["returns"] = json.loads(item["returns"])
        item["lengths"] = json.loads(item["lengths"])
        if item["checkpoint"] is not None:
            item["checkpoint"] = str(self._absolute(item["checkpoint"]))
        return item

    # ------------------------------------------------------------------ reads
    def list_runs(self, status: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """Every run, newest first, with the columns in SUMMARY_COLUMNS (no config, no traceback)."""
        sql = f"SELECT {', '.join(SUMMARY_COLUMNS)} FROM runs"
        params: list[Any] = []
        if status:
            sql += f" WHERE status IN ({', '.join('?' for _ in status)})"
            params = list(status)
        return [dict(row) for row in self._conn().execute(sql + " ORDER BY id DESC", params)]

    def get_run(self, run_id: int) -> dict[str, Any]:
        """Every column of one run; ``config`` is a dict. Unknown id -> StoreError."""
        row = self._conn().execute("SELECT * FROM runs WHERE id = ?", (int(run_id),)).fetchone()
        if row is None:
            raise StoreError(f"run_id={run_id!r} is not allowed: no such run in {self.path}")
        run = dict(row)
        run["config"] = json.loads(run["config"])
        return run

    def lifecycle_rows(self) -> list[dict[str, Any]]:
        """Queued and running runs with the process bookkeeping needed to tell live ones from abandoned ones."""
        rows = self._conn().execute(
            "SELECT id, name, status, pid, pid_start, owner_pid, owner_start, owner_manager, host, heartbeat, queued "
            "FROM runs "
            f"WHERE status IN ({', '.join(repr(s) for s in ACTIVE_STATUSES)}) ORDER BY queued, id")
        return [dict(row) for row in rows]

    def find_run(self, name: str) -> dict[str, Any] | None:
        row = self._conn().execute("SELECT id FROM runs WHERE name = ?", (name,)).fetchone()
        return self.get_run(row[0]) if row else None

    def config(self, run_id: int) -> PPOConfig:
        return PPOConfig.from_dict(self.get_run(run_id)["config"], validate=False)

    def episodes(self, run_id: int, since_step: int = -1) -> list[dict[str, Any]]:
        """Episodes that ended after ``since_step`` (pass the last global_step you have), in order."""
        rows = self._conn().execute(
            f"SELECT {', '.join(EPISODE_FIELDS)} FROM episodes WHERE run_id = ? AND global_step > ? "
            "ORDER BY global_step, episode", (run_id, since_step))
        return [dict(row) for row in rows]

    def metrics(self, run_id: int, since_step: int = -1) -> list[dict[str, Any]]:
        """Update rows after ``since_step``, in order; every UpdateRecord field, ``extra`` as a dict."""
        rows = self._conn().execute(
            f"SELECT {_METRIC_COLUMNS_SQL}, extra FROM metrics WHERE run_id = ? AND global_step > ? "
            "ORDER BY global_step", (run_id, since_step))
        out = []
        for row in rows:
            item = dict(row)
            item["extra"] = json.loads(item["extra"] or "{}")
            out.append(item)
        return out

    def events(self, run_id: int, kinds: Sequence[str] | None = None) -> list[dict[str, Any]]:
        """Events in order (``data`` as a dict); optionally only some kinds, e.g. ("hparam_change",)."""
        sql, params = "SELECT id, kind, message, global_step, data, created FROM events WHERE run_id = ?", [run_id]
        if kinds:
            sql += f" AND kind IN ({', '.join('?' for _ in kinds)})"
            params += list(kinds)
        out = []
        for row in self._conn().execute(sql + " ORDER BY id", params):
            item = dict(row)
            item["data"] = json.loads(item["data"])
            out.append(item)
        return out

    def checkpoints(self, run_id: int) -> list[dict[str, Any]]:
        """The newest checkpoint of each kind: kind, path (absolute), global_step, mean_return_100, created,
        exists (the file may have been removed by hand)."""
        rows = self._conn().execute(
            "SELECT kind, path, global_step, mean_return_100, created FROM checkpoints WHERE run_id = ? "
            "ORDER BY CASE kind WHEN 'latest' THEN 0 WHEN 'best' THEN 1 ELSE 2 END", (run_id,))
        out = []
        for row in rows:
            item = dict(row)
            path = self._absolute(item["path"])
            item["path"], item["exists"] = str(path), path.is_file()
            out.append(item)
        return out

    def metrics_csv(self, run_id: int) -> str:
        """All of a run's metrics as CSV text (one row per update; extra fields as extra.<name> columns)."""
        rows = self.metrics(run_id)
        extra_keys = sorted({key for row in rows for key in row["extra"]})
        buffer = io.StringIO()
        writer = csv.writer(buffer, lineterminator="\n")
        writer.writerow([*METRIC_FIELDS, *(f"extra.{key}" for key in extra_keys)])
        for row in rows:
            writer.writerow([("" if row[n] is None else row[n]) for n in METRIC_FIELDS]
                            + [row["extra"].get(key, "") for key in extra_keys])
        return buffer.getvalue()

    # ------------------------------------------------------------------ paths
    def _relative(self, path: Path | str | None) -> str | None:
        """Paths inside the home are stored relative to it, so a moved home keeps working."""
        if path is None:
            return None
        path = Path(path)
        path = (path if path.is_absolute() else self.home / path).resolve()
        try:
            return str(path.relative_to(self.home))
        except ValueError:
            return str(path)

    def _absolute(self, stored: str) -> Path:
        path = Path(stored)
        return path if path.is_absolute() else self.home / path

    def resolve_path(self, stored: str | None) -> Path | None:
        return None if stored is None else self._absolute(stored)


class StoreSink:
    """A :class:`ppo_core.common.records.Sink` writing everything a run reports into the store.

    Episodes are buffered and written together with the next update's metrics (one transaction per update);
    a buffer older than ``flush_every`` seconds is written on its own so long rollouts still show episodes.
    """

    def __init__(self, store: RunStore, run_id: int, flush_every: float = 1.0) -> None:
        self.store = store
        self.run_id = run_id
        self.flush_every = flush_every
        self._pending: list[EpisodeRecord] = []
        self._last_flush = time.monotonic()

    def on_start(self, config: dict[str, Any], run_dir: Path, resumed_from_step: int) -> None:
        self.store.truncate_after(self.run_id, resumed_from_step)
        self.store.update_run(self.run_id, global_step=resumed_from_step)
        if resumed_from_step:
            self.store.record_event(self.run_id, "resumed", f"continuing from step {resumed_from_step}",
                                    resumed_from_step, {"step": resumed_from_step})

    def on_episodes(self, episodes: list[EpisodeRecord]) -> None:
        self._pending.extend(episodes)
        if time.monotonic() - self._last_flush >= self.flush_every:
            self._flush(None)

    def on_update(self, record: UpdateRecord) -> None:
        self._flush(record)

    def on_checkpoint(self, record: CheckpointRecord) -> None:
        self.store.record_checkpoint(self.run_id, record)
        if record.evaluation is not None:  # the run's own evaluation of exactly this file's weights

            kept = dataclasses.replace(record.evaluation, checkpoint=str(record.path), checkpoint_kind=record.kind)
            self.store.record_evaluation(kept, self.run_id, file_sha256(record.path))

    def on_event(self, kind: str, message: str, global_step: int, data: dict[str, Any]) -> None:
        self.store.record_event(self.run_id, kind, message, global_step, data)

    def on_evaluation(self, record: EvaluationRecord) -> None:
        sha = None
        if record.checkpoint is not None:

            sha = file_sha256(record.checkpoint)
        self.store.record_evaluation(record, self.run_id, sha)

    def on_end(self, result: TrainResult) -> None:
        self._flush(None)

    def flush(self) -> None:
        """Write buffered episodes now (the trainer raised, so on_end will not come)."""
        self._flush(None)

    def _flush(self, record: UpdateRecord | None) -> None:
        if self._pending or record is not None:
            self.store.write_update(self.run_id, self._pending, record)
        self._pending = []
        self._last_flush = time.monotonic()

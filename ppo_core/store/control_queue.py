"""The run store's control queue: what steers a running run from outside its process (the stop flag, the
    heartbeat, live hyperparameter changes, PBT's weight-load requests), written by the dashboard or a CLI and
    polled by the process that trains (runs/control.py).
"""

from __future__ import annotations

import json
import sqlite3
import time
from pathlib import Path
from typing import Any

from ppo_core.store.database import (
    StoreDatabase,
    dumps_json,
)


class ControlQueue(StoreDatabase):
    """The run store's control queue: what steers a running run from outside its process (the stop flag, the
    heartbeat, live hyperparameter changes, PBT's weight-load requests), written by the dashboard or a CLI and
    polled by the process that trains (runs/control.py)."""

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

    def add_live_change(self, run_id: int, changes: dict[str, Any]) -> None:
        with self._write() as conn:
            conn.execute("INSERT INTO live_changes (run_id, changes, requested) VALUES (?, ?, ?)",
                         (run_id, dumps_json(changes), time.time()))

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

    def add_weight_load(self, run_id: int, checkpoint: Path | str, changes: dict[str, Any] | None = None,
                        data: dict[str, Any] | None = None) -> int:
        """Ask running run ``run_id`` to load ``checkpoint``'s weights at its next update (then apply the live
        ``changes``); ``data`` is echoed in the trainer's ``weights_loaded`` / ``load_rejected`` event. Returns
        the request id (the events carry it as ``data["request_id"]``)."""
        with self._write() as conn:
            cur = conn.execute("INSERT INTO weight_loads (run_id, checkpoint, changes, data, requested) "
                               "VALUES (?, ?, ?, ?, ?)", (run_id, self._relative(checkpoint), dumps_json(changes or {}),
                                                          dumps_json(data or {}), time.time()))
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

"""The run store's kept evaluations: each deterministic evaluation of a checkpoint file, keyed by the file's
    content hash, so a page shows a score without recomputing and never shows one for a file that changed.
"""

from __future__ import annotations

import json
import sqlite3
import time
from typing import Any

from ppo_core.common.records import (
    EvaluationRecord,
)
from ppo_core.store.database import (
    StoreDatabase,
    dumps_json,
    finite_or_none,
)


class EvaluationLog(StoreDatabase):
    """The run store's kept evaluations: each deterministic evaluation of a checkpoint file, keyed by the file's
    content hash, so a page shows a score without recomputing and never shows one for a file that changed."""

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
                 int(bool(record.deterministic)), dumps_json([finite_or_none(r) for r in record.returns]),
                 dumps_json([int(n) for n in record.lengths]), finite_or_none(record.mean),
                 finite_or_none(record.std), finite_or_none(record.seconds), record.source,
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

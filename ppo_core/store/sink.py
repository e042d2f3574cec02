"""StoreSink: what a training run reports (episodes, updates, checkpoints, events, evaluations), written into
the run store as it happens, so every page and process sees the run live.
"""

from __future__ import annotations

import dataclasses
import time
from pathlib import Path
from typing import Any

from ppo_core.common.file_hash import file_sha256
from ppo_core.common.records import (
    CheckpointRecord,
    EpisodeRecord,
    EvaluationRecord,
    TrainResult,
    UpdateRecord,
)
from ppo_core.store.run_store import RunStore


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

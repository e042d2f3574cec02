"""Per-run columns of episodes and metrics that grow as new rows arrive from the store.

The Live page keeps one :class:`RunSeries` per shown run in ``st.session_state`` and asks the store only for
rows after :attr:`RunSeries.episode_cursor` / :attr:`RunSeries.metric_cursor`, so a refresh every second
costs the new rows, not the whole history of a run of millions of steps.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from ppo_core.common.records import DIAGNOSTIC_NAMES

XAxis = Literal["steps", "episodes", "wall time"]
X_AXES: tuple[XAxis, ...] = ("steps", "episodes", "wall time")

EPISODE_COLUMNS = ("episode", "global_step", "wall_time", "ret", "length")
METRIC_COLUMNS = ("update", "global_step", "wall_time", *DIAGNOSTIC_NAMES, "mean_return_100")

# Names the store might use for the same value (a column called "return" cannot be a Python field name).
_ALIASES = {"ret": ("ret", "return", "episode_return"), "episode": ("episode", "episode_index", "index")}


def _value(row: Any, name: str) -> Any:
    """Read ``name`` from a mapping, an sqlite3.Row or a record object; None when absent."""
    for key in _ALIASES.get(name, (name,)):
        if isinstance(row, Mapping):
            if key in row:
                return row[key]
        elif hasattr(row, "keys") and key in row.keys():  # sqlite3.Row
            return row[key]
        elif hasattr(row, key):
            return getattr(row, key)
    return None


def _column(rows: Sequence[Any], name: str) -> np.ndarray:
    values = [_value(r, name) for r in rows]
    return np.array([np.nan if v is None else float(v) for v in values], dtype=float)


@dataclass
class RunSeries:
    """All episodes and update metrics of one run seen so far, as float columns."""

    run_id: int
    episodes: dict[str, np.ndarray] = field(default_factory=lambda: {c: np.empty(0) for c in EPISODE_COLUMNS})
    metrics: dict[str, np.ndarray] = field(default_factory=lambda: {c: np.empty(0) for c in METRIC_COLUMNS})

    # ------------------------------------------------------------------ incremental loading
    @property
    def episode_cursor(self) -> int:
        """``since_step`` for the next episodes query. One step back so that episodes finishing on the same
        vector step but written a moment later are not missed; duplicates are dropped by index."""
        steps = self.episodes["global_step"]
        return int(steps[-1]) - 1 if len(steps) else -1

    @property
    def metric_cursor(self) -> int:
        steps = self.metrics["global_step"]
        return int(steps[-1]) - 1 if len(steps) else -1

    def add_episodes(self, rows: Sequence[Any]) -> int:
        """Append rows newer than the last seen episode index; return how many were new."""
        self.episodes, added = self._appended(self.episodes, EPISODE_COLUMNS, rows, order_by="episode")
        return added

    def add_metrics(self, rows: Sequence[Any]) -> int:
        """Append rows newer than the last seen update number; return how many were new."""
        self.metrics, added = self._appended(self.metrics, METRIC_COLUMNS, rows, order_by="update")
        return added

    @staticmethod
    def _appended(table: dict[str, np.ndarray], columns: Iterable[str], rows: Sequence[Any],
                  order_by: str) -> tuple[dict[str, np.ndarray], int]:
        """A new table with the new rows (the old one is left as it was): one series is shared by every
        browser tab, so a tab drawing it while another appends must see whole rows, never some columns
        longer than others."""
        if not rows:
            return table, 0
        new = {c: _column(rows, c) for c in columns}
        keys = new[order_by]
        last = table[order_by][-1] if len(table[order_by]) else -np.inf
        keep = ~(keys <= last)  # NaN keys (a store without the column) are kept, never silently dropped
        if not keep.any():
            return table, 0
        return {c: np.concatenate([table[c], new[c][keep]]) for c in table}, int(keep.sum())

    # ------------------------------------------------------------------ views
    @property
    def num_episodes(self) -> int:
        return len(self.episodes["ret"])

    def episode_x(self, axis: XAxis) -> np.ndarray:
        """The x coordinate of each episode on the chosen axis (wall time in minutes)."""
        if axis == "episodes":
            return np.arange(1, self.num_episodes + 1, dtype=float)
        if axis == "wall time":
            return self.episodes["wall_time"] / 60.0
        return self.episodes["global_step"]

    def metric_x(self, axis: XAxis) -> np.ndarray:
        """The x coordinate of each update on the chosen axis (episodes = how many had ended by then)."""
        steps = self.metrics["global_step"]
        if axis == "episodes":
            return np.searchsorted(self.episodes["global_step"], steps, side="right").astype(float)
        if axis == "wall time":
            return self.metrics["wall_time"] / 60.0
        return steps

    def steps_to_x(self, steps: Sequence[float], axis: XAxis) -> np.ndarray:
        """Map global steps (e.g. of events) to the chosen axis, interpolating between recorded points."""
        steps = np.asarray(steps, dtype=float)
        if axis == "steps":
            return steps
        if axis == "episodes":
            return np.searchsorted(self.episodes["global_step"], steps, side="right").astype(float)
        known_steps, known_wall = self.metrics["global_step"], self.metrics["wall_time"]
        if not len(known_steps):
            known_steps, known_wall = self.episodes["global_step"], self.episodes["wall_time"]
        if not len(known_steps):
            return np.zeros_like(steps)
        return np.interp(steps, known_steps, known_wall) / 60.0


def axis_title(axis: XAxis) -> str:
    return {"steps": "environment steps", "episodes": "episodes", "wall time": "wall time (minutes)"}[axis]

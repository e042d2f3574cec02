"""A search trial trained on several seeds: each seed's score read from the store, the trial's the aggregate.

One seed's luck is not a hyperparameter's merit: a study that scores a trial by one run picks the config
whose seed happened to land early. With ``seeds: [0, 1, 2]`` every Optuna trial trains one run per seed (a
seed group, so Compare shows it like any group) and is scored by ``aggregate`` over the seeds' scores
(``iqm`` by default, ``ppo_core.sharing.stats``: robust to one lucky or collapsed seed).

Intermediate values line up with a single run's: the value at step ``s`` is, per seed, the first stored
100-episode mean at or after ``s`` (``time_to_solve``: the step it was solved at, else ``s`` itself, i.e.
the final score the trial would get if its budget were ``s``), aggregated once every seed has passed ``s``
(a seed that ended earlier keeps its last value). The pruner compares aggregates only.
"""

from __future__ import annotations

import statistics
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ppo_core.sharing.results import is_standard
from ppo_core.sharing.stats import iqm

#: aggregate: name -> function of the seeds' scores (a non-empty list of floats).
AGGREGATES: dict[str, Callable[[Sequence[float]], float]] = {
    "iqm": lambda values: float(iqm(np.asarray(values, dtype=float))),
    "mean": lambda values: float(statistics.fmean(values)),
    "median": lambda values: float(statistics.median(values)),
    "min": lambda values: float(min(values)),
    "max": lambda values: float(max(values)),
}
#: Statuses in which a run is over.
ENDED = ("completed", "stopped", "failed", "diverged", "interrupted", "pruned")


def aggregate(values: Sequence[float], how: str) -> float:
    """The trial's value from its seeds' values."""
    return AGGREGATES[how](list(values))


def solved_step(store: Any, run_id: int, threshold: float) -> int | None:
    """The first step at which the run's standard evaluation reached ``threshold`` (what ``stop_when_solved``
    ends a run on), or None."""
    steps = [int(row["global_step"]) for row in store.evaluations(run_id)
             if is_standard(row) and row["mean"] is not None and row["mean"] >= threshold]
    return min(steps) if steps else None


@dataclass
class SeedRun:
    """One seed of a trial: its run and what has been read of its curve."""

    run_id: int
    seed: int
    last_step: int = -1  # the newest metrics row read
    curve: list[tuple[int, float]] = field(default_factory=list)  # (step, 100-episode mean), non-None only
    status: str = "queued"
    decided_step: int = -1  # time_to_solve: evaluations up to here are decided (solved or not)
    solved_at: int | None = None

    @property
    def ended(self) -> bool:
        return self.status in ENDED

    def final_at(self, step: int) -> bool:
        """Whether the run's value at ``step`` is its final one: it completed (a run that stopped early because
        it was solved or reached its target keeps that score up to the budget) or its curve got there."""
        return self.status == "completed" or (self.ended and self.last_step >= step)


@dataclass
class GroupReader:
    """Reads a trial's seed runs from the store and answers "the value at step s" for each of them."""

    store: Any
    objective: str
    threshold: float | None = None  # time_to_solve: the env's solved threshold

    def refresh(self, seed_run: SeedRun) -> dict[str, Any]:
        """Read what is new of one seed's run; returns its row."""
        # The status first: a run seen ended has written its whole curve before (so none of it is missed).
        run = self.store.get_run(seed_run.run_id)
        for row in self.store.metrics(seed_run.run_id, since_step=seed_run.last_step):
            seed_run.last_step = int(row["global_step"])
            if row["mean_return_100"] is not None:
                seed_run.curve.append((seed_run.last_step, float(row["mean_return_100"])))
        if self.objective == "time_to_solve":
            self._read_evaluations(seed_run)
        seed_run.status = run["status"]
        return run

    def _read_evaluations(self, seed_run: SeedRun) -> None:
        assert self.threshold is not None
        rows = self.store.evaluations(seed_run.run_id)
        standard_steps = {int(r["global_step"]) for r in rows if is_standard(r)}
        for row in rows:
            step = int(row["global_step"])
            solved = is_standard(row) and row["mean"] is not None and row["mean"] >= self.threshold
            if solved and (seed_run.solved_at is None or step < seed_run.solved_at):
                seed_run.solved_at = step
            # A periodic evaluation that reached the threshold only nominates: undecided until the standard
            # evaluation of the same weights is kept.
            nominated = row["mean"] is not None and row["mean"] >= self.threshold and not is_standard(row)
            if not nominated or step in standard_steps:
                seed_run.decided_step = max(seed_run.decided_step, step)

    def value_at(self, seed_run: SeedRun, step: int) -> tuple[bool, float | None]:
        """(ready, value) of one seed at ``step``; ready False while its run has not got there yet."""
        if self.objective == "time_to_solve":
            if seed_run.solved_at is not None and seed_run.solved_at <= step:
                return True, float(seed_run.solved_at)
            # Not solved by ``step``: known once an evaluation at or past it is decided, or the run is over.
            return (True, float(step)) if seed_run.decided_step >= step or seed_run.final_at(step) else (False, None)
        for at, value in seed_run.curve:
            if at >= step:
                return True, value
        if seed_run.final_at(step):
            return True, seed_run.curve[-1][1] if seed_run.curve else None
        return False, None

    def group_value_at(self, seed_runs: Sequence[SeedRun], step: int, how: str) -> tuple[bool, float | None]:
        """(ready, aggregate) at ``step``: ready once every seed is; None if no seed has a value yet."""
        values = []
        for seed_run in seed_runs:
            ready, value = self.value_at(seed_run, step)
            if not ready:
                return False, None
            if value is not None:
                values.append(value)
        return True, aggregate(values, how) if values else None


def spread_text(values: Sequence[float]) -> str:
    """``min 180.2 / median 221.0 / max 250.3`` of a trial's seeds (one value: just it)."""
    if not values:
        return ""
    if len(values) == 1:
        return f"{values[0]:.1f}"
    return f"min {min(values):.1f} / median {statistics.median(values):.1f} / max {max(values):.1f}"

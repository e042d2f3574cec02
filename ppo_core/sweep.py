"""Sweeps: grid, random, Optuna and PBT searches over hyperparameters, each trial an ordinary run.

The implementation lives in :mod:`ppo_core.search` (one module per job; the file format is documented in
``ppo_core/search/spec.py``). This module keeps the public names importable from where they always were, and
``python -m ppo_core.sweep FILE`` (= ``python -m ppo_core sweep FILE``) runs :func:`sweep_main`.
"""

from __future__ import annotations

from ppo_core.search.cli import (
    EXIT_ABORTED,
    EXIT_BAD_INPUT,
    EXIT_OK,
    EXIT_RUNS_FAILED,
    build_parser,
    dry_run_lines,
    make_executor,
    sweep_main,
)
from ppo_core.search.grid import (
    NOT_STARTED_MESSAGE,
    SOLVED_WINDOW,
    best_run,
    launch_sweep,
    resume_grid,
    stop_sweep,
    sweep_table,
    time_to_solve,
)
from ppo_core.search.records import SweepStore, runner_alive
from ppo_core.search.runner import run_search
from ppo_core.search.spec import (
    EXECUTOR_NAMES,
    MAX_RUNS,
    METHODS,
    SWEEP_KEYS,
    OptunaSettings,
    PBTSettings,
    RandomParam,
    SweepSpec,
    Trial,
    load_sweep_file,
    parse_sweep,
)

__all__ = ["EXECUTOR_NAMES", "EXIT_ABORTED", "EXIT_BAD_INPUT", "EXIT_OK", "EXIT_RUNS_FAILED", "MAX_RUNS", "METHODS",
           "NOT_STARTED_MESSAGE", "SOLVED_WINDOW", "SWEEP_KEYS", "OptunaSettings", "PBTSettings", "RandomParam",
           "SweepSpec", "SweepStore", "Trial", "best_run", "build_parser", "dry_run_lines", "launch_sweep",
           "load_sweep_file", "make_executor", "parse_sweep", "resume_grid", "run_search", "runner_alive",
           "stop_sweep", "sweep_main", "sweep_table", "time_to_solve"]

if __name__ == "__main__":  # the guard the process executor's spawn needs
    raise SystemExit(sweep_main())

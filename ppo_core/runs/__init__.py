"""Background training runs: the run manager the dashboard drives, and execute_run for the CLI.

``get_manager(home)`` -> the process-wide :class:`RunManager`; ``execute_run(home, run_id)`` trains a stored
run in the current process with full lifecycle bookkeeping. Nothing here imports Streamlit.
"""

from __future__ import annotations

from ppo_core.runs.executors import EXECUTORS, Executor, RunHandle, make_executor
from ppo_core.runs.manager import FORK_FIXED_FIELDS, RESUMABLE_STATUSES, RunError, RunManager, get_manager
from ppo_core.runs.worker import execute_run

__all__ = ["EXECUTORS", "Executor", "FORK_FIXED_FIELDS", "RESUMABLE_STATUSES", "RunError", "RunHandle",
           "RunManager", "execute_run", "get_manager", "make_executor"]

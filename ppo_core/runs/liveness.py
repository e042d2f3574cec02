"""Telling a live run from a dead one, for every reader of the store (dashboard, CLI ``list``/``eval``, sweeps).

A run is "running" in the store because its process said so; if that process was killed (SIGKILL, a closed
terminal, a crashed server) nothing else will ever say otherwise. So whoever reads the store first checks
each running run's recorded process (pid + creation time, ``ppo_core.processes``) and marks the dead ones
``interrupted`` (resumable from latest.pt). A run whose process lives is never touched.
"""

from __future__ import annotations

import os
import socket
import time
from typing import Any

from ppo_core.processes import process_alive
from ppo_core.runs.control import held_here
from ppo_core.store import RunStore

#: A running run whose process cannot be checked (another host) is abandoned after this long without a heartbeat.
STALE_AFTER_S = 120.0


def abandoned_reason(run: dict[str, Any], now: float, *, host: str, reader_pid: int) -> str | None:
    """Why ``run`` (a ``lifecycle_rows`` row, status running) has no live process, or None if it may have one."""
    if run["host"] == host:
        if run["pid"] == reader_pid:
            return f"the server process that ran it (pid {run['pid']}) restarted"
        if not process_alive(run["pid"], run["pid_start"]):
            return f"the process running it (pid {run['pid']}) is gone; resume to continue from latest.pt"
        if run["pid_start"] is not None:
            return None  # the very process that started it still runs (a suspended laptop, a busy CLI run)
    # Another machine's process, or one we cannot identify: only its heartbeat can tell.
    heartbeat = run["heartbeat"]
    if heartbeat is None or now - heartbeat > STALE_AFTER_S:
        return f"no heartbeat from its process (pid {run['pid']}) for over {STALE_AFTER_S:.0f} s"
    return None


def mark_abandoned_runs(store: RunStore) -> list[int]:
    """Mark every running run of ``store`` whose process is gone ``interrupted``; return their ids.

    Runs this process itself executes (``control.hold_run``) are skipped. The change is conditional on the
    run still being "running", so two readers racing mark it once.
    """
    marked = []
    now, host, me = time.time(), socket.gethostname(), os.getpid()
    for run in store.lifecycle_rows():
        if run["status"] != "running" or held_here(store.home, run["id"]):
            continue
        reason = abandoned_reason(run, now, host=host, reader_pid=me)
        if reason and store.set_status(run["id"], "interrupted", reason, expect=("running",)):
            marked.append(run["id"])
    return marked

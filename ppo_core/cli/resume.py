"""``python -m ppo_core resume RUN``: continue a stopped or interrupted run from its last checkpoint.

Why on the command line too: a CLI run killed, out of disk or left by a lost second worker says "resume",
and before issue 21 only the dashboard could. A run is never silently started over: with no checkpoint to
continue from, the command says so and starts nothing; a damaged checkpoint is refused in one sentence.
"""

from __future__ import annotations

import argparse
import os
import time
from pathlib import Path
from typing import Any

import torch

from ppo_core.cli.common import BadInput
from ppo_core.cli.train import train_and_report
from ppo_core.common.paths import lab_home, run_dir
from ppo_core.common.processes import process_identity
from ppo_core.runs.manager import RESUMABLE_STATUSES
from ppo_core.store.checkpoint import CheckpointError, load_checkpoint
from ppo_core.store.liveness import mark_abandoned_runs
from ppo_core.store.run_store import RunStore


def find_run(store: Any, arg: str) -> dict[str, Any]:
    """The run named ``arg`` (else the run with that id); BadInput naming the lab home otherwise."""

    run = store.find_run(arg)
    if run is None and arg.isdigit():
        run = next((r for r in store.list_runs() if r["id"] == int(arg)), None)
        run = store.get_run(run["id"]) if run else None
    if run is None:
        raise BadInput(f"run={arg!r} is not allowed: no such run in {store.home} (`list` shows them)")
    return run


def resume_checkpoint(store: Any, run: dict[str, Any]) -> Path:
    """The checkpoint the run continues from, checked; BadInput when there is none or it is damaged."""

    latest = run_dir(store.home, run["name"]) / "latest.pt"
    origin = store.resolve_path(run["resume_from"])
    path = latest if latest.is_file() else origin if origin is not None and origin.is_file() else None
    if path is None:
        raise BadInput(f"run {run['name']!r} has no checkpoint to resume from (no latest.pt in {latest.parent}); "
                       f"nothing was started: train it anew under another name")
    try:
        load_checkpoint(path)
    except CheckpointError as exc:
        raise BadInput(f"cannot resume run {run['name']!r}: {exc}") from None
    return path


def cmd_resume(args: argparse.Namespace) -> int:


    home = lab_home()
    store = RunStore(home)
    try:
        mark_abandoned_runs(store)  # a killed run still says "running" until someone looks
        run = find_run(store, args.run)
        if run["status"] not in RESUMABLE_STATUSES:
            raise BadInput(f"run {run['name']!r} is {run['status']}; only {' or '.join(RESUMABLE_STATUSES)} runs "
                           "can be resumed (fork it in the dashboard to train further)")
        checkpoint = resume_checkpoint(store, run)
        pid = os.getpid()
        claimed = store.set_status(run["id"], "queued", f"queued to resume from {checkpoint.name} (cli)",
                                   expect=RESUMABLE_STATUSES, queued=time.time(), owner_pid=pid,
                                   owner_start=process_identity(pid), owner_manager=None, stop_requested=0,
                                   resume_from=checkpoint, ended=None, traceback=None)
        if not claimed:
            raise BadInput(f"run {run['name']!r} changed state meanwhile (another process resumed it?); try again")
    finally:
        store.close()

    torch.set_num_threads(1)
    return train_and_report(home, run["id"], int(run["total_timesteps"]), progress=not args.no_progress)

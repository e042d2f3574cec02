"""``python -m ppo_core list``: the runs of the lab home, one line each with the result every page shows.
"""

from __future__ import annotations

import argparse
import sys
from typing import Any

from ppo_core.cli.common import (
    EXIT_OK,
)
from ppo_core.common.paths import lab_home
from ppo_core.sharing.results import run_results
from ppo_core.store.liveness import mark_abandoned_runs
from ppo_core.store.run_store import RunStore


# ---------------------------------------------------------------------------------------------- list
def cmd_list(args: argparse.Namespace) -> int:
    """One line per run in the store, newest first (CLI and dashboard runs alike)."""

    home = lab_home()
    store = RunStore(home)
    try:
        if store.read_only:  # shown as it is, said once
            print(f"note: the run store {store.path} is read-only: listed as it is (a run whose process died "
                  "may still say running)", file=sys.stderr)
        else:
            mark_abandoned_runs(store)  # a run whose process was killed is interrupted, not "running" forever
        runs = store.list_runs()

        results = run_results(store, runs)
    finally:
        store.close()
    if not runs:
        print(f"no runs in {home}")
    for run in runs:
        print(f"{run_line(run)}  {results[run['id']].text}")
    return EXIT_OK


def run_line(run: dict[str, Any]) -> str:
    """``  3  my-run  completed  Pendulum-v1  step 4096/4096  mean_return_100 -1200.5  (cli)``."""
    mean = run.get("last_mean_return")
    parts = [f"{run['id']:>4}", run["name"], run["status"], run["env_id"],
             f"step {run.get('global_step') or 0}/{run.get('total_timesteps') or '?'}",
             f"mean_return_100 {mean:.1f}" if mean is not None else "", f"({run.get('source', '?')})"]
    return "  ".join(p for p in parts if p)

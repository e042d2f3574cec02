"""A CLI run killed while no dashboard is open: every reader of the store sees it interrupted, never "running".

Real CLI processes, SIGKILLed; no RunManager anywhere.
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from ppo_core.common.processes import process_alive, process_identity
from ppo_core.store.liveness import mark_abandoned_runs
from ppo_core.store.run_store import RunStore
from tests.waiting import wait_until

pytestmark = pytest.mark.slow  # CLI runs killed and watched

REPO = Path(__file__).resolve().parents[1]


def cli(home: Path, *args: str, **kwargs) -> subprocess.Popen[str] | subprocess.CompletedProcess[str]:
    env = {**os.environ, "PPO_LAB_HOME": str(home), "PYTHONPATH": str(REPO), "SDL_VIDEODRIVER": "dummy"}
    command = [sys.executable, "-m", "ppo_core", *args]
    if kwargs.pop("background", False):
        return subprocess.Popen(command, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, text=True)
    return subprocess.run(command, env=env, capture_output=True, text=True, timeout=120)


def killed_cli_run(home: Path) -> int:
    """A CLI run SIGKILLed mid-training (after its first update): its row still says "running"."""
    proc = cli(home, "train", "--preset", "cartpole", "--total-timesteps", "10000000", "--no-progress",
               "--name", "killed", background=True)
    store = RunStore(home)
    run = wait_until(lambda: next((r for r in store.list_runs() if r["global_step"]), None), "a first update",
                     timeout=120)
    proc.send_signal(signal.SIGKILL)
    proc.wait(30)
    assert store.get_run(run["id"])["status"] == "running"  # nobody told the store
    return run["id"]


def test_the_cli_list_shows_a_killed_cli_run_interrupted(tmp_path: Path) -> None:
    run_id = killed_cli_run(tmp_path)
    listed = cli(tmp_path, "list")
    assert listed.returncode == 0, listed.stderr
    line = next(line for line in listed.stdout.splitlines() if " killed " in line)
    assert " interrupted " in line and " running " not in line
    run = RunStore(tmp_path).get_run(run_id)
    assert run["status"] == "interrupted" and "is gone" in run["message"]


def test_a_live_cli_run_is_never_marked(tmp_path: Path) -> None:
    proc = cli(tmp_path, "train", "--preset", "cartpole", "--total-timesteps", "10000000", "--no-progress",
               "--name", "alive", background=True)
    try:
        store = RunStore(tmp_path)
        run = wait_until(lambda: next((r for r in store.list_runs() if r["global_step"]), None), "a first update",
                         timeout=120)
        assert mark_abandoned_runs(store) == []
        assert store.get_run(run["id"])["status"] == "running"
        row = store.get_run(run["id"])
        assert row["pid"] == proc.pid and process_alive(row["pid"], row["pid_start"])
        assert row["pid_start"] == process_identity(proc.pid)
    finally:
        proc.send_signal(signal.SIGINT)  # a clean stop: checkpoint, then "stopped"
        proc.wait(60)
    assert RunStore(tmp_path).get_run(run["id"])["status"] == "stopped"

"""The "ray" executor against a real local Ray instance (loopback, 2 CPUs, no dashboard, a temp dir).

Ray starts once for the module (it takes ~10 s); every test then runs real PPO on tiny Pendulum configs in
Ray actors, with the manager's bridge writing into a real SQLite store under tmp_path. Skipped, with the
reason, when Ray is not installed (``pip install -r requirements-ray.txt``; CI installs it).
"""

from __future__ import annotations

import os
import shutil
import signal
import tempfile
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -r requirements-ray.txt)")

from ppo_core.config.ppo_config import PPOConfig  # noqa: E402
from ppo_core.runs.manager import RunManager  # noqa: E402
from ppo_core.runs.ray_actor import RunActor, sweep_stale_folders  # noqa: E402
from ppo_core.runs.ray_cluster import default_runtime_env, ensure_ray  # noqa: E402
from ppo_core.runs.ray_executor import KILLED_MESSAGE, RayExecutor  # noqa: E402
from ppo_core.search.grid import launch_sweep, sweep_table  # noqa: E402
from ppo_core.search.records import SweepStore  # noqa: E402
from ppo_core.search.spec import parse_sweep  # noqa: E402
from ppo_core.sharing.policy import load_policy  # noqa: E402
from ppo_core.store.checkpoint import load_checkpoint  # noqa: E402 - after the skip: nothing to import without Ray
from ppo_core.store.run_store import RunStore  # noqa: E402
from tests.waiting import HANG_GUARD_S, wait_until  # noqa: E402

pytestmark = pytest.mark.slow  # a local Ray cluster and its actors

TINY = {"env_id": "Pendulum-v1", "num_envs": 2, "num_steps": 64, "num_minibatches": 2, "update_epochs": 2,
        "hidden_size": 32, "checkpoint_every": 2}
LONG = PPOConfig(**TINY, total_timesteps=10_000_000)  # runs until stopped


@pytest.fixture(scope="module", autouse=True)
def local_ray() -> Iterator[None]:
    # address="local": always a fresh instance of this machine (never a cluster named by $RAY_ADDRESS), bound to
    # this host only. Ray's socket paths must stay short, hence /tmp rather than pytest's deep tmp_path.
    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")
    # Started from a thread that ends at once, as the executor does from a run's owner thread: Ray's processes
    # die with the thread that started them unless ensure_ray hands the init to a long-lived thread. Every
    # test below then relies on that.
    starter = threading.Thread(target=ensure_ray, args=("local", default_runtime_env(None)),
                               kwargs={"num_cpus": 2, "include_dashboard": False, "_temp_dir": temp_dir})
    starter.start()
    starter.join()
    assert ray.is_initialized() and ray.cluster_resources().get("CPU") == 2
    yield
    ray.shutdown()
    shutil.rmtree(temp_dir, ignore_errors=True)


@pytest.fixture
def manager(tmp_path: Path) -> Iterator[RunManager]:
    created = RunManager(tmp_path / "lab", max_concurrent=2, executor=RayExecutor())
    yield created
    created.shutdown(timeout=20)


def running_on_ray(store: RunStore, run_id: int) -> dict[str, Any]:
    """The run's row once its actor reported in (the bridge records the actor's pid)."""
    def reported_in() -> dict[str, Any] | None:
        run = store.get_run(run_id)
        on_ray = run["status"] == "running" and run["pid"] not in (None, os.getpid())
        return run if on_ray and len(store.metrics(run_id)) >= 3 else None

    return wait_until(reported_in, "the run to train on Ray")


def test_two_run_sweep_completes_with_metrics_and_checkpoints_in_the_store(manager: RunManager) -> None:
    spec = parse_sweep({"name": "raysweep", "config": TINY, "budget": 1024,
                        "grid": {"learning_rate": [1e-3, 3e-4]}, "seeds": [0], "executor": "ray",
                        "max_concurrent": 2})
    sweep_id = launch_sweep(manager, spec)
    runs = SweepStore(manager.home).runs(sweep_id)
    assert [r["params"] for r in runs] == [{"learning_rate": 1e-3}, {"learning_rate": 3e-4}]
    store = manager.store
    for run in runs:
        done = manager.wait(run["id"], timeout=HANG_GUARD_S)
        assert done["status"] == "completed", done["message"]
        assert done["executor"] == "ray" and done["global_step"] == 1024
        assert done["pid"] != os.getpid()  # trained in a Ray worker, not here
        assert [m["update"] for m in store.metrics(run["id"])] == list(range(1, 9))
        assert store.episodes(run["id"]) and done["best_mean_return"] is not None
        # the same definition as a local run's (runs/lifecycle.py): the running max over its own metrics rows
        means = [m["mean_return_100"] for m in store.metrics(run["id"]) if m["mean_return_100"] is not None]
        assert done["best_mean_return"] == pytest.approx(max(means))
        checkpoints = {c["kind"]: c for c in store.checkpoints(run["id"])}
        assert set(checkpoints) == {"latest", "best", "final"}
        folder = manager.home / done["name"]
        for kind, row in checkpoints.items():
            assert Path(row["path"]) == folder / f"{kind}.pt" and row["exists"]
            assert load_checkpoint(row["path"])["global_step"] == row["global_step"]
        policy = load_policy(checkpoints["final"]["path"])
        assert policy.global_step == 1024 and policy.config.learning_rate == run["params"]["learning_rate"]
        assert (folder / "config.json").is_file()
        assert not [p for p in folder.iterdir() if p.name.startswith(".")]  # no temp files left by atomic writes
    table = sweep_table(manager.home, sweep_id)
    assert {r["run_id"] for r in table} == {r["id"] for r in runs}
    assert all(r["status"] == "completed" and r["time_to_solve_s"] is None for r in table)  # Pendulum never hits 200


def test_stop_and_live_change_reach_the_actor_and_resume_continues(manager: RunManager) -> None:
    [run_id] = manager.launch(LONG, name="stoppable")
    store = manager.store
    running_on_ray(store, run_id)
    manager.set_live(run_id, {"learning_rate": 3e-4})
    wait_until(lambda: store.events(run_id, kinds=("hparam_change",)), "the live change to be applied")
    asked = time.monotonic()
    manager.stop(run_id)
    stopped = manager.wait(run_id, timeout=HANG_GUARD_S)
    print(f"stop on Ray took {time.monotonic() - asked:.2f} s")  # measured, reported; not asserted (machine load)
    assert stopped["status"] == "stopped", stopped["message"]
    change = store.events(run_id, kinds=("hparam_change",))[0]
    assert change["data"]["changes"] == {"learning_rate": 3e-4}
    assert stopped["config"]["learning_rate"] == 3e-4  # the stored config follows the change
    latest = load_checkpoint(manager.home / "stoppable" / "latest.pt")
    assert latest["global_step"] == stopped["global_step"]  # the stop checkpoint came back from the actor
    assert latest["config"]["learning_rate"] == 3e-4

    manager.resume(run_id)
    wait_until(lambda: store.events(run_id, kinds=("resumed",)), "the resumed run to report in")
    resumed = store.events(run_id, kinds=("resumed",))[0]
    assert resumed["data"]["step"] == stopped["global_step"]  # the checkpoint bytes were shipped to the actor
    wait_until(lambda: store.get_run(run_id)["global_step"] > stopped["global_step"], "training past the stop")
    manager.stop(run_id)
    assert manager.wait(run_id, timeout=HANG_GUARD_S)["status"] == "stopped"


def test_a_killed_worker_marks_the_run_interrupted_and_resumable(manager: RunManager) -> None:
    [run_id] = manager.launch(LONG, name="doomed")
    store = manager.store
    wait_until(lambda: any(c["kind"] == "latest" for c in store.checkpoints(run_id)), "a latest checkpoint")
    pid = running_on_ray(store, run_id)["pid"]
    # The lab's local instance runs its workers at this process's priority, as a local run's (Ray's own default,
    # nice 15, starved Ray runs on a machine doing anything else).
    assert os.getpriority(os.PRIO_PROCESS, pid) == os.getpriority(os.PRIO_PROCESS, 0)
    folder = Path(manager._handles[run_id].actor_info["folder"])
    assert folder.is_dir() and (folder / "owner.json").is_file()
    os.kill(pid, signal.SIGKILL)  # the Ray worker process dies without a word, as on a lost node
    lost = manager.wait(run_id, timeout=HANG_GUARD_S)
    assert lost["status"] == "interrupted", lost["message"]
    assert "Ray worker was lost" in lost["message"] and "resume" in lost["message"]
    # The killed actor could not remove its temp folder; the manager's sweep task on its node did.
    wait_until(lambda: not folder.exists(), "the dead actor's temp folder to be swept")
    saved_step = load_checkpoint(manager.home / "doomed" / "latest.pt")["global_step"]

    manager.resume(run_id)
    wait_until(lambda: store.events(run_id, kinds=("resumed",)), "the resumed run to report in")
    assert store.events(run_id, kinds=("resumed",))[0]["data"]["step"] == saved_step
    manager.stop(run_id)
    assert manager.wait(run_id, timeout=HANG_GUARD_S)["status"] == "stopped"


def test_a_manager_that_cannot_wait_kills_its_actors_and_they_end_interrupted(manager: RunManager) -> None:
    [run_id] = manager.launch(LONG, name="cut-short")
    running_on_ray(manager.store, run_id)
    manager.shutdown(timeout=0.0)  # no time for a clean stop: the actor is killed, the status written at once
    ended = manager.store.get_run(run_id)
    assert ended["status"] == "interrupted", ended["message"]
    assert ended["message"] in (KILLED_MESSAGE, f"the run manager that started it (pid {os.getpid()}) shut down")


def test_a_failure_in_the_actor_is_recorded_with_its_traceback(manager: RunManager) -> None:
    store = manager.store
    garbage = manager.home / "not-a-checkpoint.pt"
    garbage.write_bytes(b"these bytes are no checkpoint")
    run_id = store.create_run(LONG, "broken", source="dashboard", executor="ray", resume_from=garbage)
    manager.poll()  # adopt and start it now rather than at the janitor's next pass
    failed = manager.wait(run_id, timeout=HANG_GUARD_S)
    assert failed["status"] == "failed"
    assert failed["message"].startswith("CheckpointError: ")
    assert "Traceback" in failed["traceback"] and "CheckpointError" in failed["traceback"]


def test_the_actor_writes_nothing_outside_its_own_temp_folder(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """No shared filesystem assumed: the actor (here driven in-process, without Ray) sends checkpoint bytes
    and never touches the lab home; its private folder goes away on close."""
    home = tmp_path / "lab"
    home.mkdir()
    monkeypatch.setenv("PPO_LAB_HOME", str(home))
    actor = RunActor()
    folder = actor._folder
    assert home not in folder.parents
    actor.start(PPOConfig(**TINY, total_timesteps=512).to_dict(), "isolated", None)
    items: list[tuple[Any, ...]] = []
    wait_until(lambda: items.extend(actor.poll(False, {})) or (items and items[-1][0] in ("end", "error")),
               "the actor's training to end")
    assert items[-1][:2] == ("end", "completed"), items[-1]
    checkpoints = {i[1]: i for i in items if i[0] == "checkpoint"}
    assert set(checkpoints) == {"latest", "best", "final"}
    final = tmp_path / "final.pt"
    final.write_bytes(checkpoints["final"][2])
    assert load_policy(final).global_step == 512
    assert [i[0] for i in items].count("update") == 4 and items[0][0] == "start"
    assert list(home.iterdir()) == []  # nothing was written into the lab home
    actor.close()
    assert not folder.exists()


def test_the_sweep_removes_only_folders_whose_actor_is_gone(tmp_path: Path) -> None:
    import json
    import subprocess
    import sys

    from ppo_core.common.processes import process_identity

    gone = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True,
                          check=True)
    dead = tmp_path / "ppo-lab-ray-dead"
    alive = tmp_path / "ppo-lab-ray-alive"
    fresh = tmp_path / "ppo-lab-ray-being-created"
    for folder in (dead, alive, fresh):
        folder.mkdir()
    (dead / "owner.json").write_text(json.dumps({"pid": int(gone.stdout), "pid_start": None}))
    (alive / "owner.json").write_text(json.dumps({"pid": os.getpid(), "pid_start": process_identity(os.getpid())}))
    assert sweep_stale_folders(tmp_path) == [str(dead)]
    assert alive.is_dir() and fresh.is_dir()  # a live owner's, and one too young to judge without an owner file

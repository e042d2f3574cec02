"""Ray runs that outlive their manager: a real Ray cluster started here, managers in subprocesses killed with
SIGKILL mid-run, and the next manager (in this process, or a restarted sweep runner) reattaching.

The cluster is one ``ray.cluster_utils.Cluster`` node bound to 127.0.0.1 that lives for the module, as a
cluster does while dashboards come and go; this process also connects to it as a driver, to watch and kill
actors. Every run reports a metrics row per PPO update of ``BATCH`` steps, so an unbroken curve is exactly
``BATCH, 2 * BATCH, ...`` and episode numbers ``0, 1, 2, ...``: a doubled or a lost report shows. Skipped,
with the reason, without Ray.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -r requirements-ray.txt)")

from ray.cluster_utils import Cluster  # noqa: E402 - after the skip

from ppo_core.config.ppo_config import PPOConfig  # noqa: E402
from ppo_core.runs.manager import RunManager  # noqa: E402
from ppo_core.runs.ray_cluster import (  # noqa: E402
    OUTWARD_IP_SWITCH,
    WORKER_PRIORITY_ENV,
    default_runtime_env,
    ensure_ray,
)
from ppo_core.runs.ray_executor import RayExecutor  # noqa: E402
from ppo_core.runs.ray_reattach import GONE_MESSAGE, read_record  # noqa: E402
from ppo_core.search.records import SweepStore  # noqa: E402
from ppo_core.store.checkpoint import load_checkpoint  # noqa: E402
from ppo_core.store.liveness import mark_abandoned_runs  # noqa: E402
from ppo_core.store.run_store import RunStore  # noqa: E402
from tests.waiting import wait_until  # noqa: E402

# A cluster, a driver subprocess and an actor process per run: minutes on a busy machine (the timeout is a
# hang guard, never a speed check).
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]
# Eight long tests that share only the cluster: each pytest-xdist worker starts its own (seconds) and takes
# whichever test is next, so the module does not hold one worker for the whole of its minutes.
SPREAD_OVER_WORKERS = True

ROOT = Path(__file__).resolve().parents[1]
CONFIG = {"env_id": "CartPole-v1", "num_envs": 2, "num_steps": 64, "num_minibatches": 2, "update_epochs": 2,
          "hidden_size": 16, "checkpoint_every": 4}
BATCH = CONFIG["num_envs"] * CONFIG["num_steps"]
ENDLESS = 10_000_000  # a budget no test reaches: the run trains until it is stopped
# A sweep run's budget: long enough that no run can finish before the other has started and shipped a
# latest.pt on a loaded machine (the tests kill the runner only once every run trains on its actor).
SWEEP_BUDGET = 300 * BATCH
GUARD_S = 600.0  # a hang guard on a shared, loaded machine, never a speed assertion

MANAGER_SCRIPT = """
import json, sys, time
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.runs.manager import RunManager
from ppo_core.runs.ray_executor import RayExecutor
home, address, runs = sys.argv[1], sys.argv[2], json.loads(sys.argv[3])
manager = RunManager(home, max_concurrent=len(runs), executor=RayExecutor(address))
for name, config in runs.items():
    manager.launch(PPOConfig.from_dict(config), name=name)
time.sleep(3600)
"""


@pytest.fixture(scope="module")
def cluster() -> Iterator[str]:
    """One node with 3 CPUs on the loopback, and this process connected to it; yields its address."""
    temp = tempfile.mkdtemp(prefix="rd-", dir="/tmp")  # Ray's socket paths must stay short
    patch = pytest.MonkeyPatch()
    patch.setenv("RAY_TMPDIR", temp)
    patch.setenv(*WORKER_PRIORITY_ENV)  # its nodes' workers at our priority, as a local instance's
    # ensure_ray turns Ray's outward-IP switch off itself for this loopback-only head (ray_cluster.py), here
    # in this process, whose Ray read it at import, and for the subprocesses, which inherit the variable; put
    # back after the module.
    constants = ray._private.ray_constants
    patch.setattr(constants, "ENABLE_RAY_CLUSTER", constants.ENABLE_RAY_CLUSTER)
    patch.setenv(OUTWARD_IP_SWITCH, "1")
    patch.delenv(OUTWARD_IP_SWITCH)
    patch.delenv("RAY_ADDRESS", raising=False)
    made = Cluster(initialize_head=False)
    try:
        made.add_node(num_cpus=3, node_ip_address="127.0.0.1", include_dashboard=False)
        made.wait_for_nodes()
        # From a short-lived thread, as a manager's owner thread would (ensure_ray keeps the session alive).
        starter = threading.Thread(target=ensure_ray, args=(made.address, default_runtime_env(made.address)))
        starter.start()
        starter.join()
        assert ray.is_initialized() and os.environ[OUTWARD_IP_SWITCH] == "0"
        yield made.address
    finally:
        ray.shutdown()
        made.shutdown()
        patch.undo()
        shutil.rmtree(temp, ignore_errors=True)


def child_env(home: Path) -> dict[str, str]:
    env = {**os.environ, "PPO_LAB_HOME": str(home), "PYTHONPATH": str(ROOT)}
    env.pop("RAY_ADDRESS", None)
    return env


def start_manager(tmp_path: Path, home: Path, address: str, runs: dict[str, dict[str, Any]]) -> subprocess.Popen[bytes]:
    log = (tmp_path / "manager.log").open("ab")
    return subprocess.Popen([sys.executable, "-c", MANAGER_SCRIPT, str(home), address, json.dumps(runs)], cwd=ROOT,
                            env=child_env(home), stdout=log, stderr=subprocess.STDOUT)


def sigkill(process: subprocess.Popen[bytes]) -> None:
    process.send_signal(signal.SIGKILL)  # no atexit, no shutdown: the manager simply vanishes
    process.wait(60)


def open_store(home: Path) -> RunStore:
    wait_until(lambda: (home / "ppo_lab.sqlite3").exists(), "the manager to create the store", timeout=GUARD_S)
    return RunStore(home)


def checkpointed(store: RunStore, name: str) -> dict[str, Any] | None:
    """The run's row once it trains on its actor and has shipped a latest.pt."""
    run = store.find_run(name)
    if run is None or run["status"] != "running" or not run["ray_actor"]:
        return None
    has_latest = any(c["kind"] == "latest" for c in store.checkpoints(run["id"]))
    return run if has_latest and len(store.metrics(run["id"])) >= 3 else None


def actor_of(run: dict[str, Any]) -> Any:
    record = read_record(run["ray_actor"])
    assert record is not None, run["ray_actor"]
    return ray.get_actor(record["name"], namespace=record["namespace"])


def actor_step(actor: Any) -> int:
    return int(ray.get(actor.describe.remote(), timeout=60)["global_step"])


def assert_unbroken(store: RunStore, run_id: int, episodes: bool = True) -> list[int]:
    """Every update's row once, in order, none missing; every episode once, none missing."""
    steps = [m["global_step"] for m in store.metrics(run_id)]
    assert steps == [BATCH * (i + 1) for i in range(len(steps))], steps
    if episodes:
        numbers = [e["episode"] for e in store.episodes(run_id)]
        assert numbers == list(range(len(numbers))), numbers
    return steps


def reports_then_stops(manager: RunManager, run_id: int, after: int) -> None:
    """A reattached run reports past ``after``, then stops on request: once launched, its curve unbroken."""
    wait_until(lambda: manager.store.get_run(run_id)["global_step"] > after + 4 * BATCH,
               "the reattached run to report", timeout=GUARD_S)
    manager.stop(run_id)
    stopped = manager.wait(run_id, timeout=GUARD_S)
    assert stopped["status"] == "stopped" and stopped["attempt"] == 1, stopped["message"]
    assert_unbroken(manager.store, run_id)


def test_a_killed_managers_runs_train_on_and_the_next_manager_reattaches_them(cluster: str, tmp_path: Path) -> None:
    home = tmp_path / "lab"
    budget = 300 * BATCH
    runs = {"finishes": {**CONFIG, "total_timesteps": budget}, "endless": {**CONFIG, "total_timesteps": ENDLESS}}
    server = start_manager(tmp_path, home, cluster, runs)
    manager = None
    try:
        store = open_store(home)
        rows = {name: wait_until(lambda n=name: checkpointed(store, n), f"{name} to train on Ray", timeout=GUARD_S)
                for name in runs}
        sigkill(server)
        endless = store.find_run("endless")
        frozen_step = endless["global_step"]
        # Nothing marks the runs interrupted for their dead manager's pid: their actors train on.
        assert mark_abandoned_runs(store) == []
        actor = actor_of(endless)
        wait_until(lambda: actor_step(actor) > frozen_step + 4 * BATCH, "the actor to train on without a manager",
                   timeout=GUARD_S)
        assert store.get_run(endless["id"])["status"] == "running"

        manager = RunManager(home, max_concurrent=2, executor=RayExecutor(cluster))
        finished = manager.wait(rows["finishes"]["id"], timeout=GUARD_S)
        assert finished["status"] == "completed", finished["message"]
        assert finished["attempt"] == 1
        assert assert_unbroken(store, finished["id"])[-1] >= budget
        assert store.events(finished["id"], kinds=("reattached",))

        endless_id = endless["id"]
        [reattached] = store.events(endless_id, kinds=("reattached",))
        reached = reattached["data"]["actor_step"]  # what the actor had trained without a manager
        assert reached > frozen_step + 4 * BATCH
        wait_until(lambda: store.get_run(endless_id)["global_step"] >= reached, "the backlog to reach the store",
                   timeout=GUARD_S)
        manager.set_live(endless_id, {"learning_rate": 1e-4})
        wait_until(lambda: store.events(endless_id, kinds=("hparam_change",)), "the live change to be applied",
                   timeout=GUARD_S)
        request = manager.load_weights(endless_id, home / "endless" / "latest.pt")
        outcome = wait_until(lambda: manager.load_outcome(request["id"]), "the weight load", timeout=GUARD_S)
        assert outcome["kind"] == "weights_loaded", outcome
        manager.stop(endless_id)
        stopped = manager.wait(endless_id, timeout=GUARD_S)
        assert stopped["status"] == "stopped" and stopped["attempt"] == 1, stopped["message"]
        steps = assert_unbroken(store, endless_id)
        assert steps[-1] == stopped["global_step"] and steps[-1] > frozen_step
        assert load_checkpoint(home / "endless" / "latest.pt")["global_step"] == stopped["global_step"]
        # Both actors are gone once their runs ended: nothing left holding the cluster's CPUs.
        for row in rows.values():
            wait_until(lambda r=row: _gone(r), "the ended run's actor to be removed", timeout=GUARD_S)
    finally:
        if server.poll() is None:
            server.kill()
        if manager is not None:
            manager.shutdown(timeout=30)


def _gone(run: dict[str, Any]) -> bool:
    try:
        actor_of(run)
    except ValueError:
        return True
    return False


def kill_and_resume(tmp_path: Path, home: Path, command: list[str],
                    names: list[str]) -> tuple[RunStore, list[int], str]:
    """A sweep runner started, SIGKILLed once every run in ``names`` trains on Ray with a shipped latest.pt,
    and ``--resume``d to its end (it must exit 0). Returns the store, the runs that were running at the kill
    and the runners' log."""
    log = (tmp_path / "sweep.log").open("ab")
    first = subprocess.Popen(command, cwd=ROOT, env=child_env(home), stdout=log, stderr=subprocess.STDOUT)
    try:
        store = open_store(home)
        wait_until(lambda: all(checkpointed(store, name) for name in names), f"{', '.join(names)} to train on Ray",
                   timeout=GUARD_S)
        sigkill(first)
        running = [r["id"] for r in store.list_runs(status=["running"])]
        assert running and mark_abandoned_runs(store) == []  # no reader ends a run that trains on
        second = subprocess.run([*command, "--resume"], cwd=ROOT, env=child_env(home), stdout=log,
                                stderr=subprocess.STDOUT, timeout=GUARD_S)
        text = (tmp_path / "sweep.log").read_text(errors="replace")
        assert second.returncode == 0, text
    finally:
        if first.poll() is None:
            first.kill()
    return store, running, text


def test_a_sweep_runner_killed_and_resumed_reattaches_its_runs_and_launches_none_twice(
        cluster: str, tmp_path: Path) -> None:
    home = tmp_path / "lab"
    sweep = tmp_path / "restart.yaml"
    sweep.write_text("\n".join(["name: restart", "executor: ray", "max_concurrent: 2", f"budget: {200 * BATCH}",
                                "seeds: [0, 1, 2]",
                                "config: {" + ", ".join(f"{k}: {v}" for k, v in CONFIG.items()) + "}"]) + "\n")
    command = [sys.executable, "-m", "ppo_core", "sweep", str(sweep), "--executor", "ray", "--ray-address", cluster]
    store, running, text = kill_and_resume(tmp_path, home, command, ["restart-t000-seed0"])
    runs = [store.get_run(r["id"]) for r in store.list_runs()]
    assert len(runs) == 3 and {r["status"] for r in runs} == {"completed"}, text
    for run in runs:
        assert run["attempt"] == 1, (run["name"], run["attempt"])  # each launched once
        assert not store.events(run["id"], kinds=("resumed", "worker_lost"))
        assert assert_unbroken(store, run["id"])[-1] >= 200 * BATCH
    for run_id in running:  # the runs that trained through the restart were reattached, not started again
        assert store.events(run_id, kinds=("reattached",)), store.events(run_id)
    assert SweepStore(home).find("restart")["outcome"] == "completed"


def test_a_run_whose_actor_died_while_no_manager_was_attached_ends_interrupted_and_resumable(
        cluster: str, tmp_path: Path) -> None:
    home = tmp_path / "lab"
    server = start_manager(tmp_path, home, cluster, {"doomed": {**CONFIG, "total_timesteps": ENDLESS}})
    manager = None
    try:
        store = open_store(home)
        run = wait_until(lambda: checkpointed(store, "doomed"), "the run to train on Ray", timeout=GUARD_S)
        sigkill(server)
        record = read_record(run["ray_actor"])
        ray.kill(actor_of(run), no_restart=True)
        wait_until(lambda: _gone(run), "the killed actor's name to be released", timeout=GUARD_S)

        manager = RunManager(home, max_concurrent=1, executor=RayExecutor(cluster))
        ended = manager.wait(run["id"], timeout=GUARD_S)
        assert ended["status"] == "interrupted"
        assert ended["message"] == GONE_MESSAGE.format(name=record["name"])
        assert "\n" not in ended["message"] and ". " not in ended["message"]  # one sentence
        saved = load_checkpoint(home / "doomed" / "latest.pt")["global_step"]
        assert saved > 0

        manager.resume(run["id"])  # from its last shipped latest.pt, on a new actor
        wait_until(lambda: store.events(run["id"], kinds=("resumed",)), "the resumed run to report in",
                   timeout=GUARD_S)
        assert store.events(run["id"], kinds=("resumed",))[-1]["data"]["step"] == saved
        manager.stop(run["id"])
        stopped = manager.wait(run["id"], timeout=GUARD_S)
        assert stopped["status"] == "stopped" and stopped["attempt"] == 2
        assert_unbroken(store, run["id"], episodes=False)
    finally:
        if server.poll() is None:
            server.kill()
        if manager is not None:
            manager.shutdown(timeout=30)


def test_a_clean_shutdown_leaves_a_cluster_run_training_for_the_next_manager(cluster: str, tmp_path: Path) -> None:
    home = tmp_path / "lab"
    first = RunManager(home, max_concurrent=1, executor=RayExecutor(cluster))
    second = None
    try:
        [run_id] = first.launch(PPOConfig(**CONFIG, total_timesteps=ENDLESS), name="kept")
        run = wait_until(lambda: checkpointed(first.store, "kept"), "the run to train on Ray", timeout=GUARD_S)
        first.shutdown(timeout=30)  # as a dashboard's exit does: no stop request reaches a cluster run
        left = first.store.get_run(run_id)
        assert left["status"] == "running" and left["message"].startswith("training on Ray with no manager")
        assert read_record(left["ray_actor"])["bridge"] is None
        actor = actor_of(run)
        wait_until(lambda: actor_step(actor) > left["global_step"] + 4 * BATCH, "the run to train on detached",
                   timeout=GUARD_S)

        second = RunManager(home, max_concurrent=1, executor=RayExecutor(cluster))
        assert second.active() == [run_id]
        reports_then_stops(second, run_id, left["global_step"])
    finally:
        first.shutdown(timeout=5)
        if second is not None:
            second.shutdown(timeout=30)


def test_a_dashboard_that_starts_again_resumes_a_cluster_sweep_left_without_a_runner(
        cluster: str, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from streamlit.testing.v1 import AppTest

    from ppo_core.search.records import cluster_sweeps_to_reattach

    home = tmp_path / "lab"
    sweep = tmp_path / "served.yaml"
    sweep.write_text("\n".join(["name: served", "executor: ray", "max_concurrent: 2", f"budget: {SWEEP_BUDGET}",
                                "seeds: [0, 1]", f"ray_address: {cluster}",
                                "config: {" + ", ".join(f"{k}: {v}" for k, v in CONFIG.items()) + "}"]) + "\n")
    log = (tmp_path / "sweep.log").open("ab")
    # The runner a dashboard's Sweeps page started, gone with that server: its runs train on, relayed by nobody.
    first = subprocess.Popen([sys.executable, "-m", "ppo_core", "sweep", str(sweep)], cwd=ROOT, env=child_env(home),
                             stdout=log, stderr=subprocess.STDOUT)
    try:
        store = open_store(home)
        wait_until(lambda: all(checkpointed(store, f"served-t000-seed{s}") for s in range(2)),
                   "both sweep runs to train on Ray", timeout=GUARD_S)
        sigkill(first)
    finally:
        if first.poll() is None:
            first.kill()
    sweeps = SweepStore(home, store)
    assert [s["name"] for s in cluster_sweeps_to_reattach(sweeps, store)] == ["served"]
    left = {r["id"]: r["global_step"] for r in store.list_runs(status=["running"])}
    assert len(left) == 2

    # The next server start: its first page view creates the run manager, and with it the resume.
    for key, value in child_env(home).items():
        monkeypatch.setenv(key, value)
    monkeypatch.delenv("RAY_ADDRESS", raising=False)
    at = AppTest.from_file(str(ROOT / "app.py"), default_timeout=120).run()
    assert not at.exception, [e.value for e in at.exception]
    wait_until(lambda: (sweeps.find("served") or {}).get("outcome") == "completed", "the resumed sweep to complete",
               timeout=GUARD_S)
    text = (home / "sweeps" / "served.log").read_text(errors="replace")
    for run_id, step in left.items():
        run = store.get_run(run_id)
        assert run["status"] == "completed" and run["attempt"] == 1, (run["message"], text)  # never started again
        assert store.events(run_id, kinds=("reattached",)), text
        assert assert_unbroken(store, run_id)[-1] >= SWEEP_BUDGET > step  # no step lost while nobody relayed it
    assert cluster_sweeps_to_reattach(sweeps, store) == []
    from ppo_core.runs.manager import _managers

    _managers[home.resolve()].shutdown(timeout=20)  # the restarted server's manager


def test_an_optuna_sweep_runner_killed_and_resumed_on_a_cluster_counts_each_trial_once(
        cluster: str, tmp_path: Path) -> None:
    from ppo_core.search.optuna_search import study_trials

    home = tmp_path / "lab"
    sweep = tmp_path / "study.yaml"
    sweep.write_text("\n".join([
        "name: study", "method: optuna", "trials: 3", "sampler: random", "pruner: none", "executor: ray",
        "max_concurrent: 2", f"budget: {SWEEP_BUDGET}", f"ray_address: {cluster}",
        "space: {learning_rate: {low: 0.0001, high: 0.01, log: true}}",
        "config: {" + ", ".join(f"{k}: {v}" for k, v in CONFIG.items()) + "}"]) + "\n")
    command = [sys.executable, "-m", "ppo_core", "sweep", str(sweep)]
    store, running, text = kill_and_resume(tmp_path, home, command, ["study-t000", "study-t001"])
    trials = study_trials(home, "study")
    assert not [t for t in trials if t["state"] in ("running", "waiting")], trials  # none left open
    counted = [t for t in trials if not t["superseded"]]
    assert len(counted) == 3 and {t["state"] for t in counted} == {"complete"}, (trials, text)  # none twice
    runs = [store.get_run(r["id"]) for r in store.list_runs()]
    assert len(runs) == 3 and {r["status"] for r in runs} == {"completed"}, text  # one run per trial
    assert sorted(int(t["user_attrs"]["run_id"]) for t in counted) == sorted(r["id"] for r in runs)
    for run in runs:
        assert run["attempt"] == 1, (run["name"], run["attempt"])  # each launched once
        assert assert_unbroken(store, run["id"])[-1] >= SWEEP_BUDGET
    for run_id in running:  # the trials that trained through the restart were reattached, not started again
        assert store.events(run_id, kinds=("reattached",)), store.events(run_id)


def test_a_pbt_runner_killed_and_resumed_on_a_cluster_goes_on_with_the_same_population(
        cluster: str, tmp_path: Path) -> None:
    home = tmp_path / "lab"
    sweep = tmp_path / "population.yaml"
    sweep.write_text("\n".join([
        "name: population", "method: pbt", "population: 2", f"interval: {20 * BATCH}", "executor: ray",
        "max_concurrent: 2", f"budget: {SWEEP_BUDGET}", f"ray_address: {cluster}", "seeds: [0, 1]",
        "space: {learning_rate: {low: 0.0001, high: 0.01, log: true}}",
        "config: {" + ", ".join(f"{k}: {v}" for k, v in CONFIG.items()) + "}"]) + "\n")
    command = [sys.executable, "-m", "ppo_core", "sweep", str(sweep)]
    store, running, text = kill_and_resume(tmp_path, home, command, ["population-m0", "population-m1"])
    sweeps = SweepStore(home)
    found = sweeps.find("population")
    assert found["outcome"] == "completed", text
    members = sweeps.runs(found["id"])
    assert not [m for m in members if m["status"] in ("queued", "running")], members
    newest = {m["trial"]: m for m in sorted(members, key=lambda m: m["id"])}
    assert sorted(newest) == [0, 1] and {m["status"] for m in newest.values()} == {"completed"}, members
    for run_id in running:  # the members that trained through the restart were reattached, not started again
        run = store.get_run(run_id)
        assert run["attempt"] == 1 and store.events(run_id, kinds=("reattached",)), store.events(run_id)
        assert not store.events(run_id, kinds=("resumed", "worker_lost"))


def test_a_run_recorded_on_another_cluster_is_left_training_for_a_manager_of_that_cluster(
        cluster: str, tmp_path: Path) -> None:
    home = tmp_path / "lab"
    first = RunManager(home, max_concurrent=1, executor=RayExecutor(cluster))
    second = None
    try:
        [run_id] = first.launch(PPOConfig(**CONFIG, total_timesteps=ENDLESS), name="elsewhere")
        wait_until(lambda: checkpointed(first.store, "elsewhere"), "the run to train on Ray", timeout=GUARD_S)
        first.shutdown(timeout=30)
        record = read_record(first.store.get_run(run_id)["ray_actor"])
        context = ray.get_runtime_context()
        assert record["cluster"] == {"address": context.gcs_address, "session": context.get_session_name()}

        # As if the actor trained on another cluster: this cluster's manager must not look it up here (it
        # would find no such actor and end a run that still trains there).
        mine = first.store.get_run(run_id)["ray_actor"]
        theirs = json.dumps({**record, "cluster": {"address": "10.9.9.9:6379", "session": "session_other"}})
        first.store.update_run(run_id, ray_actor=theirs)
        second = RunManager(home, max_concurrent=1, executor=RayExecutor(cluster))
        second.poll()
        run = second.store.get_run(run_id)
        assert second.active() == [] and run["status"] == "running", run["message"]
        assert "10.9.9.9:6379" in run["message"] and context.gcs_address in run["message"], run["message"]
        assert not second.store.events(run_id, kinds=("reattached",))

        second.store.update_run(run_id, ray_actor=mine)  # its own cluster's record: reattached at the next poll
        second.poll()
        assert second.active() == [run_id]
        reports_then_stops(second, run_id, run["global_step"])
    finally:
        first.shutdown(timeout=5)
        if second is not None:
            second.shutdown(timeout=30)

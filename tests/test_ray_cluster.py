"""Sweeps on a real multi-node Ray cluster: a head and two worker nodes on this machine, all bound to 127.0.0.1.

``ray.cluster_utils.Cluster`` starts each node as its own raylet (own CPUs, own custom resource), the way Ray's
own tests build multi-node clusters. Every sweep runs through the CLI (``python -m ppo_core sweep ...
--executor ray --ray-address <head>``) in its own process, as on a machine that is not a node: the code is
shipped as ``py_modules`` and checkpoint bytes cross Ray, never a shared disk. The last test removes a worker
node mid-sweep. Skipped, with the reason, without Ray.
"""

from __future__ import annotations

import os
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

ray = pytest.importorskip("ray", reason="Ray is not installed (pip install -r requirements-ray.txt)")

from ray.cluster_utils import Cluster  # noqa: E402 - after the skip

from ppo_core.runs.ray_cluster import OUTWARD_IP_SWITCH, WORKER_PRIORITY_ENV  # noqa: E402
from ppo_core.runs.ray_executor import RETRY_EVENT  # noqa: E402
from ppo_core.search.grid import sweep_table  # noqa: E402
from ppo_core.search.records import SweepStore  # noqa: E402
from ppo_core.store.run_store import RunStore  # noqa: E402
from tests.waiting import wait_until  # noqa: E402

pytestmark = pytest.mark.slow  # three raylets, a CLI driver and an actor process per run: minutes on a busy machine

ROOT = Path(__file__).resolve().parents[1]
CONFIG = {"env_id": "CartPole-v1", "num_envs": 2, "num_steps": 64, "num_minibatches": 2, "update_epochs": 2,
          "hidden_size": 16, "checkpoint_every": 4}
BATCH = CONFIG["num_envs"] * CONFIG["num_steps"]
CHECKPOINT_INTERVAL = CONFIG["checkpoint_every"] * BATCH  # env steps between two latest.pt
SWEEP_GUARD_S = 600.0  # a hang guard for a whole sweep on a loaded machine, never a speed assertion


@pytest.fixture(scope="module")
def cluster() -> Iterator[dict[str, Any]]:
    """Head (no CPUs: it trains nothing) + node_a (1 CPU) + node_b (2 CPUs), each with its own resource."""
    # Ray's socket paths must stay short, and its "current cluster" file must not land in the shared /tmp/ray.
    temp = tempfile.mkdtemp(prefix="rc-", dir="/tmp")
    patch = pytest.MonkeyPatch()
    patch.setenv("RAY_TMPDIR", temp)
    patch.setenv(*WORKER_PRIORITY_ENV)  # its nodes' workers at our priority, as a local instance's
    made = Cluster(initialize_head=False)
    try:
        made.add_node(num_cpus=0, node_ip_address="127.0.0.1", include_dashboard=False)
        nodes = {"node_a": made.add_node(num_cpus=1, resources={"node_a": 1}, node_ip_address="127.0.0.1"),
                 "node_b": made.add_node(num_cpus=2, resources={"node_b": 1}, node_ip_address="127.0.0.1")}
        made.wait_for_nodes()
        yield {"cluster": made, "address": made.address, "nodes": nodes, "temp": temp}
    finally:
        made.shutdown()
        patch.undo()
        shutil.rmtree(temp, ignore_errors=True)


def write_sweep(folder: Path, name: str, seeds: int, budget: int) -> Path:
    path = folder / f"{name}.yaml"
    lines = [f"name: {name}", "executor: ray", "max_concurrent: 3", f"budget: {budget}",
             f"seeds: [{', '.join(str(s) for s in range(seeds))}]",
             "config: {" + ", ".join(f"{k}: {v}" for k, v in CONFIG.items()) + "}"]
    path.write_text("\n".join(lines) + "\n")
    return path


def start_sweep(tmp_path: Path, sweep_file: Path, address: str) -> subprocess.Popen[bytes]:
    # No RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER: the driver finds the head answering on the loopback only and keeps
    # its addresses there itself (ray_cluster.head_reach); else it would dial the outward IP for ever.
    env = {**os.environ, "PPO_LAB_HOME": str(tmp_path / "lab"), "PYTHONPATH": str(ROOT)}
    for name in ("RAY_ADDRESS", OUTWARD_IP_SWITCH):
        env.pop(name, None)
    log = (tmp_path / "sweep.log").open("wb")
    return subprocess.Popen([sys.executable, "-m", "ppo_core", "sweep", str(sweep_file), "--executor", "ray",
                             "--ray-address", address], cwd=ROOT, env=env, stdout=log, stderr=subprocess.STDOUT)


def finish(process: subprocess.Popen[bytes], tmp_path: Path) -> str:
    try:
        process.wait(SWEEP_GUARD_S)
    finally:
        if process.poll() is None:
            process.kill()
    return (tmp_path / "sweep.log").read_text(errors="replace")


def node_prefix(node: Any) -> str:
    return node.node_id[:12]


def test_a_cli_sweep_spreads_its_runs_over_the_worker_nodes_and_records_each_runs_node(
        cluster: dict[str, Any], tmp_path: Path) -> None:
    process = start_sweep(tmp_path, write_sweep(tmp_path, "spread", seeds=4, budget=2048), cluster["address"])
    log = finish(process, tmp_path)
    assert process.returncode == 0, log
    store = RunStore(tmp_path / "lab")
    runs = store.list_runs()
    assert len(runs) == 4 and {r["status"] for r in runs} == {"completed"}, log
    nodes = {store.get_run(r["id"])["node"] for r in runs}
    prefixes = {name: node_prefix(node) for name, node in cluster["nodes"].items()}
    # Three slots (node_a's one CPU, node_b's two) for three runs at a time: both workers trained, the head none.
    assert {n.split("@")[0] for n in nodes} == set(prefixes.values()), (nodes, prefixes)
    assert all(n.endswith("@127.0.0.1") for n in nodes)
    sweep = SweepStore(tmp_path / "lab").find("spread")
    assert {row["node"] for row in sweep_table(tmp_path / "lab", sweep["id"])} == nodes  # the Sweeps table's column
    for run in runs:  # the checkpoints crossed Ray into this lab home
        assert (tmp_path / "lab" / run["name"] / "final.pt").is_file()


@pytest.mark.timeout(1200)  # eight runs, some twice, on a shared 2-core machine (a hang guard, not a speed check)
def test_removing_a_worker_node_mid_sweep_resumes_its_runs_on_the_other_and_the_sweep_completes(
        cluster: dict[str, Any], tmp_path: Path) -> None:
    home = tmp_path / "lab"
    budget = 4096
    process = start_sweep(tmp_path, write_sweep(tmp_path, "lossy", seeds=8, budget=budget), cluster["address"])
    doomed = cluster["nodes"]["node_b"]

    def checkpointed_on_doomed_node() -> list[int]:
        if not (home / "ppo_lab.sqlite3").exists():
            return []
        store = RunStore(home)
        try:
            return [r["id"] for r in store.list_runs(status=["running"])
                    if (store.get_run(r["id"])["node"] or "").startswith(node_prefix(doomed))
                    and any(c["kind"] == "latest" for c in store.checkpoints(r["id"]))]
        finally:
            store.close()

    try:
        wait_until(checkpointed_on_doomed_node, "a run on node_b to ship its first latest.pt", timeout=SWEEP_GUARD_S)
    except AssertionError:
        process.kill()
        raise AssertionError((tmp_path / "sweep.log").read_text(errors="replace")) from None
    removed_at = time.time()
    cluster["cluster"].remove_node(doomed)
    log = finish(process, tmp_path)
    assert process.returncode == 0, log

    store = RunStore(home)
    runs = [store.get_run(r["id"]) for r in store.list_runs()]
    assert len(runs) == 8 and {r["status"] for r in runs} == {"completed"}, log
    lost = {r["id"]: store.events(r["id"], kinds=(RETRY_EVENT,)) for r in runs}
    lost = {run_id: events for run_id, events in lost.items() if events}
    assert lost, f"no run was lost with node_b: {log}"
    for run_id, events in lost.items():
        run = store.get_run(run_id)
        assert len(events) == 1, events  # resumed once
        data = events[0]["data"]
        assert events[0]["created"] >= removed_at
        if data["node"] is None:  # placed on node_b but lost before its actor reported in: nothing trained yet
            assert data["reached_step"] == data["resume_step"] == data["steps_lost"] == 0, data
        else:
            assert data["node"].startswith(node_prefix(doomed)), data
        assert 0 <= data["steps_lost"] <= CHECKPOINT_INTERVAL, data  # only the steps since the last latest.pt
        assert data["resume_step"] % CHECKPOINT_INTERVAL == 0  # a latest.pt's step (0: lost before its first)
        assert not run["node"].startswith(node_prefix(doomed))  # finished on the live node
        assert run["global_step"] >= budget and run["attempt"] == 2
        steps = [m["global_step"] for m in store.metrics(run_id)]
        assert steps == sorted(set(steps)), "the resumed attempt continued the same curve, nothing doubled"
        assert steps[-1] >= budget
        if data["resume_step"]:
            assert any(e["data"].get("step") == data["resume_step"] for e in store.events(run_id, kinds=("resumed",)))
    # The run waited for had shipped a latest.pt: it continued from there, not from step 0.
    assert any(events[0]["data"]["resume_step"] > 0 for events in lost.values())
    sweep = SweepStore(home).find("lossy")
    assert sweep["outcome"] == "completed"

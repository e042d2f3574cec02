"""Ray scaling on one machine: the same 4-run CLI sweep on 1 worker node x 1 CPU, then on 2 worker nodes x 1 CPU.

Each arm starts its own ``ray.cluster_utils.Cluster`` (a head with no CPUs + the worker nodes, all bound to
127.0.0.1), then times ``python -m ppo_core sweep FILE --executor ray --ray-address <head>`` from its start to
its exit (the cluster's own start-up is not counted; each run's actor start-up is). Same runs in both arms:
CartPole-v1, seeds 0..3, ``--steps`` env steps each, max_concurrent 4 (Ray queues what does not fit).

    python -m bench.ray_scaling --steps 20000
    python -m bench.ray_scaling --steps 10000 --busy 1 --worker-niceness 15   # Ray's own default priority

``--worker-niceness`` sets the nodes' ``RAY_worker_niceness`` (default: the lab's, 0; Ray's own is 15);
``--busy N`` keeps N busy-loop processes at normal priority running through both arms, as a machine doing
something else (a dashboard, a local run, another test).
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from ppo_core.runs.ray_cluster import WORKER_PRIORITY_ENV

ROOT = Path(__file__).resolve().parents[1]
CONFIG = "{env_id: CartPole-v1, num_envs: 4, num_steps: 128, num_minibatches: 4, update_epochs: 4}"


def sweep_seconds(nodes: int, steps: int) -> float:
    """Wall-clock seconds of the sweep on a fresh cluster of ``nodes`` worker nodes x 1 CPU."""
    from ray.cluster_utils import Cluster

    temp = tempfile.mkdtemp(prefix="rs-", dir="/tmp")
    os.environ["RAY_TMPDIR"] = temp  # Ray's socket paths short, its "current cluster" file out of /tmp/ray
    os.environ.setdefault(*WORKER_PRIORITY_ENV)  # the nodes' workers at our priority (ray_cluster.py)
    cluster = Cluster(initialize_head=False)
    try:
        cluster.add_node(num_cpus=0, node_ip_address="127.0.0.1", include_dashboard=False)
        for index in range(nodes):
            cluster.add_node(num_cpus=1, resources={f"node_{index}": 1}, node_ip_address="127.0.0.1")
        cluster.wait_for_nodes()
        sweep = Path(temp) / "scaling.yaml"
        sweep.write_text(f"name: scaling\nexecutor: ray\nmax_concurrent: 4\nbudget: {steps}\nseeds: [0, 1, 2, 3]\n"
                         f"config: {CONFIG}\n")
        env = {**os.environ, "PPO_LAB_HOME": str(Path(temp) / "lab"), "PYTHONPATH": str(ROOT)}
        env.pop("RAY_ADDRESS", None)
        started = time.perf_counter()
        done = subprocess.run([sys.executable, "-m", "ppo_core", "sweep", str(sweep), "--ray-address",
                               cluster.address], cwd=ROOT, env=env, capture_output=True, text=True)
        seconds = time.perf_counter() - started
        if done.returncode != 0:
            raise SystemExit(f"the sweep on {nodes} node(s) failed:\n{done.stdout[-2000:]}{done.stderr[-2000:]}")
        print(f"{nodes} node(s): {seconds:.1f} s; per run (s after the first run's creation): "
              + "; ".join(_timeline(Path(temp) / "lab")), flush=True)
        return seconds
    finally:
        cluster.shutdown()
        shutil.rmtree(temp, ignore_errors=True)


def _timeline(home: Path) -> list[str]:
    """Each run: when its trainer began on a node (its ``engine`` event), when it ended, and the node."""
    from ppo_core.store.run_store import RunStore

    store = RunStore(home)
    try:
        runs = [store.get_run(r["id"]) for r in store.list_runs()]
        zero = min(r["created"] for r in runs)
        out = []
        for run in sorted(runs, key=lambda r: r["id"]):
            began = store.events(run["id"], kinds=("engine",))[:1]
            start = f"{began[0]['created'] - zero:.0f}" if began else "-"
            out.append(f"{run['name'].rsplit('-', 1)[-1]} trained {start}..{run['ended'] - zero:.0f} on "
                       f"{run['node']}")
        return out
    finally:
        store.close()


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=20_000, help="env steps per run")
    parser.add_argument("--worker-niceness", type=int, default=None,
                        help="the nodes' RAY_worker_niceness (default: the lab's, 0; Ray's own default is 15)")
    parser.add_argument("--busy", type=int, default=0, help="busy-loop processes running beside the sweeps")
    args = parser.parse_args()
    if args.worker_niceness is not None:
        os.environ[WORKER_PRIORITY_ENV[0]] = str(args.worker_niceness)
    busy = [subprocess.Popen([sys.executable, "-c", "while True: pass"]) for _ in range(args.busy)]
    try:
        load = os.getloadavg()[0]
        one = sweep_seconds(1, args.steps)
        two = sweep_seconds(2, args.steps)
    finally:
        for proc in busy:
            proc.kill()
    niceness = os.environ.get(*WORKER_PRIORITY_ENV)
    print(f"4 runs x {args.steps:,} steps, worker niceness {niceness}, {args.busy} busy process(es): 1 node x 1 CPU "
          f"{one:.1f} s, 2 nodes x 1 CPU {two:.1f} s, ratio {two / one:.2f}x (load average at start {load:.1f}, "
          f"end {os.getloadavg()[0]:.1f}, {os.cpu_count()} cores)")


if __name__ == "__main__":
    main()

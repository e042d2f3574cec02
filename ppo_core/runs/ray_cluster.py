"""Connecting to Ray: the one place that imports ``ray``, starts or joins a cluster, and disconnects.

Why its own module: the executor (the manager's side, :mod:`ppo_core.runs.ray_executor`), the actor (the
worker's side, :mod:`ppo_core.runs.ray_actor`), the sweep runner and the tests all need Ray's module, the
install hint when it is missing, and how the workers get our code, but none of them owns the connection.
Ray stays optional: ``ray`` is imported only inside :func:`require_ray` (and read from ``sys.modules`` by
:func:`shutdown_ray`), so importing this module never needs it.
"""

from __future__ import annotations

import os
import socket
import sys
import threading
from collections.abc import Callable
from pathlib import Path
from types import ModuleType
from typing import Any

RAY_MISSING = "the 'ray' executor needs Ray, which is not installed: pip install -r requirements-ray.txt"

_init_lock = threading.Lock()

#: Ray's setting (read by every Ray process it starts, from the environment) that a node the lab starts
#: itself gets: a local instance here, and the tests' and benches' clusters. Ray starts its workers at nice 15,
#: so on a machine doing anything else (the dashboard, a local run, another test) a Ray run got a sliver of a
#: core where the process executor's run gets a full one (BENCHMARKS.md, "Ray workers' priority"); 0 keeps
#: them at the priority of the process that starts them. A user's own ``ray start`` can set it the same way.
WORKER_PRIORITY_ENV = ("RAY_worker_niceness", "0")

#: Ray's switch for one-machine clusters. On (Linux's default), a driver turns a 127.0.0.1 / localhost address
#: into this machine's outward IP before dialling it; a head bound to the loopback only (``ray start --head
#: --node-ip-address 127.0.0.1``) does not listen there, and the driver waits for ever.
OUTWARD_IP_SWITCH = "RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER"


def require_ray() -> ModuleType:
    """The ``ray`` module, or a RuntimeError saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RuntimeError(RAY_MISSING) from None
    return ray


def project_root() -> Path:
    """The folder holding the ``ppo_core`` package (put on the workers' PYTHONPATH for a local instance)."""
    return Path(__file__).resolve().parents[2]


def default_runtime_env(address: str | None) -> dict[str, Any]:
    """How the workers get our code: a local instance shares this disk, so PYTHONPATH is enough; a remote
    cluster gets the ``ppo_core`` package uploaded (``py_modules``), since no shared filesystem is assumed."""
    if address in (None, "", "local"):
        return {"env_vars": {"PYTHONPATH": str(project_root())}}
    return {"py_modules": [str(project_root() / "ppo_core")]}


def ensure_ray(address: str | None = None, runtime_env: dict[str, Any] | None = None, **init_kwargs: Any) -> None:
    """Connect to the cluster at ``address`` unless Ray is already initialised.

    No address: ``$RAY_ADDRESS`` if set (Ray's own setting, so ``RAY_ADDRESS=ray://head:10001 streamlit run
    app.py`` points the whole dashboard at a cluster), else a new local instance. An existing connection
    wins (tests and scripts may call ``ray.init`` themselves with their own options).
    """
    ray = require_ray()
    with _init_lock:
        if ray.is_initialized():
            return
        address = address or os.environ.get("RAY_ADDRESS") or None
        env = default_runtime_env(address) if runtime_env is None else runtime_env
        options: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False, **init_kwargs}
        os.environ.setdefault(*WORKER_PRIORITY_ENV)  # a new local instance's nodes read it; a cluster's have theirs
        reach = head_reach(address)
        if reach is not None and not any(reach):
            raise RuntimeError(_unreachable_text(address))
        if reach == (True, False) and OUTWARD_IP_SWITCH not in os.environ:  # a head on the loopback only
            keep_driver_on_loopback(ray)
        if threading.current_thread() is threading.main_thread():
            ray.init(address=address, runtime_env=env, **options)
        else:
            _init_in_keeper_thread(lambda: ray.init(address=address, runtime_env=env, **options))


def head_reach(address: str | None) -> tuple[bool, bool] | None:
    """Whether a head answers at a ``host:port`` address as given, and where Ray will dial it (a loopback host on
    this machine's outward IP); None for what Ray resolves itself (none, "auto", "local", ``ray://``, IPv6)."""
    host, port = _host_port(address)
    if host is None:
        return None
    given = _answers(host, port)
    return given, _answers(_outward_ip(), port) if host in _LOOPBACK else given


def unreachable(address: str | None) -> str | None:
    """What is wrong with an address where no head answers, in one sentence (None: one does, or Ray resolves
    it itself). Ray would retry such an address for ever, printing only its own low-level warnings."""
    reach = head_reach(address)
    return _unreachable_text(address) if reach is not None and not any(reach) else None


def _unreachable_text(address: str | None) -> str:
    port = _host_port(address)[1]
    return (f"no Ray cluster answers at {address} (nothing listens on port {port} there): start one with "
            "`ray start --head`, or give the address it printed")


_LOOPBACK = ("127.0.0.1", "localhost")


def _host_port(address: str | None) -> tuple[str | None, int]:
    """A ``host:port`` address's parts; (None, 0) for anything else (Ray's own forms, IPv6), left to Ray."""
    host, _, port = (address or "").rpartition(":")
    if not host or ":" in host or "/" in host or not port.isdigit():
        return None, 0
    return host, int(port)


def keep_driver_on_loopback(ray: ModuleType) -> None:
    """Ray's switch off for this process and the ones it starts. Ray reads the variable once, at its import,
    so an imported Ray's constant is set as well (where this Ray version has it)."""
    os.environ[OUTWARD_IP_SWITCH] = "0"
    constants = getattr(getattr(ray, "_private", None), "ray_constants", None)
    if hasattr(constants, "ENABLE_RAY_CLUSTER"):
        constants.ENABLE_RAY_CLUSTER = False


def _answers(host: str, port: int) -> bool:
    try:
        with socket.create_connection((host, port), timeout=2):
            return True
    except OSError:
        return False


def _outward_ip() -> str:
    """This machine's address towards the network, found as Ray finds it (a UDP socket's own: nothing is sent)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        try:
            probe.connect(("10.255.255.255", 1))
            return probe.getsockname()[0]
        except OSError:
            return "127.0.0.1"


def _init_in_keeper_thread(init: Callable[[], Any]) -> None:
    """Run ``ray.init`` in a thread that lives as long as the process.

    Why: a local instance's processes (GCS, raylet) share the fate of the *thread* that started them (Linux's
    parent-death signal fires when that thread ends). Executors start runs from short-lived owner threads
    (or a Streamlit script thread), so initialising there killed Ray as soon as the first run ended.
    """
    ready = threading.Event()
    failure: list[BaseException] = []

    def keep() -> None:
        try:
            init()
        except BaseException as exc:  # handed to the caller below
            failure.append(exc)
            ready.set()
            return
        ready.set()
        threading.Event().wait()  # never set: this thread (and so the Ray processes) lives until the process exits

    threading.Thread(target=keep, name="ppo-lab-ray-keeper", daemon=True).start()
    ready.wait()
    if failure:
        raise failure[0]


def cluster_identity() -> dict[str, str] | None:
    """The cluster this process is connected to: its GCS address and its session (a new one at every start of
    the cluster); None where Ray does not say (a Ray Client connection)."""
    try:
        context = require_ray().get_runtime_context()
        return {"address": str(context.gcs_address), "session": str(context.get_session_name())}
    except Exception:  # an identity Ray cannot give is unknown, never an error of the run
        return None


def node_label(node_id: str | None) -> str | None:
    """A Ray node as a run's ``node`` column shows it: ``<first 12 hex of its node id>@<its IP>``. The id
    tells apart nodes that share a host and an IP (a test cluster on one machine); ``ray list nodes`` shows
    the full one. The IP is the cluster's own record of the node (an actor cannot reliably name its own)."""
    if not node_id:
        return None
    try:
        ip = next((n.get("NodeManagerAddress") for n in require_ray().nodes() if n.get("NodeID") == node_id), None)
    except Exception:  # the label is for reading; a cluster that cannot say leaves the id alone
        ip = None
    return f"{node_id[:12]}@{ip}" if ip else node_id[:12]


def sweep_node(node_id: str | None, sweep: Callable[[], Any]) -> None:
    """Send ``sweep`` (the actor module's folder sweep) to a dead actor's node, fire and forget; soft
    affinity: a node that is gone for good has nothing left to clean, elsewhere it removes only dead owners'."""
    if not node_id:
        return
    ray = require_ray()
    try:
        # Late: Ray is an optional extra, imported only once a Ray run needs it (see require_ray).
        from ray.util.scheduling_strategies import NodeAffinitySchedulingStrategy

        task = ray.remote(num_cpus=0, max_retries=0)(sweep)
        task.options(scheduling_strategy=NodeAffinitySchedulingStrategy(node_id, soft=True)).remote()
    except Exception:  # clean-up is best effort; the next actor on that node sweeps too
        pass


def shutdown_ray() -> None:
    """Disconnect from Ray (and stop the local instance this process started), if connected. For processes
    that own their Ray session, like the sweep runner; a no-op when Ray was never imported."""
    ray = sys.modules.get("ray")
    if ray is not None and ray.is_initialized():
        ray.shutdown()


__all__ = ["RAY_MISSING", "default_runtime_env", "ensure_ray", "node_label", "project_root", "require_ray",
           "shutdown_ray", "sweep_node"]

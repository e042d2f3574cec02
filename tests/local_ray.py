"""A run manager on a fresh local Ray instance, for the search tests that run trials on Ray."""

from __future__ import annotations

import shutil
import tempfile
import threading
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from ppo_core.runs.manager import RunManager


@contextmanager
def local_ray_manager(home: Path, max_concurrent: int) -> Iterator[RunManager]:
    """Start local Ray (2 CPUs, short socket paths under /tmp), yield a RayExecutor manager, tear both down."""
    pytest.importorskip("ray", reason="Ray is not installed (pip install -r requirements-ray.txt)")
    import ray

    from ppo_core.runs.ray_cluster import default_runtime_env, ensure_ray
    from ppo_core.runs.ray_executor import RayExecutor

    temp_dir = tempfile.mkdtemp(prefix="ray-", dir="/tmp")  # Ray's socket paths must stay short
    starter = threading.Thread(target=ensure_ray, args=("local", default_runtime_env(None)),
                               kwargs={"num_cpus": 2, "include_dashboard": False, "_temp_dir": temp_dir})
    starter.start()
    starter.join()
    manager = RunManager(home, max_concurrent=max_concurrent, executor=RayExecutor())
    try:
        yield manager
    finally:
        manager.shutdown(timeout=20)
        ray.shutdown()
        shutil.rmtree(temp_dir, ignore_errors=True)

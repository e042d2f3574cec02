"""What both benchmarks share: a quiet single-thread process, the machine description, result files.

Each measurement runs in a fresh process (``python -m bench.<script> --worker ...``) so no run inherits
another's warm caches, allocator state or torch thread pool; these helpers keep that plumbing in one place.
"""

from __future__ import annotations

import json
import os
import platform
import statistics
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

REPO_ROOT = Path(__file__).resolve().parent.parent
RESULTS_DIR = REPO_ROOT / "bench" / "results"
#: The seed notebook's code as a runnable script, in ../shared/seed/ beside the repository (or $PPO_SEED_SCRIPT);
#: imported from its path, never copied into the project.
SEED_SCRIPT = Path(os.environ.get("PPO_SEED_SCRIPT", REPO_ROOT.parent / "shared" / "seed" / "seed_ppo.py"))
STEPS_PER_UPDATE = 4096  # the notebook's steps_per_rollout, = the seed preset's num_envs * num_steps


def load_seed_notebook(seed: int) -> Any:
    """Import seed_ppo.py from its path as a fresh module and seed torch and numpy as the benches do (the
    notebook sets no seed itself); the caller then wraps what it measures and calls ``run_ppo()``."""
    import importlib.util

    import numpy as np
    import torch

    if not SEED_SCRIPT.is_file():
        raise SystemExit(f"the seed notebook's script is missing: expected {SEED_SCRIPT} (../shared/seed/ beside "
                         "the repository); set PPO_SEED_SCRIPT to its path")
    spec = importlib.util.spec_from_file_location("seed_ppo", SEED_SCRIPT)
    assert spec and spec.loader, SEED_SCRIPT
    notebook = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(notebook)
    torch.manual_seed(seed)
    np.random.seed(seed)
    return notebook


def quiet_single_thread() -> None:
    """Pin torch to one thread and render headless: the benchmark rules, applied before any work.

    One thread because the machine has two cores shared by two benchmark processes; torch's default pool
    would oversubscribe them and make every timing depend on the neighbour.
    """
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    import torch

    torch.set_num_threads(1)


def machine_info() -> dict[str, Any]:
    """The facts a reader needs to compare these numbers with theirs."""
    import gymnasium
    import numpy
    import torch

    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    info = {"nproc": os.cpu_count(), "cpu": cpu, "python": platform.python_version(),
            "torch": torch.__version__, "gymnasium": gymnasium.__version__, "numpy": numpy.__version__}
    try:
        import stable_baselines3

        info["stable_baselines3"] = stable_baselines3.__version__
    except ImportError:
        info["stable_baselines3"] = None
    try:
        info["load_avg_1min"] = os.getloadavg()[0]
    except OSError:
        pass
    return info


def run_worker(module: str, args: Sequence[str], timeout: float | None = None) -> dict[str, Any]:
    """Run ``python -m <module> --worker <args>`` in a fresh process; return the JSON it prints last.

    The worker's stderr passes through (progress lines); its last stdout line is the result.
    """
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               SDL_VIDEODRIVER="dummy", OMP_NUM_THREADS="1")
    proc = subprocess.run([sys.executable, "-m", module, "--worker", *args], cwd=REPO_ROOT, env=env,
                          stdout=subprocess.PIPE, text=True, timeout=timeout, check=False)
    lines = [line for line in proc.stdout.splitlines() if line.strip()]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"worker {module} {' '.join(args)} failed with exit code {proc.returncode}")
    return json.loads(lines[-1])


def start_worker(module: str, args: Sequence[str]) -> subprocess.Popen[str]:
    """Like :func:`run_worker` but returns the running process, for running two side by side."""
    env = dict(os.environ, PYTHONPATH=str(REPO_ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""),
               SDL_VIDEODRIVER="dummy", OMP_NUM_THREADS="1")
    return subprocess.Popen([sys.executable, "-m", module, "--worker", *args], cwd=REPO_ROOT, env=env,
                            stdout=subprocess.PIPE, text=True)


def finish_worker(proc: subprocess.Popen[str], what: str) -> dict[str, Any]:
    """Wait for a worker from :func:`start_worker` and parse its last stdout line."""
    out, _ = proc.communicate()
    lines = [line for line in (out or "").splitlines() if line.strip()]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(f"worker {what} failed with exit code {proc.returncode}")
    return json.loads(lines[-1])


def dispatch(args: Any, argv: Sequence[str] | None, module: str, worker_main: Any, orchestrate: Any) -> None:
    """The end of every bench script's main(): record the command line (for the results file), then run
    as a measuring worker (``--worker``, started by the orchestrator) or as the orchestrator."""
    args.command_line = f"python -m {module} " + " ".join(sys.argv[1:] if argv is None else argv)
    (worker_main if args.worker else orchestrate)(args)


def emit_result(result: dict[str, Any]) -> None:
    """A worker's last act: its result as one JSON line on stdout (everything else goes to stderr)."""
    sys.stdout.write(json.dumps(result) + "\n")
    sys.stdout.flush()


#: Set by a worker to tell its lines apart from its neighbour's (two workers share one terminal).
LOG_TAG = ""


def log(message: str) -> None:
    """Progress for people, on stderr so it never mixes with a worker's JSON result."""
    sys.stderr.write(f"[{time.strftime('%H:%M:%S')}]{LOG_TAG} {message}\n")
    sys.stderr.flush()


def save_results(name: str, payload: dict[str, Any]) -> Path:
    """Write ``bench/results/<name>-<UTC stamp>.json`` (git-ignored) and return its path."""
    RESULTS_DIR.mkdir(parents=True, exist_ok=True)
    path = RESULTS_DIR / f"{name}-{time.strftime('%Y%m%dT%H%M%SZ', time.gmtime())}.json"
    path.write_text(json.dumps(payload, indent=2))
    return path


def median(values: Sequence[float]) -> float:
    return statistics.median(values) if values else float("nan")


def spread(values: Sequence[float]) -> str:
    """``min-max`` of the values, the honest spread for three to five repeats."""
    if not values:
        return "-"
    return f"{min(values):,.0f}-{max(values):,.0f}" if max(values) >= 100 else f"{min(values):.1f}-{max(values):.1f}"


def parse_int_list(text: str) -> list[int]:
    """``"0,1,2"`` or ``"0-4"`` -> list of ints (for --seeds)."""
    values: list[int] = []
    for part in text.split(","):
        part = part.strip()
        if not part:
            continue
        if "-" in part:
            lo, hi = part.split("-", 1)
            values.extend(range(int(lo), int(hi) + 1))
        else:
            values.append(int(part))
    return values

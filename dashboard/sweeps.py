"""The Sweeps page's helpers: read a sweep from the form, start its runner process, draw its results.

Why a runner process (``python -m ppo_core.sweep FILE``) instead of queueing on the dashboard's manager: a
sweep chooses its own executor (e.g. Ray, whose driver session then lives outside the Streamlit server) and
its own concurrency limit, and it goes on through page reruns and browser tabs closing. The runner is exactly
the CLI's sweep, so a sweep started here and one started in a terminal behave the same; both land in the
same store, and their runs can be stopped and tuned from the Live page like any other (the store carries the
stop flag).
"""

from __future__ import annotations

import importlib.util
import json
import math
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pandas as pd
import plotly.graph_objects as go
import yaml

from ppo_core.config import ConfigError
from ppo_core.sweep import SweepSpec, SweepStore, parse_sweep

SWEEP_PARAM = "sweep"  # ?sweep=<id> selects a sweep, like ?run=<id> a run
RUNNER_START_TIMEOUT_S = 60.0
EXAMPLE_SWEEP = """\
name: pendulum-lr
preset: pendulum
budget: 60000
grid:
  learning_rate: [0.001, 0.0003]
  ent_coef: [0.0, 0.01]
seeds: [0]
"""


def ray_installed() -> bool:
    """Whether the optional Ray extra is importable (checked without importing it)."""
    return importlib.util.find_spec("ray") is not None


def spec_from_text(text: str, *, executor: str, max_concurrent: int, ray_address: str | None) -> SweepSpec:
    """The form's YAML (or JSON, a subset of YAML) plus its executor settings, validated; ConfigError otherwise."""
    try:
        data = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise ConfigError("sweep", "<form>", f"valid YAML ({' '.join(str(exc).split())})") from None
    if not isinstance(data, dict):
        raise ConfigError("sweep", data, "a mapping with grid or random, seeds, ... (see the example)")
    data = {**data, "executor": executor, "max_concurrent": max_concurrent, "ray_address": ray_address or None}
    return parse_sweep(data)


def start_runner(home: Path, spec: SweepSpec) -> int:
    """Write the sweep file under ``home/sweeps/`` and start its runner; return the sweep id once recorded.

    Raises ConfigError when the name is taken, RuntimeError with the runner's last words if it exits early.
    """
    sweeps = SweepStore(home)
    if sweeps.find(spec.name) is not None:
        raise ConfigError("name", spec.name, "a sweep name not used before (choose another)")
    folder = home / "sweeps"
    folder.mkdir(parents=True, exist_ok=True)
    path = folder / f"{spec.name}.json"
    path.write_text(json.dumps(spec.source, indent=2, default=str))
    log_path = folder / f"{spec.name}.log"
    root = str(Path(__file__).resolve().parents[1])
    env = dict(os.environ, PPO_LAB_HOME=str(home),
               PYTHONPATH=os.pathsep.join(p for p in (root, os.environ.get("PYTHONPATH")) if p))
    with open(log_path, "ab") as log:
        process = subprocess.Popen([sys.executable, "-m", "ppo_core.sweep", str(path)], cwd=root, env=env,
                                   stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
    deadline = time.monotonic() + RUNNER_START_TIMEOUT_S
    while time.monotonic() < deadline:
        found = sweeps.find(spec.name)
        if found is not None:
            return int(found["id"])
        if process.poll() is not None:
            lines = log_path.read_text(errors="replace").strip().splitlines()
            raise RuntimeError(lines[-1] if lines else f"the sweep runner exited with code {process.returncode}")
        time.sleep(0.2)
    raise RuntimeError(f"the sweep runner did not record the sweep within {RUNNER_START_TIMEOUT_S:.0f} s "
                       f"(see {log_path})")


def trials_frame(spec: SweepSpec) -> pd.DataFrame:
    """What a sweep will queue: one row per trial, its swept values and its seeds."""
    rows = [{"trial": t.index, **t.params, "seeds": ", ".join(map(str, spec.seeds))} for t in spec.trials]
    return pd.DataFrame(rows)


def results_frame(rows: list[dict[str, Any]]) -> pd.DataFrame:
    return pd.DataFrame(rows)


def _dimension(label: str, values: list[Any]) -> dict[str, Any]:
    """A parallel-coordinates axis; text values (activation, reward_mode) become ticks at 0, 1, ..."""
    if all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in values if v is not None):
        numbers = [float("nan") if v is None else float(v) for v in values]
        known = [n for n in numbers if math.isfinite(n)]
        if known and min(known) > 0 and max(known) / min(known) >= 100:
            # Learning rates and the like span decades: on a linear axis all but the largest sit at the bottom.
            return {"label": f"log10 {label}", "values": [math.log10(n) if n > 0 else float("nan") for n in numbers]}
        return {"label": label, "values": numbers}
    names = sorted({str(v) for v in values})
    return {"label": label, "values": [names.index(str(v)) for v in values], "tickvals": list(range(len(names))),
            "ticktext": names}


def parallel_coordinates(rows: list[dict[str, Any]], params: list[str]) -> go.Figure:
    """One line per run through its swept values and seed to its best 100-episode mean (the colour too)."""
    scored = [r for r in rows if r.get("best_mean_return") is not None]
    fig = go.Figure()
    if scored:
        best = [r["best_mean_return"] for r in scored]
        dims = [_dimension(p, [r.get(p) for r in scored]) for p in params]
        if len({r["seed"] for r in scored}) > 1:  # one seed for all: an axis that says nothing
            dims.append(_dimension("seed", [r["seed"] for r in scored]))
        dims.append({"label": "best mean return", "values": best})
        fig.add_trace(go.Parcoords(line={"color": best, "colorscale": "Viridis", "showscale": True,
                                         "colorbar": {"title": {"text": "best mean"}}}, dimensions=dims))
    fig.update_layout(height=380, margin={"l": 60, "r": 40, "t": 50, "b": 20})
    return fig


__all__ = ["EXAMPLE_SWEEP", "SWEEP_PARAM", "parallel_coordinates", "ray_installed", "results_frame",
           "spec_from_text", "start_runner", "trials_frame"]

"""Sweeps: a grid or random search over chosen hyperparameters x seeds, queued on an executor.

A sweep file (YAML or JSON) says what to search::

    name: lr-ent                      # optional (default: the file's stem); prefixes every run's name
    preset: pendulum                  # optional base preset (default: PPOConfig's defaults)
    config: {num_envs: 8}             # optional overrides of the base (or a path to a config file)
    budget: 200000                    # optional: total_timesteps of every run
    grid: {learning_rate: [1e-4, 3e-4], ent_coef: [0.0, 0.01]}      # every combination ...
    # random: {learning_rate: {low: 1e-5, high: 1e-3, log: true}, activation: [relu, tanh]}
    # trials: 8                       # ... or this many random draws (sample_seed fixes them)
    seeds: [0, 1]                     # every trial runs once per seed (a run group)
    executor: process                 # process | thread | ray
    max_concurrent: 2                 # runs of this sweep training at once
    ray_address: null                 # with executor ray: the cluster (null: a local Ray instance)

Every trial's config is validated with :class:`~ppo_core.config.PPOConfig` before anything is queued, so a
bad value fails the whole sweep at once with a :class:`~ppo_core.config.ConfigError` naming the field.
The sweep is recorded in two small tables of the lab's SQLite file (``sweeps``, ``sweep_runs``; the run
store has no place for it), created here with CREATE TABLE IF NOT EXISTS; the runs themselves are ordinary
runs (each trial one run group), so the Live, Replay and Checkpoints pages show them like any other.

``python -m ppo_core.sweep FILE`` (and, once wired, ``python -m ppo_core sweep FILE``) runs
:func:`sweep_main`: it records the sweep, queues the runs on its own run manager and waits for them.
"""

from __future__ import annotations

import argparse
import difflib
import itertools
import json
import math
import os
import random
import signal
import socket
import sqlite3
import sys
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NoReturn, get_type_hints

import yaml

from ppo_core.config import ConfigError, PPOConfig, coerce, field_spec, read_config_file
from ppo_core.paths import check_run_name, lab_home
from ppo_core.solved import solved_threshold

EXECUTOR_NAMES = ("process", "thread", "ray")
SWEEP_KEYS = ("name", "preset", "config", "budget", "grid", "random", "trials", "seeds", "executor",
              "max_concurrent", "ray_address", "sample_seed")
MAX_RUNS = 1000  # a typo like a 100-value grid of 5 params must not queue ten billion runs
SOLVED_WINDOW = 100  # episodes in the moving mean that must reach the threshold
EXIT_OK, EXIT_RUNS_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 130


# ---------------------------------------------------------------------- the sweep file
@dataclass(frozen=True)
class RandomParam:
    """A random-search dimension: a number range (``log``: uniform in log space) or a list of choices."""

    name: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple[Any, ...] | None = None

    def sample(self, rng: random.Random) -> Any:
        if self.choices is not None:
            return self.choices[rng.randrange(len(self.choices))]
        assert self.low is not None and self.high is not None
        if self.log:
            value = math.exp(rng.uniform(math.log(self.low), math.log(self.high)))
        else:
            value = rng.uniform(self.low, self.high)
        if field_spec(self.name).kind is int:
            return int(min(max(round(value), math.ceil(self.low)), math.floor(self.high)))
        return value


@dataclass(frozen=True)
class Trial:
    """One point of the search: the swept values; every seed of the sweep runs it."""

    index: int  # 0-based, in the order trials are queued
    params: dict[str, Any]


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file."""

    name: str
    base: PPOConfig  # preset + config + budget, before the swept values
    trials: tuple[Trial, ...]
    seeds: tuple[int, ...]
    executor: str = "process"
    max_concurrent: int = 2
    ray_address: str | None = None
    grid: dict[str, list[Any]] | None = None
    random: dict[str, RandomParam] | None = None
    sample_seed: int = 0
    preset: str | None = None
    source: dict[str, Any] = field(default_factory=dict)  # the file's mapping (a config file inlined): recorded

    @property
    def params(self) -> list[str]:
        """The swept hyperparameters, in file order."""
        return list(self.grid or self.random or {})

    @property
    def num_runs(self) -> int:
        return len(self.trials) * len(self.seeds)

    def trial_config(self, trial: Trial) -> PPOConfig:
        return self.base.replace(**trial.params)

    def with_options(self, *, name: str | None = None, executor: str | None = None, max_concurrent: int | None = None,
                     ray_address: str | None = None) -> SweepSpec:
        """The same search with command-line / form overrides of where and how it runs (validated)."""
        data = dict(self.source)
        for key, value in (("name", name), ("executor", executor), ("max_concurrent", max_concurrent),
                           ("ray_address", ray_address)):
            if value is not None:
                data[key] = value
        return parse_sweep(data, default_name=self.name)


def load_sweep_file(path: str | Path) -> SweepSpec:
    """Read and validate a YAML (.yaml/.yml) or JSON sweep file; ConfigError naming the field otherwise."""
    path = Path(path)
    try:
        text = path.read_text()
        data = yaml.safe_load(text) if path.suffix.lower() in (".yaml", ".yml") else json.loads(text)
    except (OSError, UnicodeDecodeError, ValueError, yaml.YAMLError) as exc:
        reason = " ".join(str(exc).split())
        raise ConfigError("sweep", str(path), f"a readable YAML or JSON sweep file ({reason})") from None
    return parse_sweep(data, default_name=path.stem, base_dir=path.parent)


def parse_sweep(data: Any, *, default_name: str = "sweep", base_dir: Path | None = None) -> SweepSpec:
    """Validate a sweep mapping (see the module docstring) into a :class:`SweepSpec`."""
    if not isinstance(data, Mapping):
        raise ConfigError("sweep", data, "a mapping with grid or random, seeds, ... (see ppo_core/sweep.py)")
    for key in data:
        if key not in SWEEP_KEYS:
            close = difflib.get_close_matches(str(key), SWEEP_KEYS, n=2)
            hint = f"did you mean {', '.join(close)}? " if close else ""
            raise ConfigError(str(key), data[key], f"unknown sweep key; {hint}known: {', '.join(SWEEP_KEYS)}")
    name = _name(data.get("name"), default_name)
    data = dict(data)
    if isinstance(data.get("config"), str):  # a config file: inline it, so the recorded sweep stands on its own
        path = Path(data["config"])
        data["config"] = read_config_file(path if path.is_absolute() or base_dir is None else base_dir / path)
    base, preset = _base_config(data)
    if data.get("grid") is not None and data.get("random") is not None:
        raise ConfigError("random", data["random"], "not together with grid: a sweep is a grid or a random search")
    grid = _grid(data["grid"]) if data.get("grid") is not None else None
    rand = _random(data["random"]) if data.get("random") is not None else None
    if rand is None and data.get("trials") is not None:
        raise ConfigError("trials", data["trials"], "only with random (a grid runs every combination)")
    trials_count = _int("trials", data.get("trials", 1 if rand is None else None), low=1, high=MAX_RUNS)
    sample_seed = _int("sample_seed", data.get("sample_seed", 0), low=0, high=2**31 - 1)
    seeds = _seeds(data.get("seeds", [base.seed]))
    executor = data.get("executor", "process")
    if executor not in EXECUTOR_NAMES:
        raise ConfigError("executor", executor, f"one of {', '.join(EXECUTOR_NAMES)}")
    max_concurrent = _int("max_concurrent", data.get("max_concurrent", 2), low=1, high=256)
    ray_address = data.get("ray_address")
    if ray_address is not None and (not isinstance(ray_address, str) or not ray_address.strip()):
        raise ConfigError("ray_address", ray_address, "a Ray address such as 'ray://head:10001' or 'auto', or null")

    if grid is not None:
        combos = [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())]
    elif rand is not None:
        rng = random.Random(sample_seed)
        combos = [{p.name: p.sample(rng) for p in rand.values()} for _ in range(trials_count)]
    else:
        combos = [{}]  # only seeds: one trial of the base config
    if len(combos) * len(seeds) > MAX_RUNS:
        raise ConfigError("grid" if grid is not None else "trials", len(combos),
                          f"at most {MAX_RUNS} runs per sweep (trials x seeds = {len(combos)} x {len(seeds)})")
    trials = tuple(Trial(i, combo) for i, combo in enumerate(combos))
    env_ids = {base.env_id}
    for trial in trials:  # every run's config, before anything is queued
        for seed in seeds:
            env_ids.add(base.replace(**trial.params, seed=seed).validate(check_env=False).env_id)
    for env_id in sorted(env_ids):  # making an env is slow: each distinct one once (env_id may be swept too)
        base.replace(env_id=env_id).validate(check_env=True)
    return SweepSpec(name=name, base=base, trials=trials, seeds=tuple(seeds), executor=executor,
                     max_concurrent=max_concurrent, ray_address=ray_address.strip() if ray_address else None,
                     grid=grid, random=rand, sample_seed=sample_seed, preset=preset, source=data)


def _name(value: Any, default: str) -> str:
    name = default if value is None else value
    try:
        # Run names are <sweep>-t<trial>-seed<seed>: leave room for the suffix within the 80 allowed characters.
        check_run_name(name)
        if len(name) > 60:
            raise ValueError
    except (ValueError, TypeError):
        raise ConfigError("name", name, "1-60 letters, digits, '.', '_' or '-', starting with a letter or digit "
                          "(it prefixes the run names)") from None
    return name


def _base_config(data: Mapping[str, Any]) -> tuple[PPOConfig, str | None]:
    from ppo_core.presets import get_preset

    preset = data.get("preset")
    base = get_preset(preset) if preset is not None else PPOConfig()
    overrides = data.get("config") or {}
    if not isinstance(overrides, Mapping):
        raise ConfigError("config", overrides, "a mapping of hyperparameter names to values, or a config file path")
    base = base.replace(**overrides)
    if data.get("budget") is not None:
        spec = field_spec("total_timesteps")
        try:
            base = base.replace(total_timesteps=data["budget"])
            base.validate(check_env=False)
        except ConfigError:
            raise ConfigError("budget", data["budget"], f"env steps per run: {spec.range_text()}") from None
    base.validate(check_env=False)
    return base, preset


def _check_param(name: Any, values: Any) -> None:
    try:
        field_spec(str(name))
    except ConfigError as exc:  # an unknown name: say so with the values given and the closest real names
        raise ConfigError(str(name), values, exc.allowed) from None
    if name == "seed":
        raise ConfigError("seed", None, "not a swept hyperparameter: list the seeds under seeds")


def _grid(grid: Any) -> dict[str, list[Any]]:
    if not isinstance(grid, Mapping) or not grid:
        raise ConfigError("grid", grid, "a mapping of hyperparameter names to lists of values")
    hints = get_type_hints(PPOConfig)
    out: dict[str, list[Any]] = {}
    for name, values in grid.items():
        _check_param(name, values)
        if not isinstance(values, list) or not values:
            raise ConfigError(f"grid.{name}", values, "a non-empty list of values")
        out[str(name)] = [coerce(str(name), hints[str(name)], v) for v in values]
    return out


def _random(space: Any) -> dict[str, RandomParam]:
    if not isinstance(space, Mapping) or not space:
        raise ConfigError("random", space, "a mapping of hyperparameter names to {low, high, log} or [choices]")
    hints = get_type_hints(PPOConfig)
    out: dict[str, RandomParam] = {}
    for name, dist in space.items():
        _check_param(name, dist)
        name = str(name)
        spec = field_spec(name)
        if isinstance(dist, list):
            if not dist:
                raise ConfigError(f"random.{name}", dist, "a non-empty list of choices")
            out[name] = RandomParam(name, choices=tuple(coerce(name, hints[name], v) for v in dist))
            continue
        if not isinstance(dist, Mapping) or set(dist) - {"low", "high", "log"} or not {"low", "high"} <= set(dist):
            raise ConfigError(f"random.{name}", dist,
                              "{low: number, high: number, log: true|false} or a list of choices")
        if spec.kind not in (int, float):
            raise ConfigError(f"random.{name}", dist, f"a list of choices ({name} is not a number)")
        low, high = (coerce(name, hints[name], dist[k]) for k in ("low", "high"))
        log = dist.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(f"random.{name}.log", log, "true or false")
        if low is None or high is None or not low < high:
            raise ConfigError(f"random.{name}", dist, "low < high")
        if log and low <= 0:
            raise ConfigError(f"random.{name}.low", low, "> 0 with log: true")
        for bound in (low, high):  # both ends inside the field's own range
            _check_in_range(name, bound)
        out[name] = RandomParam(name, low=float(low), high=float(high), log=log)
    return out


def _check_in_range(name: str, value: float) -> None:
    spec = field_spec(name)
    too_low = spec.low is not None and (value <= spec.low if spec.low_open else value < spec.low)
    too_high = spec.high is not None and (value >= spec.high if spec.high_open else value > spec.high)
    if too_low or too_high:
        raise ConfigError(f"random.{name}", value, spec.range_text())


def _int(name: str, value: Any, *, low: int, high: int) -> int:
    if value is None:
        raise ConfigError(name, value, f"an integer in [{low}, {high}] (required)")
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(name, value, f"an integer in [{low}, {high}]")
    return value


def _seeds(seeds: Any) -> list[int]:
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = [seeds]
    if not isinstance(seeds, list) or not seeds:
        raise ConfigError("seeds", seeds, "a non-empty list of integers in [0, 2147483647]")
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= 2**31 - 1:
            raise ConfigError("seeds", seeds, "a non-empty list of integers in [0, 2147483647]")
    if len(set(seeds)) != len(seeds):
        raise ConfigError("seeds", seeds, "distinct seeds")
    return list(seeds)


# ---------------------------------------------------------------------- where sweeps are recorded
_SCHEMA = """
CREATE TABLE IF NOT EXISTS sweeps (
    id INTEGER PRIMARY KEY AUTOINCREMENT, name TEXT NOT NULL UNIQUE, spec TEXT NOT NULL, params TEXT NOT NULL,
    executor TEXT NOT NULL, max_concurrent INTEGER NOT NULL, ray_address TEXT, created REAL NOT NULL,
    runner_pid INTEGER, runner_host TEXT
);
CREATE TABLE IF NOT EXISTS sweep_runs (
    sweep_id INTEGER NOT NULL, run_id INTEGER NOT NULL, trial INTEGER NOT NULL, seed INTEGER NOT NULL,
    params TEXT NOT NULL, PRIMARY KEY (sweep_id, run_id)
);
CREATE INDEX IF NOT EXISTS sweep_runs_run ON sweep_runs (run_id);
"""


class SweepStore:
    """The sweeps tables, in the lab's SQLite file next to the run store's tables (one connection per thread)."""

    def __init__(self, home: Path | str) -> None:
        from ppo_core.store import DB_FILENAME, RunStore

        self.home = Path(home).expanduser().resolve()
        # The run store's per-thread connections serve the sweep tables too; its tables (and WAL mode)
        # come first because sweep_runs refer to runs.
        self._runs = RunStore(self.home)
        self.path = self.home / DB_FILENAME
        self._conn().executescript(f"BEGIN IMMEDIATE; {_SCHEMA} COMMIT;")

    def _conn(self) -> sqlite3.Connection:
        return self._runs.connection()

    def close(self) -> None:
        self._runs.close()

    def create(self, spec: SweepSpec) -> int:
        """Record a sweep (its runs are added with add_runs); a taken name is a ConfigError naming ``name``."""
        conn = self._conn()
        try:
            cur = conn.execute(
                "INSERT INTO sweeps (name, spec, params, executor, max_concurrent, ray_address, created, runner_pid,"
                " runner_host) VALUES (?, ?, ?, ?, ?, ?, ?, ?, ?)",
                (spec.name, json.dumps(spec.source, default=str), json.dumps(spec.params), spec.executor,
                 spec.max_concurrent, spec.ray_address, time.time(), os.getpid(), socket.gethostname()))
        except sqlite3.IntegrityError:
            raise ConfigError("name", spec.name, "a sweep name not used before (choose another)") from None
        return int(cur.lastrowid)

    def add_runs(self, sweep_id: int, trial: Trial, run_ids: Sequence[int], seeds: Sequence[int]) -> None:
        conn = self._conn()
        conn.execute("BEGIN IMMEDIATE")
        try:
            conn.executemany("INSERT INTO sweep_runs (sweep_id, run_id, trial, seed, params) VALUES (?, ?, ?, ?, ?)",
                             [(sweep_id, run_id, trial.index, seed, json.dumps(trial.params))
                              for run_id, seed in zip(run_ids, seeds, strict=True)])
        except BaseException:
            conn.execute("ROLLBACK")
            raise
        conn.execute("COMMIT")

    def list(self) -> list[dict[str, Any]]:
        """Every sweep, newest first, with counts of its runs by status."""
        rows = self._conn().execute(
            "SELECT s.*, COUNT(r.id) AS runs, "
            "SUM(r.status IN ('queued', 'running')) AS active, SUM(r.status = 'completed') AS completed "
            "FROM sweeps s LEFT JOIN sweep_runs sr ON sr.sweep_id = s.id LEFT JOIN runs r ON r.id = sr.run_id "
            "GROUP BY s.id ORDER BY s.id DESC")
        return [_sweep_row(row) for row in rows]

    def get(self, sweep_id: int) -> dict[str, Any]:
        row = self._conn().execute("SELECT * FROM sweeps WHERE id = ?", (int(sweep_id),)).fetchone()
        if row is None:
            raise ConfigError("sweep_id", sweep_id, f"the id of a recorded sweep (none such in {self.path})")
        return _sweep_row(row)

    def find(self, name: str) -> dict[str, Any] | None:
        row = self._conn().execute("SELECT * FROM sweeps WHERE name = ?", (name,)).fetchone()
        return _sweep_row(row) if row else None

    def runs(self, sweep_id: int) -> list[dict[str, Any]]:
        """The sweep's runs that still exist: trial, seed, params (dict) + the run's summary columns."""
        rows = self._conn().execute(
            "SELECT sr.trial, sr.seed, sr.params, r.id, r.name, r.status, r.global_step, r.total_timesteps, "
            "r.best_mean_return, r.last_mean_return, r.message, r.executor, r.group_id, r.env_id "
            "FROM sweep_runs sr JOIN runs r ON r.id = sr.run_id WHERE sr.sweep_id = ? ORDER BY sr.trial, sr.seed",
            (int(sweep_id),))
        return [{**dict(row), "params": json.loads(row["params"])} for row in rows]


def _sweep_row(row: sqlite3.Row) -> dict[str, Any]:
    item = dict(row)
    item["spec"] = json.loads(item["spec"])
    item["params"] = json.loads(item["params"])
    return item


# ---------------------------------------------------------------------- launching and summarising
def launch_sweep(manager: Any, spec: SweepSpec) -> int:
    """Record ``spec`` and queue all its runs on ``manager`` (a RunManager, whose max_concurrent limits how many
    train at once); returns the sweep id. Each trial is one run group ``<sweep>-t<trial>[-seed<seed>]``."""
    sweeps = SweepStore(manager.home)
    try:
        for trial in spec.trials:  # names first: fail before anything is recorded
            for name in _run_names(spec, trial):
                if manager.store.find_run(name) is not None:
                    raise ConfigError("name", spec.name, f"a sweep name whose run names are free ({name!r} is taken)")
        sweep_id = sweeps.create(spec)
        for trial in spec.trials:
            config = spec.base.replace(**trial.params)
            ids = manager.launch(config, name=f"{spec.name}-t{trial.index:03d}", seeds=list(spec.seeds))
            sweeps.add_runs(sweep_id, trial, ids, spec.seeds)
        return sweep_id
    finally:
        sweeps.close()


def _run_names(spec: SweepSpec, trial: Trial) -> list[str]:
    base = f"{spec.name}-t{trial.index:03d}"
    return [base] if len(spec.seeds) == 1 else [f"{base}-seed{seed}" for seed in spec.seeds]


def time_to_solve(episodes: Sequence[Mapping[str, Any]], threshold: float | None,
                  window: int = SOLVED_WINDOW) -> float | None:
    """Training wall time (s) of the first episode at which the mean of the last ``window`` returns reaches
    ``threshold``; None if it never does or there is no threshold (ppo_core.solved). A mean over fewer
    than ``window`` episodes does not count."""
    if threshold is None:
        return None
    returns = [float("nan") if e["ret"] is None else float(e["ret"]) for e in episodes]
    total = 0.0
    for i, ret in enumerate(returns):
        total += ret
        if i >= window:
            total -= returns[i - window]
        if i + 1 >= window and total / window >= threshold:
            return float(episodes[i]["wall_time"])
    return None


def sweep_table(home: Path | str, sweep_id: int) -> list[dict[str, Any]]:
    """One row per run of the sweep: run id/name, trial, seed, each swept value, status, steps, best mean of
    100 episodes and time to solve (to the run's env's solved threshold). Best runs first (by best mean,
    unknown last)."""
    from ppo_core.store import RunStore

    store, sweeps = RunStore(home), SweepStore(home)
    try:
        params = sweeps.get(sweep_id)["params"]
        rows = []
        for run in sweeps.runs(sweep_id):
            row = {"run_id": run["id"], "name": run["name"], "trial": run["trial"], "seed": run["seed"]}
            row.update({p: run["params"].get(p) for p in params})
            row.update({"status": run["status"], "global_step": run["global_step"],
                        "best_mean_return": run["best_mean_return"],
                        "time_to_solve_s": time_to_solve(store.episodes(run["id"]),
                                                         solved_threshold(run["env_id"]))})
            rows.append(row)
    finally:
        store.close()
        sweeps.close()
    rows.sort(key=lambda r: (r["best_mean_return"] is None, -(r["best_mean_return"] or 0.0), r["run_id"]))
    return rows


def best_run(home: Path | str, sweep_id: int) -> dict[str, Any] | None:
    """The sweep's row with the highest best mean return (None if no run has finished an episode)."""
    rows = [r for r in sweep_table(home, sweep_id) if r["best_mean_return"] is not None]
    return rows[0] if rows else None


def stop_sweep(manager: Any, sweep_id: int) -> list[int]:
    """Stop every queued or running run of the sweep (the runner process exits once none is left)."""
    sweeps = SweepStore(manager.home)
    try:
        stopped = []
        for run in sweeps.runs(sweep_id):
            if run["status"] in ("queued", "running"):
                try:
                    manager.stop(run["id"])
                    stopped.append(run["id"])
                except ValueError:
                    continue  # it ended meanwhile
        return stopped
    finally:
        sweeps.close()


# ---------------------------------------------------------------------- the command line
def make_executor(name: str, ray_address: str | None = None) -> Any:
    """The executor object for ``name``; "ray" needs Ray installed (ConfigError with the install hint)."""
    if name == "ray":
        from ppo_core.runs.ray_executor import RayExecutor

        try:
            return RayExecutor(ray_address)
        except RuntimeError as exc:
            raise ConfigError("executor", name, str(exc)) from None
    if name not in EXECUTOR_NAMES:
        raise ConfigError("executor", name, f"one of {', '.join(EXECUTOR_NAMES)}")
    return name


class _OneLineParser(argparse.ArgumentParser):
    """Usage errors as one stderr line (exit 2), like the rest of the CLI, not the whole usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(prog="python -m ppo_core sweep",
                            description="Run a grid or random hyperparameter sweep (YAML or JSON file).")
    parser.add_argument("file", help="the sweep file (see ppo_core/sweep.py for its keys)")
    parser.add_argument("--executor", choices=EXECUTOR_NAMES, help="where the runs train (overrides the file)")
    parser.add_argument("--ray-address", help="with --executor ray: the cluster address (default: a local Ray)")
    parser.add_argument("--max-concurrent", type=int, help="runs training at once (overrides the file)")
    parser.add_argument("--name", help="the sweep's name (overrides the file; default: the file's stem)")
    parser.add_argument("--dry-run", action="store_true", help="validate and list the runs, queue nothing")
    return parser


def sweep_main(argv: Sequence[str] | None = None) -> int:
    """``sweep FILE``: validate, record, queue on the chosen executor, wait for every run; the exit code
    is 0 when all completed or were stopped, 1 if any failed / diverged / was interrupted, 2 for bad input
    (one stderr line naming the field), 130 after Ctrl-C (its runs end interrupted, resumable)."""
    args = build_parser().parse_args(argv)
    try:
        spec = load_sweep_file(args.file).with_options(name=args.name, executor=args.executor,
                                                        max_concurrent=args.max_concurrent,
                                                        ray_address=args.ray_address)
        if args.dry_run:
            for trial in spec.trials:
                print(f"trial {trial.index}: {_describe(trial.params) or '(base config)'} x seeds "
                      f"{', '.join(map(str, spec.seeds))}")
            print(f"{spec.num_runs} runs, {spec.max_concurrent} at a time on {spec.executor}")
            return EXIT_OK
        executor = make_executor(spec.executor, spec.ray_address)
        return _run(spec, executor)
    except ConfigError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT


def _run(spec: SweepSpec, executor: Any) -> int:
    from ppo_core.runs import RunManager

    manager = RunManager(lab_home(), max_concurrent=spec.max_concurrent, executor=executor)
    interrupted = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C, or the dashboard's "Stop sweep" terminating this runner: stop the runs cleanly (checkpointed).
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: interrupted.set())
    try:
        sweep_id = launch_sweep(manager, spec)
        print(f"sweep {spec.name} (id {sweep_id}): {spec.num_runs} runs, {spec.max_concurrent} at a time on "
              f"{spec.executor}", flush=True)
        reported: set[int] = set()
        sweeps = SweepStore(manager.home)
        while not interrupted.is_set():
            runs = sweeps.runs(sweep_id)
            for run in runs:
                if run["status"] not in ("queued", "running") and run["id"] not in reported:
                    reported.add(run["id"])
                    best = run["best_mean_return"]
                    print(f"  {run['name']}: {run['status']}" + (f", best mean {best:.1f}" if best is not None else "")
                          + (f" ({run['message']})" if run["status"] != "completed" and run["message"] else ""),
                          flush=True)
            if all(run["status"] not in ("queued", "running") for run in runs):
                break
            interrupted.wait(1.0)
        if interrupted.is_set():
            print("interrupted: stopping the sweep's runs (resumable)", file=sys.stderr)
            for run in sweeps.runs(sweep_id):  # else another manager would adopt and train them after we exit
                if run["status"] == "queued":
                    manager.store.set_status(run["id"], "stopped", "the sweep was interrupted before it started",
                                             expect=("queued",))
            return EXIT_ABORTED
        bad = [r for r in sweeps.runs(sweep_id) if r["status"] in ("failed", "diverged", "interrupted")]
        best = best_run(manager.home, sweep_id)
        if best is not None:
            print(f"best: {best['name']} (run {best['run_id']}), best mean {best['best_mean_return']:.1f}")
        return EXIT_RUNS_FAILED if bad else EXIT_OK
    finally:
        manager.shutdown()
        if spec.executor == "ray":
            from ppo_core.runs.ray_executor import shutdown_ray

            shutdown_ray()  # this process owns its Ray session: end it (and a local instance) cleanly now
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def _describe(params: Mapping[str, Any]) -> str:
    return ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())


if __name__ == "__main__":  # the guard the process executor's spawn needs
    raise SystemExit(sweep_main())

"""``python -m ppo_core sweep FILE``: validate, run, exit with a code.

Exit codes: 0 every run completed (or was stopped / pruned), 1 some failed / diverged / were interrupted,
2 bad input (one stderr line naming the key and what is allowed, nothing started), 130 Ctrl-C / SIGTERM
(the runs end interrupted, checkpointed; ``--resume`` continues the sweep).
"""

from __future__ import annotations

import argparse
import os
import signal
import sys
import threading
from collections.abc import Sequence
from typing import Any, NoReturn

from ppo_core.common.paths import lab_home
from ppo_core.config.values import ConfigError
from ppo_core.runs.manager import RunManager
from ppo_core.runs.ray_cluster import shutdown_ray, unreachable
from ppo_core.runs.ray_executor import RayExecutor
from ppo_core.search.runner import OUTCOME_EXIT, run_search
from ppo_core.search.spec import EXECUTOR_NAMES, SweepSpec, describe_params, load_sweep_file

EXIT_OK, EXIT_RUNS_FAILED, EXIT_BAD_INPUT, EXIT_ABORTED = 0, 1, 2, 130


def make_executor(name: str, ray_address: str | None = None, retries: int = 0) -> Any:
    """The executor object for ``name``; "ray" needs Ray installed (ConfigError with the install hint) and a
    given address where a cluster answers. ``retries``: the sweep's, for runs lost with their Ray worker or node."""
    if name == "ray":
        try:
            executor = RayExecutor(ray_address, retries=retries)
        except RuntimeError as exc:
            raise ConfigError("executor", name, str(exc)) from None
        given = ray_address or os.environ.get("RAY_ADDRESS")
        problem = unreachable(given)
        if problem is not None:  # before anything is recorded or started
            raise ConfigError("ray_address" if ray_address else "RAY_ADDRESS", given, problem)
        return executor
    if name not in EXECUTOR_NAMES:
        raise ConfigError("executor", name, f"one of {', '.join(EXECUTOR_NAMES)}")
    return name


class _OneLineParser(argparse.ArgumentParser):
    """Usage errors as one stderr line (exit 2), like the rest of the CLI, not the whole usage block."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _OneLineParser(prog="python -m ppo_core sweep",
                            description="Run a hyperparameter search (grid, random, Optuna or PBT; YAML or JSON).")
    parser.add_argument("file", help="the sweep file (see ppo_core/search/spec.py for its keys)")
    parser.add_argument("--executor", choices=EXECUTOR_NAMES, help="where the runs train (overrides the file)")
    parser.add_argument("--ray-address", help="with --executor ray: the cluster address (default: a local Ray)")
    parser.add_argument("--max-concurrent", type=int, help="runs training at once (overrides the file)")
    parser.add_argument("--name", help="the sweep's name (overrides the file; default: the file's stem)")
    parser.add_argument("--dry-run", action="store_true", help="validate and list the runs, queue nothing")
    parser.add_argument("--resume", action="store_true",
                        help="continue the recorded sweep of this name after its runner died or was interrupted")
    return parser


def sweep_main(argv: Sequence[str] | None = None) -> int:
    """``sweep FILE``: validate, record, run on the chosen executor, wait for the end; the exit code says how
    it went (module docstring)."""
    args = build_parser().parse_args(argv)
    try:
        spec = load_sweep_file(args.file).with_options(name=args.name, executor=args.executor,
                                                        max_concurrent=args.max_concurrent,
                                                        ray_address=args.ray_address)
        if args.dry_run:
            for line in dry_run_lines(spec):
                print(line)
            return EXIT_OK
        executor = make_executor(spec.executor, spec.ray_address, spec.retries)
        return _run(spec, executor, resume=args.resume)
    except ConfigError as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return EXIT_BAD_INPUT


def dry_run_lines(spec: SweepSpec) -> list[str]:
    """What the sweep would start, one line each (``--dry-run``)."""
    if spec.optuna is not None:
        o = spec.optuna
        space = "; ".join(p.describe() for p in o.space.values())
        seeds = (f"seed {spec.seeds[0]}" if len(spec.seeds) == 1 else
                 f"each trial a group of seeds {', '.join(map(str, spec.seeds))}, scored by their {o.aggregate}")
        return [f"optuna: {o.trials} trials of {space}",
                f"sampler {o.sampler}, pruner {o.pruner}, objective {o.objective} ({o.direction}), intermediate "
                f"values every {o.report_every:,} steps, {seeds}",
                f"{o.trials * len(spec.seeds)} runs of {spec.base.total_timesteps:,} steps, {spec.max_concurrent} at "
                f"a time on {spec.executor}"]
    if spec.pbt is not None:
        p = spec.pbt
        return [f"pbt: population {p.population}, ranked every {p.interval:,} steps, bottom/top {p.fraction:.0%}, "
                f"factors {list(p.factors)}, resample probability {p.resample_probability:g}",
                "perturbed: " + "; ".join(param.describe() for param in p.space.values()),
                f"{p.population} members of {spec.base.total_timesteps:,} steps (seeds "
                f"{', '.join(map(str, spec.seeds))}), {spec.max_concurrent} at a time on {spec.executor}"]
    lines = [f"trial {t.index}: {describe_params(t.params) or '(base config)'} x seeds "
             f"{', '.join(map(str, spec.seeds))}" for t in spec.trials]
    return [*lines, f"{spec.num_runs} runs, {spec.max_concurrent} at a time on {spec.executor}"]


def _run(spec: SweepSpec, executor: Any, *, resume: bool = False) -> int:
    manager = RunManager(lab_home(), max_concurrent=spec.max_concurrent, executor=executor)
    interrupted = threading.Event()
    previous: dict[int, Any] = {}
    if threading.current_thread() is threading.main_thread():
        # Ctrl-C, or the dashboard's runner being terminated: stop the runs cleanly (checkpointed, resumable).
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: interrupted.set())

    try:
        _, outcome = run_search(manager, spec, resume=resume, interrupted=interrupted,
                                log=lambda line: print(line, flush=True))
        if outcome == "interrupted":
            if getattr(executor, "detached", False):
                print("interrupted: the sweep's runs keep training on the Ray cluster (sweep FILE --resume reattaches "
                      "them and goes on)", file=sys.stderr)
            else:
                print("interrupted: stopped the sweep's runs (resumable: sweep FILE --resume)", file=sys.stderr)
        return OUTCOME_EXIT[outcome]
    finally:
        manager.shutdown()
        if spec.executor == "ray":
            shutdown_ray()  # this process owns its Ray session: end it (and a local instance) cleanly now
        for sig, handler in previous.items():
            signal.signal(sig, handler)

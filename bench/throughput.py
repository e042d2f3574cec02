"""Env steps per second of our `seed` preset against the notebook's own code, same hyperparameters.

    python -m bench.throughput --updates 30 --repeats 3
    python -m bench.throughput --updates 30 --repeats 3 --engines fused,autograd --baseline /tmp/old-checkout
    python -m bench.throughput --profile --updates 5      # where the time of a rollout / an update goes

Both sides train LunarLanderContinuous-v3 with the notebook's settings (16 envs x 256 steps, 10 epochs of
32 minibatches) for the same number of updates, each run in a fresh single-thread process, alternating
notebook / ours with workers=1 / ours with workers=2 / notebook / ..., and the medians are compared.

Two rates per run: steady-state (updates 2..n: the wall time between the first and the last update's end,
over their steps; what a long run trains at) and whole-run (all steps over the whole call, start-up
included: env creation, and with workers=2 starting the second process, ~1-2 s). The verdict uses the
steady-state rate; the whole-run one is printed next to it. CPU seconds include the second process's.

``--engines fused,autograd`` adds ours with ``engine=autograd`` (workers=1: workers=2 needs fused); ``--baseline
DIR`` adds the same runs of another checkout's ppo_core (e.g. ``git worktree add /tmp/old <commit>``), so a
change is measured against the code before it in the same rounds.

The notebook runs unchanged: seed_ppo.py (``bench.common.SEED_SCRIPT``, ../shared/seed/ beside the
repository) is imported from its path and its run_ppo() called as is. The only intervention is a wrapper
around ``PPOAgent.update`` that times each update and ends the run (by raising) once the step budget is
spent, so its 10M-step loop never needs editing.
"""

from __future__ import annotations

import argparse
import contextlib
import cProfile
import io
import os
import pstats
import sys
import tempfile
import time
from typing import Any

from bench import common
from bench.common import (
    STEPS_PER_UPDATE,
    dispatch,
    emit_result,
    finish_worker,
    load_seed_notebook,
    log,
    machine_info,
    median,
    quiet_single_thread,
    save_results,
    start_worker,
)


def warm_up_imports() -> None:
    """Pay one-off lazy imports before the clock starts, identically for both sides.

    The first torch.optim.Adam imports torch._dynamo (~1-4 s here) and the first LunarLander imports Box2D;
    that is start-up cost, not training speed, and it would otherwise land on whichever side hits it first.
    """
    import gymnasium as gym
    import torch

    torch.optim.Adam([torch.zeros(1, requires_grad=True)])
    gym.make("LunarLanderContinuous-v3").close()


class _BudgetSpent(Exception):
    """Raised from inside the notebook's loop to end it after the requested number of updates."""


def run_notebook(updates: int, seed: int) -> dict[str, Any]:
    """Run the notebook's run_ppo() unchanged for ``updates`` updates; time each rollout and update."""
    notebook = load_seed_notebook(seed)

    original_update = notebook.PPOAgent.update
    marks: dict[str, Any] = {"rollout_s": [], "update_s": [], "last": None}

    def timed_update(self: Any, *args: Any, **kwargs: Any) -> Any:
        # Time since the previous update ended = rollout + reward standardisation + GAE.
        t0 = time.perf_counter()
        marks["rollout_s"].append(t0 - marks["last"])
        out = original_update(self, *args, **kwargs)
        marks["last"] = time.perf_counter()
        marks["update_s"].append(marks["last"] - t0)
        if len(marks["update_s"]) >= updates:
            raise _BudgetSpent
        return out

    notebook.PPOAgent.update = timed_update
    with tempfile.TemporaryDirectory(prefix="nb-") as cwd, contextlib.redirect_stdout(sys.stderr):
        os.chdir(cwd)  # it saves .pth files into the working directory
        started, started_cpu = time.perf_counter(), time.process_time()
        marks["last"] = started
        with contextlib.suppress(_BudgetSpent):
            notebook.run_ppo()
        seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - started_cpu
    steady = sum(marks["rollout_s"][1:]) + sum(marks["update_s"][1:])
    return {"seconds": seconds, "cpu_seconds": cpu_seconds, "steps": updates * STEPS_PER_UPDATE,
            "steady_sps": STEPS_PER_UPDATE * (updates - 1) / steady, "rollout_s": marks["rollout_s"],
            "update_s": marks["update_s"]}


def run_ours(updates: int, seed: int, workers: int, engine: str | None = None) -> dict[str, Any]:
    """Train the `seed` preset through the public API (ppo_core.train) for the same step budget."""
    import resource

    from ppo_core import train
    from ppo_core.common.records import BaseSink, UpdateRecord
    from ppo_core.config.presets import get_preset

    cfg = get_preset("seed").replace(total_timesteps=updates * STEPS_PER_UPDATE, seed=seed, workers=workers,
                                     **({"engine": engine} if engine else {}))
    records: list[UpdateRecord] = []

    class Collect(BaseSink):
        def on_update(self, record: UpdateRecord) -> None:
            records.append(record)

    with tempfile.TemporaryDirectory(prefix="tp-") as run_dir:
        children = resource.getrusage(resource.RUSAGE_CHILDREN)  # the second process, once joined
        started, started_cpu = time.perf_counter(), time.process_time() + children.ru_utime + children.ru_stime
        result = train(cfg, run_dir, sinks=[Collect()])
        children = resource.getrusage(resource.RUSAGE_CHILDREN)
        seconds = time.perf_counter() - started
        cpu_seconds = time.process_time() + children.ru_utime + children.ru_stime - started_cpu
    walls = [r.wall_time for r in records]
    return {"seconds": seconds, "cpu_seconds": cpu_seconds, "steps": result.global_step, "status": result.status,
            "steady_sps": STEPS_PER_UPDATE * (len(walls) - 1) / (walls[-1] - walls[0]),
            "update_wall": walls, "extra": [r.extra for r in records]}


def profile(kind: str, updates: int, seed: int) -> dict[str, Any]:
    """Run one side under cProfile and keep the functions that account for most of the time."""
    profiler = cProfile.Profile()
    profiler.enable()
    result = run_notebook(updates, seed) if kind == "notebook" else run_ours(updates, seed, *_ours_of(kind))
    profiler.disable()
    text = io.StringIO()
    stats = pstats.Stats(profiler, stream=text)
    stats.sort_stats("tottime").print_stats(25)
    stats.sort_stats("cumulative").print_stats(45)
    result["profile"] = text.getvalue()
    return result


# ---------------------------------------------------------------------- orchestration
def worker_main(args: argparse.Namespace) -> None:
    if args.kind.startswith("base-"):
        sys.path.insert(0, args.baseline)  # the baseline checkout's ppo_core, ahead of this one's
    quiet_single_thread()
    common.LOG_TAG = f" [{args.kind}]"
    warm_up_imports()
    if args.profile:
        emit_result(profile(args.kind, args.updates, args.seed))
    elif args.kind == "notebook":
        emit_result(run_notebook(args.updates, args.seed))
    else:
        emit_result(run_ours(args.updates, args.seed, *_ours_of(args.kind)))


def _workers_of(kind: str) -> int:
    return _ours_of(kind)[0]


def _ours_of(kind: str) -> tuple[int, str | None]:
    """``ours-w2`` -> (2, None); ``ours-w1-autograd`` -> (1, "autograd"); ``base-w1`` -> (1, None)."""
    workers, _, engine = kind.split("-w", 1)[1].partition("-")
    return int(workers), engine or None


def _label(kind: str, baseline: str | None) -> str:
    if kind == "notebook":
        return "notebook (seed_ppo.py, unchanged)"
    workers, engine = _ours_of(kind)
    who = f"baseline checkout ({baseline})" if kind.startswith("base-") else "ppo_core"
    return f"{who}, `seed` preset, workers={workers}" + (f", engine={engine}" if engine else "")


def orchestrate(args: argparse.Namespace) -> None:
    info = machine_info()
    kinds = ["notebook"]
    for w in args.workers:  # each baseline run right after the same run of this checkout
        kinds += [f"ours-w{w}"] + ([f"base-w{w}"] if args.baseline else [])
        if w == 1 and "autograd" in args.engines:
            kinds.append("ours-w1-autograd")
    runs: dict[str, list[dict[str, Any]]] = {kind: [] for kind in kinds}
    worker_args = ["--updates", str(args.updates), "--seed", str(args.seed)]
    if args.baseline:
        worker_args += ["--baseline", args.baseline]
    if args.profile:
        for kind in runs:
            result = finish_worker(start_worker("bench.throughput", ["--kind", kind, "--profile", *worker_args]),
                                   kind)
            print(f"\n===== {kind}: {result['steps']:,} steps in {result['seconds']:.2f}s =====")
            print(result["profile"])
            runs[kind].append(result)
        save_results("profile", {"machine": info, "runs": runs})
        return
    # A B A B, one process at a time: both sides see the same (shared) machine over the same minutes.
    for repeat in range(args.repeats):
        for kind in runs:
            result = finish_worker(start_worker("bench.throughput", ["--kind", kind, *worker_args]), kind)
            result["sps"] = result["steps"] / result["seconds"]
            result["load_avg_1min"] = os.getloadavg()[0]
            result["cpu_sps"] = result["steps"] / result["cpu_seconds"]
            runs[kind].append(result)
            log(f"repeat {repeat + 1}/{args.repeats} {kind}: {result['steps']:,} steps in "
                f"{result['seconds']:.2f}s = {result['sps']:,.0f} steps/s whole run, {result['steady_sps']:,.0f} "
                f"steady ({result['cpu_sps']:,.0f} per CPU second)")
    payload = {"command": args.command_line, "machine": info, "updates": args.updates,
               "repeats": args.repeats, "baseline": args.baseline, "runs": runs}
    path = save_results("throughput", payload)
    print(markdown(payload))
    log(f"results: {path}")


def markdown(payload: dict[str, Any]) -> str:
    runs = payload["runs"]
    rows = ["| implementation | steps per run | median steady steps/s | steady steps/s of each run | "
            "median whole-run steps/s | median steps per CPU s |", "|---|---|---|---|---|---|"]
    steady, whole, cpu = {}, {}, {}
    for kind, group in runs.items():
        label = _label(kind, payload.get("baseline"))
        steady[kind] = median([r["steady_sps"] for r in group])
        whole[kind] = median([r["sps"] for r in group])
        cpu[kind] = median([r["cpu_sps"] for r in group])
        each = ", ".join(f"{r['steady_sps']:,.0f}" for r in group)
        rows.append(f"| {label} | {group[0]['steps']:,} | {steady[kind]:,.0f} | {each} | {whole[kind]:,.0f} | "
                    f"{cpu[kind]:,.0f} |")
    rows.append("")
    for kind in runs:
        if kind == "notebook":
            continue
        rows.append(f"Speed-up, {kind} / notebook: **{steady[kind] / steady['notebook']:.2f}x** steady-state, "
                    f"{whole[kind] / whole['notebook']:.2f}x whole run, {cpu[kind] / cpu['notebook']:.2f}x per CPU "
                    "second.")
    nb_roll = median([x for r in runs["notebook"] for x in r["rollout_s"][1:]])
    nb_upd = median([x for r in runs["notebook"] for x in r["update_s"]])
    parts = [f"notebook rollout {nb_roll * 1000:.0f} ms + update {nb_upd * 1000:.0f} ms"]
    for kind in runs:
        if kind != "notebook":
            roll = median([e["rollout_seconds"] for r in runs[kind] for e in r["extra"][1:]])
            upd = median([e["update_seconds"] for r in runs[kind] for e in r["extra"]])
            parts.append(f"{kind} rollout {roll * 1000:.0f} ms + update {upd * 1000:.0f} ms")
    rows.append("Per update of 4096 steps (medians, first rollout excluded): " + "; ".join(parts) + ".")
    for kind in runs:
        twin = "ours-" + kind.removeprefix("base-")
        if kind.startswith("base-") and twin in runs:  # this checkout against the baseline, round by round
            each = ", ".join(f"{a['steady_sps'] / b['steady_sps']:.2f}" for a, b in zip(runs[twin], runs[kind],
                                                                                       strict=False))
            rows.append(f"{twin} / {kind} (this checkout / baseline): **{steady[twin] / steady[kind]:.2f}x** steady "
                        f"(medians; per round {each}), {cpu[twin] / cpu[kind]:.2f}x per CPU second.")
    loads = [r.get("load_avg_1min") for group in runs.values() for r in group if r.get("load_avg_1min") is not None]
    if loads:
        rows.append(f"1-minute load average during the runs: {min(loads):.1f}-{max(loads):.1f} (2 cores).")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=30, help="updates of 4096 steps per run")
    parser.add_argument("--repeats", type=int, default=3, help="A B pairs (each in a fresh process)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--profile", action="store_true", help="cProfile one run of each instead")
    parser.add_argument("--workers", default="1,2", help="ppo_core workers settings to compare (default 1,2)")
    parser.add_argument("--engines", default="fused", help="comma list: fused and/or autograd (autograd: workers=1)")
    parser.add_argument("--baseline", help="a checkout of older code: its ppo_core runs beside (workers as above)")
    parser.add_argument("--kind", help=argparse.SUPPRESS)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.updates < 2 or args.repeats < 1:
        parser.error("--updates must be an integer >= 2 (the first is excluded) and --repeats >= 1")
    try:
        workers = sorted({int(w) for w in args.workers.split(",")})
    except ValueError:
        workers = []
    if not workers or not set(workers) <= {1, 2}:
        parser.error(f"--workers must be a comma-separated list of 1 and/or 2, got {args.workers!r}")
    args.workers = workers
    args.engines = {e.strip() for e in args.engines.split(",") if e.strip()}
    if not args.engines or not args.engines <= {"fused", "autograd"}:
        parser.error(f"--engines must be a comma list of fused and/or autograd, got {args.engines!r}")
    if args.baseline and not os.path.isdir(os.path.join(args.baseline, "ppo_core")):
        parser.error(f"--baseline {args.baseline!r} has no ppo_core folder")
    dispatch(args, argv, "bench.throughput", worker_main, orchestrate)


if __name__ == "__main__":
    main()

"""Learning curve of our `seed` preset against the notebook's own code: same seeds, same step budget.

    python -m bench.learning_curve --seeds 0,1,2 --updates 100
    python -m bench.learning_curve --seeds 0 --updates 20          # a quick end-to-end check

It measures whether ``ppo_core`` with the `seed` preset still learns as the notebook does: the 100-episode
mean training return (the mean of the last min(100, n) finished episodes, the notebook's own "Average
Reward") after every 10th update of 4096 steps, for each seed, on both sides.

- Notebook: ../shared/seed/seed_ppo.py (beside the repository; ``bench.common.SEED_SCRIPT``) imported from
  its path and its run_ppo() called as is, after
  ``torch.manual_seed(s)`` and ``np.random.seed(s)`` (as bench.throughput does). Its stdout is captured: the
  "Update N/..., Average Reward: X, Episodes: E, ..." line it prints every 10 updates is parsed (X has two
  decimals), and the run is ended by raising from that print once update N = --updates has been reported,
  so its 10M-step loop is never edited. A wrapper around ``PPOAgent.update`` only guards against a run
  that overshoots the budget because no line was recognised.
- Ours: ``ppo_core.train(get_preset("seed").replace(total_timesteps=updates * 4096, seed=s, workers=2))``
  with a sink keeping ``UpdateRecord.mean_return_100`` (and the episode count) at every 10th update.

Each (side, seed) trains in a fresh single-thread process, one at a time, interleaved notebook s0 / ours s0
/ notebook s1 / ... The output is a markdown table (seed mean and min-max per checkpoint for both sides,
then each seed's final value) and a verdict line computed from those numbers; raw curves go to
bench/results/learning_curve-*.json.

Note: the notebook calls ``envs.reset()`` without a seed, so its environments start from OS entropy: its
seed s fixes the network initialisation and minibatch order only, and two runs of the same seed differ.
Ours seeds its envs from ``seed``; the seeds therefore pair runs by label, not by trajectory.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import re
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a file (python bench/learning_curve.py): make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench import common
from bench.common import (
    STEPS_PER_UPDATE,
    dispatch,
    emit_result,
    finish_worker,
    load_seed_notebook,
    log,
    machine_info,
    parse_int_list,
    quiet_single_thread,
    save_results,
    start_worker,
)

EVERY = 10  # the notebook prints its average every 10 updates
UPDATE_LINE = re.compile(r"Update (\d+)/\d+, Average Reward: (\S+), Episodes: (\d+)")


class _BudgetSpent(Exception):
    """Raised from inside the notebook's loop to end it after the requested number of updates."""


class _UpdateLines(io.TextIOBase):
    """A stdout stand-in: forwards the notebook's prints to stderr and parses its "Update N/..." lines.

    Once the line of update ``budget`` is complete it raises _BudgetSpent (from inside the notebook's
    print call, after the update and its line are done).
    """

    def __init__(self, budget: int) -> None:
        super().__init__()
        self.budget = budget
        self.pending = ""
        self.points: list[dict[str, Any]] = []

    def writable(self) -> bool:
        return True

    def write(self, text: str) -> int:
        sys.stderr.write(text)
        self.pending += text
        *lines, self.pending = self.pending.split("\n")
        done = False
        for line in lines:
            match = UPDATE_LINE.search(line)
            if match:
                update = int(match.group(1))
                self.points.append({"update": update, "global_step": update * STEPS_PER_UPDATE,
                                    "mean_return_100": float(match.group(2)), "episodes": int(match.group(3)),
                                    "wall_s": time.perf_counter()})
                done = done or update >= self.budget
        if done:
            raise _BudgetSpent
        return len(text)


def run_notebook(updates: int, seed: int) -> dict[str, Any]:
    """Run the notebook's run_ppo() unchanged for ``updates`` updates; return its printed curve."""
    notebook = load_seed_notebook(seed)

    original_update = notebook.PPOAgent.update
    calls = {"n": 0}

    def guarded_update(self: Any, *args: Any, **kwargs: Any) -> Any:
        calls["n"] += 1
        if calls["n"] > updates:  # the budget's line was never recognised: stop rather than run 10M steps
            raise RuntimeError(f"no 'Update {updates}/...' line parsed by update {calls['n']}")
        return original_update(self, *args, **kwargs)

    notebook.PPOAgent.update = guarded_update
    lines = _UpdateLines(updates)
    ended = "budget"
    with tempfile.TemporaryDirectory(prefix="nb-") as cwd, contextlib.redirect_stdout(lines):
        os.chdir(cwd)  # it saves .pth files into the working directory
        started, started_cpu = time.perf_counter(), time.process_time()
        try:
            notebook.run_ppo()
            ended = "returned"  # its own "Solved" break (average >= 275) came first
        except _BudgetSpent:
            pass
        seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - started_cpu
        os.chdir(common.REPO_ROOT)
    for point in lines.points:
        point["wall_s"] -= started
    return {"side": "notebook", "seed": seed, "seconds": seconds, "cpu_seconds": cpu_seconds,
            "updates_done": calls["n"], "ended": ended, "curve": lines.points}


def run_ours(updates: int, seed: int) -> dict[str, Any]:
    """Train the `seed` preset through ppo_core.train for the same budget; keep every 10th update's mean."""
    from ppo_core import train
    from ppo_core.common.records import BaseSink, EpisodeRecord, UpdateRecord
    from ppo_core.config.presets import get_preset

    cfg = get_preset("seed").replace(total_timesteps=updates * STEPS_PER_UPDATE, seed=seed, workers=2)
    points: list[dict[str, Any]] = []
    episodes = {"n": 0}

    class Curve(BaseSink):
        def on_episodes(self, records: list[EpisodeRecord]) -> None:
            episodes["n"] += len(records)

        def on_update(self, record: UpdateRecord) -> None:
            if record.update % EVERY == 0:
                points.append({"update": record.update, "global_step": record.global_step,
                               "mean_return_100": record.mean_return_100, "episodes": episodes["n"],
                               "wall_s": record.wall_time})

    with tempfile.TemporaryDirectory(prefix="lc-") as run_dir:
        started, started_cpu = time.perf_counter(), time.process_time()
        result = train(cfg, run_dir, sinks=[Curve()])
        seconds, cpu_seconds = time.perf_counter() - started, time.process_time() - started_cpu
    return {"side": "ours", "seed": seed, "seconds": seconds, "cpu_seconds_main_process": cpu_seconds,
            "updates_done": result.global_step // STEPS_PER_UPDATE, "ended": result.status,
            "message": result.message, "curve": points}


# ---------------------------------------------------------------------- orchestration
def worker_main(args: argparse.Namespace) -> None:
    quiet_single_thread()
    common.LOG_TAG = f" [{args.kind} s{args.seed}]"
    if args.kind == "notebook":
        emit_result(run_notebook(args.updates, args.seed))
    else:
        emit_result(run_ours(args.updates, args.seed))


def orchestrate(args: argparse.Namespace) -> None:
    info = machine_info()
    runs: dict[str, list[dict[str, Any]]] = {"notebook": [], "ours": []}
    for seed in args.seeds:
        for kind in runs:
            worker_args = ["--kind", kind, "--seed", str(seed), "--updates", str(args.updates)]
            result = finish_worker(start_worker("bench.learning_curve", worker_args), f"{kind} s{seed}")
            runs[kind].append(result)
            last = result["curve"][-1] if result["curve"] else None
            log(f"{kind} s{seed}: {result['updates_done']} updates in {result['seconds']:.1f}s, ended "
                f"{result['ended']}; final mean_return_100 "
                f"{last['mean_return_100'] if last else float('nan'):.2f} at update {last['update'] if last else '-'}")
    payload = {"command": args.command_line, "machine": info, "updates": args.updates, "seeds": args.seeds,
               "runs": runs}
    path = save_results("learning_curve", payload)
    print(markdown(payload))
    log(f"results: {path}")


def _by_update(group: list[dict[str, Any]]) -> dict[int, dict[int, float]]:
    """{update: {seed: mean_return_100}} over the runs of one side."""
    table: dict[int, dict[int, float]] = {}
    for run in group:
        for point in run["curve"]:
            if point["mean_return_100"] is not None:
                table.setdefault(point["update"], {})[run["seed"]] = point["mean_return_100"]
    return table


def _cell(values: list[float]) -> str:
    if not values:
        return "-"
    mean = statistics.fmean(values)
    return f"{mean:.1f}" if len(values) == 1 else f"{mean:.1f} ({min(values):.1f} to {max(values):.1f})"


def markdown(payload: dict[str, Any]) -> str:
    runs, seeds = payload["runs"], payload["seeds"]
    nb, ours = _by_update(runs["notebook"]), _by_update(runs["ours"])
    checkpoints = sorted(set(nb) | set(ours))
    rows = [f"Mean of the last 100 training episodes (seed mean, min to max over seeds {seeds}):", "",
            "| update | env steps | notebook | ours (`seed` preset) | ours - notebook |", "|---|---|---|---|---|"]
    gaps: list[tuple[int, float, float]] = []  # (update, gap of the means, larger of the two seed ranges)
    inside = above = 0
    for update in checkpoints:
        a, b = list(nb.get(update, {}).values()), list(ours.get(update, {}).values())
        gap = statistics.fmean(b) - statistics.fmean(a) if a and b else None
        rows.append(f"| {update} | {update * STEPS_PER_UPDATE:,} | {_cell(a)} | {_cell(b)} | "
                    f"{'-' if gap is None else f'{gap:+.1f}'} |")
        if gap is not None:
            gaps.append((update, gap, max(max(a) - min(a), max(b) - min(b))))
            inside += min(a) <= statistics.fmean(b) <= max(a)
            above += gap > 0
    rows += ["", "Each seed at its last checkpoint (update, mean of the last 100 episodes, episodes so far, "
             "training wall s):", "", "| seed | notebook | ours |", "|---|---|---|"]
    for seed in seeds:
        cells = []
        for kind in ("notebook", "ours"):
            run = next((r for r in runs[kind] if r["seed"] == seed), None)
            point = run["curve"][-1] if run and run["curve"] else None
            cells.append("-" if point is None or point["mean_return_100"] is None else
                         f"{point['mean_return_100']:.1f} (update {point['update']}, {point['episodes']:,} "
                         f"episodes, {run['seconds']:.0f} s)")
        rows.append(f"| {seed} | {cells[0]} | {cells[1]} |")
    rows += ["", verdict(nb, ours, gaps, inside, above)]
    return "\n".join(rows)


def verdict(nb: dict[int, dict[int, float]], ours: dict[int, dict[int, float]],
            gaps: list[tuple[int, float, float]], inside: int, above: int) -> str:
    """One line of facts computed from the table; no judgement the numbers do not carry."""
    if not gaps:
        return "Verdict: no checkpoint has values on both sides."
    update, gap, seed_range = max(gaps, key=lambda g: abs(g[1]))
    relative = f"{abs(gap) / seed_range:.2f}x the larger seed range there ({seed_range:.1f})" if seed_range > 0 \
        else "no seed range (one seed)"
    last = max(u for u, _, _ in gaps)
    a, b = list(nb[last].values()), list(ours[last].values())
    b_mean = statistics.fmean(b)
    within = "within" if min(a) <= b_mean <= max(a) else "outside"
    seeds_within = sum(min(a) <= v <= max(a) for v in b)
    text = (f"Verdict: largest gap between the seed means {gap:+.1f} at update {update}, {relative}; ours' "
            f"seed mean lies inside the notebook's seed range at {inside}/{len(gaps)} checkpoints and above the "
            f"notebook's mean at {above}/{len(gaps)}; at update {last} ours ends at {b_mean:.1f}, {within} the "
            f"notebook's range {min(a):.1f} to {max(a):.1f} ({seeds_within}/{len(b)} of our seeds inside it).")
    if len(a) < 3:
        text += f" Only {len(a)} seed(s): a range this narrow says little."
    return text


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--updates", type=int, default=100, help="updates of 4096 steps per run (multiple of 10)")
    parser.add_argument("--seeds", default="0,1,2", help="seeds, e.g. 0,1,2 or 0-4")
    parser.add_argument("--kind", choices=["notebook", "ours"], help=argparse.SUPPRESS)
    parser.add_argument("--seed", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.updates < EVERY or args.updates % EVERY:
        parser.error(f"--updates must be a positive multiple of {EVERY} (the notebook reports every {EVERY})")
    try:
        args.seeds = parse_int_list(args.seeds)
    except ValueError:
        parser.error(f"--seeds must look like 0,1,2 or 0-4, got {args.seeds!r}")
    if not args.seeds:
        parser.error("--seeds is empty")
    dispatch(args, argv, "bench.learning_curve", worker_main, orchestrate)


if __name__ == "__main__":
    main()

"""Searches that learn, measured: (a) Optuna TPE + median pruning vs random search on one env-step budget,
(b) PBT from a poor learning rate vs the same runs without PBT, on LunarLanderContinuous-v3 (``fast`` preset).

Both arms of a comparison run at the same time, each on its own RunManager (process executor, one worker
process per run), so the shared machine's load falls on both alike; wall times are therefore those of
twice the workers on the same cores, and only their ratio means much.

    python -m bench.search optuna --trials 24 --steps 300000 --parallel 2      # (a)
    python -m bench.search pbt --members 4 --lr 3e-3 --max-steps 1000000       # (b)

(a) Random search: ``--trials`` trials of ``--steps`` steps, objective = deterministic evaluation of the final
checkpoint on seeds 0..9. TPE (5 random start-up trials, constant liar) + median pruner (5 start-up trials,
no pruning before a third of the budget, an intermediate value every tenth): asks new trials until the env
steps its trials used (pruned ones count what they trained) reach the random arm's total. Each arm's best
trial (by that 10-episode score) is then evaluated on seeds 0..99, deterministic: "the best found".
(b) Both arms: ``--members`` runs of the ``fast`` preset with ``learning_rate=--lr``, seeds
``--first-seed``.. (default 0..N-1), checkpoint_every 2 (so a copied latest.pt is at most 2 updates old). PBT ranks
every ``--interval`` steps, the bottom quarter copies the top quarter, learning_rate and clip_coef perturbed
(x0.8 / x1.25, resampled with probability 0.25). Solved = the deterministic 100-episode mean (seeds 0..99) of
a member's latest checkpoint >= 200; a member is evaluated whenever its training 100-episode mean is >= 200
(a screen), at most every ``--interval`` steps. Reported: wall time, the member's own step count, and all env
steps the arm had trained by then.
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a file: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import log, machine_info, save_results

SPACE = {"learning_rate": {"low": 5e-5, "high": 3e-3, "log": True}, "gamma": {"low": 0.98, "high": 0.9995},
         "gae_lambda": {"low": 0.9, "high": 0.99}, "ent_coef": {"low": 0.0, "high": 0.01},
         "clip_coef": {"low": 0.1, "high": 0.3}}
QUIET = {"checkpoint_history_every": None}  # no history snapshots: disk and time for what the bench never reads


# ---------------------------------------------------------------------- (a) Optuna vs random
def _optuna_arm(home: Path, name: str, data: dict[str, Any], step_budget: int | None,
                result: dict[str, Any]) -> None:
    """One study to its end on its own manager; fills ``result`` (timeline of the best score, steps, wall)."""
    from ppo_core.runs.manager import RunManager
    from ppo_core.search.optuna_search import OptunaRunner, create_study
    from ppo_core.search.records import SweepStore
    from ppo_core.search.spec import parse_sweep

    spec = parse_sweep(data)
    manager = RunManager(home, max_concurrent=spec.max_concurrent, executor="process")
    sweeps = SweepStore(home)
    sweep_id = sweeps.create(spec)
    study = create_study(home, spec)
    started = time.monotonic()

    def used_steps() -> int:
        return sum(int(r["global_step"] or 0) for r in sweeps.runs(sweep_id))

    class Budgeted(OptunaRunner):
        def _remaining(self) -> int:  # ask no more once the trials used the step budget
            if step_budget is not None and used_steps() >= step_budget:
                return 0
            return super()._remaining()

    timeline: list[tuple[float, float]] = []

    def note(line: str) -> None:
        log(f"[{name}] {line.strip()}")
        best = max((t.value for t in study.get_trials(deepcopy=False) if t.value is not None), default=None)
        if best is not None and (not timeline or best > timeline[-1][1]):
            timeline.append((time.monotonic() - started, best))

    runner = Budgeted(manager, spec, sweep_id, study, log=note)
    try:
        outcome = runner.run(threading.Event())
    finally:
        manager.shutdown()
    wall = time.monotonic() - started
    trials = study.get_trials(deepcopy=False)
    best = study.best_trial
    result.update({"outcome": outcome, "wall_s": wall, "env_steps": used_steps(), "timeline": timeline,
                   "trials": len(trials), "states": {s: sum(t.state.name == s for t in trials)
                                                     for s in ("COMPLETE", "PRUNED", "FAIL")},
                   "best_trial": best.number, "best_params": best.params, "best_eval10": best.value,
                   "best_run_id": best.user_attrs["run_id"], "home": str(home), "sweep_id": sweep_id})


def run_optuna_bench(args: argparse.Namespace) -> dict[str, Any]:
    from ppo_core.sharing.kept_evaluations import evaluate_and_keep
    from ppo_core.store.run_store import RunStore

    home = Path(args.home or tempfile.mkdtemp(prefix="bench-search-"))
    base = {"preset": "fast", "config": QUIET, "budget": args.steps, "space": SPACE, "method": "optuna",
            "objective": "eval", "eval_episodes": 10, "max_concurrent": args.parallel, "sample_seed": args.seed}
    budget = args.trials * args.steps
    arms = {
        "random": ({**base, "name": "random", "sampler": "random", "pruner": "none", "trials": args.trials}, None),
        "tpe+median": ({**base, "name": "tpe", "sampler": {"type": "tpe", "startup_trials": 5},
                        "pruner": {"type": "median", "startup_trials": 5, "warmup_steps": args.steps // 3},
                        "report_every": args.steps // 10, "trials": 10 * args.trials}, budget),
    }
    results: dict[str, dict[str, Any]] = {name: {} for name in arms}
    threads = [threading.Thread(target=_optuna_arm, args=(home, name, data, step_budget, results[name]))
               for name, (data, step_budget) in arms.items()]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    store = RunStore(home)
    for name, result in results.items():
        final = next(c["path"] for c in store.checkpoints(result["best_run_id"]) if c["kind"] == "final")
        row = evaluate_and_keep(store, final, episodes=100, seed=0, source="cli")
        result.update({"best_eval100_mean": row["mean"], "best_eval100_std": row["std"]})
        log(f"{name}: best trial {result['best_trial']} {result['best_params']}: 10 episodes "
            f"{result['best_eval10']:.1f}, 100 episodes {row['mean']:.1f} ± {row['std']:.1f}; {result['trials']} "
            f"trials {result['states']}, "
            f"{result['env_steps']:,} env steps, {result['wall_s'] / 60:.1f} min")
    if not args.keep:
        shutil.rmtree(home, ignore_errors=True)
    return results


# ---------------------------------------------------------------------- (b) PBT vs no PBT
class SolveWatch:
    """Screens each run of an arm and evaluates its latest checkpoint on 100 seeds when it might have solved."""

    def __init__(self, store: Any, run_ids: Any, interval: int, started: float) -> None:
        self.store, self.run_ids, self.interval, self.started = store, run_ids, interval, started
        self.checked: dict[int, int] = {}
        self.solved: dict[str, Any] | None = None
        self.evaluations: list[dict[str, Any]] = []

    def poll(self) -> None:
        import shutil as _shutil

        from ppo_core.sharing.kept_evaluations import evaluate_and_keep

        for run_id in list(self.run_ids()):
            run = self.store.get_run(run_id)
            mean, step = run["last_mean_return"], int(run["global_step"] or 0)
            if mean is None or mean < 200 or step - self.checked.get(run_id, -10**12) < self.interval:
                continue
            latest = next((c for c in self.store.checkpoints(run_id) if c["kind"] == "latest" and c["exists"]), None)
            if latest is None:
                continue
            self.checked[run_id] = step
            copy = Path(latest["path"]).with_name("bench_screen.pt")  # a still copy: latest.pt keeps moving
            _shutil.copy2(latest["path"], copy)
            row = evaluate_and_keep(self.store, copy, episodes=100, seed=0, source="cli", run_id=run_id,
                                    checkpoint_kind="latest")
            found = {"run_id": run_id, "name": run["name"], "step": row["global_step"], "mean": row["mean"],
                     "wall_s": time.monotonic() - self.started, "arm_steps": self.arm_steps()}
            self.evaluations.append(found)
            log(f"  {run['name']} at step {row['global_step']:,}: 100 episodes {row['mean']:.1f}")
            if row["mean"] >= 200 and self.solved is None:
                self.solved = found

    def arm_steps(self) -> int:
        """Env steps the arm's runs trained themselves (a fork's inherited steps not counted twice)."""
        total = 0
        for run_id in self.run_ids():
            run = self.store.get_run(run_id)
            start = 0
            forked = self.store.events(run_id, kinds=("forked",))
            if forked and forked[0]["global_step"] is not None:
                start = int(forked[0]["global_step"])
            total += max(0, int(run["global_step"] or 0) - start)
        return total


def _pbt_arm(home: Path, args: argparse.Namespace, use_pbt: bool, result: dict[str, Any]) -> None:
    from ppo_core.common.records import ACTIVE_STATUSES
    from ppo_core.config.presets import get_preset
    from ppo_core.runs.manager import RunManager
    from ppo_core.search.grid import stop_sweep
    from ppo_core.search.pbt import PBTRunner
    from ppo_core.search.records import SweepStore
    from ppo_core.search.spec import parse_sweep

    name = "pbt" if use_pbt else "plain"
    data = {"name": name, "method": "pbt", "preset": "fast", "config": {**QUIET, "learning_rate": args.lr,
                                                                        "checkpoint_every": 2,
                                                                        "seed": args.first_seed},
            "budget": args.max_steps, "population": args.members, "interval": args.interval, "init": "config",
            "space": {"learning_rate": {"low": 1e-5, "high": 1e-2, "log": True},
                      "clip_coef": {"low": 0.05, "high": 0.5}}, "sample_seed": args.seed}
    spec = parse_sweep(data)
    manager = RunManager(home, max_concurrent=args.members, executor="process")
    sweeps = SweepStore(home)
    started = time.monotonic()
    if use_pbt:
        sweep_id = sweeps.create(spec)
        runner = PBTRunner(manager, spec, sweep_id, log=lambda line: log(f"[pbt] {line.strip()}"))
        runner.start()

        def run_ids() -> list[int]:
            return [r["id"] for r in sweeps.runs(sweep_id)]
    else:
        config = get_preset("fast").replace(**QUIET, learning_rate=args.lr, checkpoint_every=2,
                                            total_timesteps=args.max_steps, seed=args.first_seed)
        ids = manager.launch(config, name="plain", seeds=list(spec.seeds))

        def run_ids() -> list[int]:
            return ids
    watch = SolveWatch(manager.store, run_ids, args.interval, started)
    try:
        while watch.solved is None:
            if use_pbt:
                active = runner.poll()
            else:
                active = any(manager.store.get_run(i)["status"] in ACTIVE_STATUSES for i in ids)
            watch.poll()
            if not active:
                break
            time.sleep(0.5)
    finally:
        if use_pbt:
            stop_sweep(manager, sweep_id)
        manager.shutdown()
    result.update({"solved": watch.solved, "evaluations": watch.evaluations, "wall_s": time.monotonic() - started,
                   "arm_steps": watch.arm_steps(), "exploits": runner.exploits if use_pbt else 0})
    log(f"[{name}] " + (f"solved by {watch.solved['name']} at its step {watch.solved['step']:,} after "
                        f"{watch.solved['wall_s'] / 60:.1f} min, {watch.solved['arm_steps']:,} arm env steps"
                        if watch.solved else f"not solved within {args.max_steps:,} steps per member"))


def run_pbt_bench(args: argparse.Namespace) -> dict[str, Any]:
    results: dict[str, dict[str, Any]] = {"pbt": {}, "plain": {}}
    homes = {arm: Path(tempfile.mkdtemp(prefix=f"bench-{arm}-")) for arm in results}
    threads = [threading.Thread(target=_pbt_arm, args=(homes[arm], args, arm == "pbt", results[arm]))
               for arm in results]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    if not args.keep:
        for home in homes.values():
            shutil.rmtree(home, ignore_errors=True)
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="bench", required=True)
    a = sub.add_parser("optuna", help="(a) TPE + median pruning vs random search")
    a.add_argument("--trials", type=int, default=24)
    a.add_argument("--steps", type=int, default=300_000)
    a.add_argument("--parallel", type=int, default=2)
    a.add_argument("--seed", type=int, default=0)
    a.add_argument("--home", help="lab home to use (default: a temporary folder)")
    b = sub.add_parser("pbt", help="(b) PBT from a poor learning rate vs the same runs without PBT")
    b.add_argument("--members", type=int, default=4)
    b.add_argument("--lr", type=float, default=3e-3)
    b.add_argument("--max-steps", type=int, default=1_000_000)
    b.add_argument("--interval", type=int, default=50_000)
    b.add_argument("--seed", type=int, default=0, help="PBT's own generator (donors, perturbations)")
    b.add_argument("--first-seed", type=int, default=0, help="members' seeds: this, +1, ... (both arms)")
    for p in (a, b):
        p.add_argument("--keep", action="store_true", help="keep the lab home(s) with the runs")
    args = parser.parse_args(argv)
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    command = "python -m bench.search " + " ".join(sys.argv[1:] if argv is None else argv)
    log(f"{command} (load average {os.getloadavg()[0]:.1f})")
    results = run_optuna_bench(args) if args.bench == "optuna" else run_pbt_bench(args)
    path = save_results(f"search-{args.bench}", {"command": command, "machine": machine_info(),
                                                 "load_avg_end": os.getloadavg(), "results": results})
    log(f"results: {path}")


if __name__ == "__main__":  # the process executor's spawn re-imports this module: keep work behind the guard
    main()

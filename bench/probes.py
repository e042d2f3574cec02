"""Small in-process measurements behind the tuning decisions (BENCHMARKS.md, "Probes").

    python -m bench.probes env-floor                     # CPU cost of stepping 16 LunarLanders, no learner
    python -m bench.probes split --set num_minibatches=8  # CPU of one rollout vs one update of `fast`
    python -m bench.probes vector-modes                  # sync vs async vector env, wall-clock
    python -m bench.probes second-start --repeats 5      # workers=2: the second process forked vs spawned
    python -m bench.probes eval-split --repeats 3        # a 100-episode evaluation, workers=1 vs split over 2

Each answers one question ("what dominates?", "does async help?") in seconds, so it can be re-run on another
machine before trusting the tuning there.
"""

from __future__ import annotations

import argparse
import functools
import tempfile
import time

from bench.common import quiet_single_thread

ENV_ID = "LunarLanderContinuous-v3"


def env_floor(num_envs: int = 16, steps: int = 256, repeats: int = 3) -> list[float]:
    """CPU ms to step ``num_envs`` envs ``steps`` times with random actions: the floor any learner pays."""
    import gymnasium as gym
    import numpy as np
    from gymnasium.vector import AutoresetMode, SyncVectorEnv

    fns = [functools.partial(gym.make, ENV_ID, disable_env_checker=True) for _ in range(num_envs)]
    envs = SyncVectorEnv(fns, copy=False, autoreset_mode=AutoresetMode.SAME_STEP)
    envs.reset(seed=0)
    rng = np.random.default_rng(0)
    times = []
    for _ in range(repeats):
        started = time.process_time()
        for _ in range(steps):
            envs.step(rng.uniform(-1, 1, (num_envs, 2)).astype(np.float32))
        times.append((time.process_time() - started) * 1000)
    envs.close()
    return times


def split(overrides: dict[str, str], updates: int = 5) -> tuple[float, float, int]:
    """Mean CPU ms of one rollout and of one update of the `fast` preset (+ overrides), after a warm-up."""
    from ppo_core.config.presets import get_preset
    from ppo_core.training.trainer import Trainer

    cfg = get_preset("fast").replace(**overrides)
    rollout = update = 0.0
    with tempfile.TemporaryDirectory() as run_dir:
        trainer = Trainer(cfg, run_dir)
        trainer.open_envs()
        trainer.apply_update(trainer.collect_rollout())
        for _ in range(updates):
            c0 = time.process_time()
            batch = trainer.collect_rollout()
            c1 = time.process_time()
            trainer.apply_update(batch)
            rollout += c1 - c0
            update += time.process_time() - c1
        trainer.close_envs()
    return rollout / updates * 1000, update / updates * 1000, cfg.batch_size


def vector_modes(updates: int = 8, repeats: int = 2) -> list[tuple[str, float]]:
    """Wall-clock env steps/s of `fast` with sync and async vector envs, alternating.

    Wall-clock, not CPU: async moves the env stepping into child processes, whose CPU this process does
    not see.
    """
    from ppo_core.config.presets import get_preset
    from ppo_core.training.trainer import Trainer

    results = []
    for _ in range(repeats):
        for mode in ("sync", "async"):
            cfg = get_preset("fast").replace(vector_mode=mode)
            with tempfile.TemporaryDirectory() as run_dir:
                trainer = Trainer(cfg, run_dir)
                trainer.open_envs()
                trainer.apply_update(trainer.collect_rollout())
                started = time.perf_counter()
                for _ in range(updates):
                    trainer.apply_update(trainer.collect_rollout())
                seconds = time.perf_counter() - started
                trainer.close_envs()
            results.append((mode, updates * cfg.batch_size / seconds))
    return results


def second_start(repeats: int = 5, preset: str = "fast") -> list[tuple[str, float]]:
    """Wall seconds of ``Trainer.open_envs`` with workers=2 (the second process started, its envs reset, the
    first meeting passed), its start method forked and spawned alternately (parallel.start_method)."""
    import os

    from ppo_core.config.presets import get_preset
    from ppo_core.training.parallel import START_METHOD_ENV
    from ppo_core.training.trainer import Trainer

    results = []
    for _ in range(repeats):
        for method in ("fork", "spawn"):
            os.environ[START_METHOD_ENV] = method
            with tempfile.TemporaryDirectory() as run_dir:
                trainer = Trainer(get_preset(preset).replace(workers=2), run_dir)
                started = time.perf_counter()
                trainer.open_envs()
                results.append((method, time.perf_counter() - started))
                trainer.close_envs()
    os.environ.pop(START_METHOD_ENV, None)
    return results


def eval_split(repeats: int = 3) -> list[tuple[int, float]]:
    """Wall seconds of one periodic evaluation (100 episodes) of the shipped demo agent inside a trainer
    with workers=1 and with workers=2 (Trainer.evaluate_now: half of the episodes in each process)."""
    from ppo_core.sharing.demo import demo_checkpoint_path
    from ppo_core.sharing.policy import load_policy
    from ppo_core.training.trainer import Trainer

    demo = demo_checkpoint_path()
    config = load_policy(demo).config.replace(eval_every=32_768, eval_episodes=100)
    results = []
    for _ in range(repeats):
        for workers in (1, 2):
            with tempfile.TemporaryDirectory() as run_dir:
                trainer = Trainer(config.replace(workers=workers), run_dir, resume_from=demo)
                trainer.open_envs()
                started = time.perf_counter()
                trainer.evaluate_now()
                results.append((workers, time.perf_counter() - started))
                trainer.close_envs()
    return results


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    sub = parser.add_subparsers(dest="probe", required=True)
    sub.add_parser("env-floor", help="CPU ms to step 16 envs x 256 steps with random actions")
    split_parser = sub.add_parser("split", help="CPU ms of a rollout vs an update of the fast preset")
    split_parser.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    sub.add_parser("vector-modes", help="sync vs async vector env, env steps/s wall-clock")
    start_parser = sub.add_parser("second-start", help="workers=2 start-up, second process forked vs spawned")
    start_parser.add_argument("--repeats", type=int, default=5)
    start_parser.add_argument("--preset", default="fast")
    eval_parser = sub.add_parser("eval-split", help="a 100-episode evaluation, workers=1 vs split over two")
    eval_parser.add_argument("--repeats", type=int, default=3)
    args = parser.parse_args(argv)
    quiet_single_thread()
    if args.probe == "env-floor":
        times = env_floor()
        print(f"16 envs x 256 steps (4,096 env steps): {', '.join(f'{t:.0f}' for t in times)} ms CPU")
    elif args.probe == "split":
        overrides = dict(item.split("=", 1) for item in args.set)
        rollout, update, batch = split(overrides)
        print(f"fast {overrides or ''}: rollout {rollout:.0f} ms + update {update:.0f} ms CPU per {batch:,} steps "
              f"= {batch / (rollout + update) * 1000:,.0f} steps per CPU second")
    elif args.probe == "second-start":
        import os
        import statistics

        results = second_start(args.repeats, args.preset)
        for method in ("fork", "spawn"):
            seconds = [s for m, s in results if m == method]
            each = ", ".join(f"{s:.3f}" for s in seconds)
            print(f"{method}: start-up {statistics.median(seconds):.3f} s median ({each})")
        print(f"load average {os.getloadavg()[0]:.1f}")
    elif args.probe == "eval-split":
        import os
        import statistics

        results = eval_split(args.repeats)
        for workers in (1, 2):
            seconds = [s for w, s in results if w == workers]
            each = ", ".join(f"{s:.2f}" for s in seconds)
            print(f"workers={workers}: {statistics.median(seconds):.2f} s median ({each})")
        print(f"load average {os.getloadavg()[0]:.1f}")
    else:
        for mode, sps in vector_modes():
            print(f"{mode}: {sps:,.0f} env steps/s wall-clock")


if __name__ == "__main__":
    main()

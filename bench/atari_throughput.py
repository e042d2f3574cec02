"""Env steps per second of a whole training process on Atari: PPO Lab's `atari` preset against Stable-Baselines3's
PPO ``CnnPolicy`` with the same settings, each a fresh process timed from outside.

    python -m bench.atari_throughput lab --steps 8192        # python -m ppo_core train --preset atari ...
    python -m bench.atari_throughput sb3 --steps 8192        # SB3 PPO CnnPolicy, the same settings
    python -m bench.atari_throughput pair --steps 8192 --rounds 2   # A B A B, the ratio pair by pair
    python -m bench.atari_throughput pair --env ALE/Pong-v5 ...      # another game (Breakout by default)

Same settings on both sides (CleanRL's ppo_atari.py, which the preset follows): ``ALE/Breakout-v5`` made with
``frameskip=1`` (v5's sticky actions 0.25 kept), 30 no-ops, frame skip 4 with max-pooling, 84x84 grey, 4
frames stacked, a lost life terminal for training, rewards clipped to their sign; 8 envs x 128 steps, 4
epochs of 4 minibatches (256), lr 2.5e-4 annealed, clip 0.1 (value clipping 0.1 too), entropy 0.01, vf 0.5,
grad norm 0.5, gamma 0.99, lambda 0.95, the Nature CNN shared by actor and critic; torch on one thread, CPU.
SB3's AtariWrapper also presses FIRE at reset (FireResetEnv); ours does not (the agent learns to).

The lab side is the real command (``python -m ppo_core train``: the SQLite store, TensorBoard files and
checkpoints included, in a throwaway lab home); SB3 runs ``PPO.learn`` with no logger output. Each side reports
its steps over its whole wall time (start-up, imports and env creation included) and over the training loop
alone (lab: from the run's first update record's start; SB3: from ``learn`` to its end). On a machine shared
with other work the wall time measures the CPU share each side got as much as its speed, so each side's CPU
seconds (user + system, children included) are reported too, and a rate over them.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ENV_ID = "ALE/Breakout-v5"


def run_lab(steps: int, env_id: str = ENV_ID) -> dict[str, float]:
    """The CLI in a child process (what a user runs); its wall time is the measure."""
    with tempfile.TemporaryDirectory(prefix="ppo-lab-atari-bench-") as home:
        started = time.perf_counter()
        subprocess.run([sys.executable, "-m", "ppo_core", "train", "--preset", "atari", "--env", env_id,
                        "--total-timesteps", str(steps), "--set", "checkpoint_history_every=0"],
                       check=True, env={**os.environ, "PPO_LAB_HOME": home}, stdout=subprocess.DEVNULL)
        return {"steps": steps, "wall_seconds": time.perf_counter() - started}


def run_sb3(steps: int, env_id: str = ENV_ID) -> dict[str, float]:
    """SB3's PPO CnnPolicy with the preset's settings, in this process."""
    started = time.perf_counter()
    import ale_py
    import gymnasium as gym
    import torch
    from stable_baselines3 import PPO
    from stable_baselines3.common.env_util import make_atari_env
    from stable_baselines3.common.vec_env import VecFrameStack

    torch.set_num_threads(1)
    gym.register_envs(ale_py)
    envs = VecFrameStack(make_atari_env(env_id, n_envs=8, seed=0, env_kwargs={"frameskip": 1}), n_stack=4)
    model = PPO("CnnPolicy", envs, n_steps=128, batch_size=256, n_epochs=4, learning_rate=lambda f: 2.5e-4 * f,
                clip_range=0.1, clip_range_vf=0.1, ent_coef=0.01, vf_coef=0.5, max_grad_norm=0.5, gamma=0.99,
                gae_lambda=0.95, device="cpu", seed=0, verbose=0)
    learning = time.perf_counter()
    model.learn(total_timesteps=steps)
    done = time.perf_counter()
    envs.close()
    return {"steps": steps, "wall_seconds": done - started, "learn_seconds": done - learning}


def _cpu_seconds(who: int) -> float:
    usage = resource.getrusage(who)
    return usage.ru_utime + usage.ru_stime


def pair(steps: int, rounds: int, env_id: str = ENV_ID) -> None:
    """Lab and SB3 in turn, each in a fresh process, ``rounds`` times; the ratio of their rates per round."""
    rows = []
    for r in range(rounds):
        times, cpu = {}, {}
        for side in ("lab", "sb3"):
            started, cpu_before = time.perf_counter(), _cpu_seconds(resource.RUSAGE_CHILDREN)
            subprocess.run([sys.executable, "-m", "bench.atari_throughput", side, "--steps", str(steps),
                            "--env", env_id], check=True, stdout=subprocess.DEVNULL)
            times[side] = time.perf_counter() - started
            cpu[f"{side}_cpu"] = _cpu_seconds(resource.RUSAGE_CHILDREN) - cpu_before
        ratio = times["sb3"] / times["lab"]
        rows.append({"round": r + 1, **times, **cpu, "lab_sps": steps / times["lab"], "sb3_sps": steps / times["sb3"],
                     "ratio": ratio, "cpu_ratio": cpu["sb3_cpu"] / cpu["lab_cpu"]})
        print(json.dumps(rows[-1]), flush=True)
    for key, what in (("ratio", "wall"), ("cpu_ratio", "CPU")):
        ratios = [row[key] for row in rows]
        print(f"{env_id}: lab/SB3 steps per {what} second, whole process, {steps} steps: median ratio "
              f"{statistics.median(ratios):.2f} (min {min(ratios):.2f}, max {max(ratios):.2f}) over {rounds} rounds")


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("side", choices=("lab", "sb3", "pair"))
    parser.add_argument("--steps", type=int, default=8192)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--env", default=ENV_ID, help="an ALE/...-v5 game id")
    args = parser.parse_args(argv)
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    if args.side == "pair":
        pair(args.steps, args.rounds, args.env)
        return
    result = run_lab(args.steps, args.env) if args.side == "lab" else run_sb3(args.steps, args.env)
    cpu = _cpu_seconds(resource.RUSAGE_SELF) + _cpu_seconds(resource.RUSAGE_CHILDREN)
    line = json.dumps({"side": args.side, "env": args.env, **result, "sps": args.steps / result["wall_seconds"],
                       "cpu_seconds": cpu, "sps_per_cpu_second": args.steps / cpu})
    print(line)
    print(line, file=sys.stderr, flush=True)  # pair() keeps stdout quiet; its log (stderr) keeps this line


if __name__ == "__main__":
    main()

"""MuJoCo / BipedalWalker / MinAtar quality: our preset vs Stable-Baselines3 with RL Baselines3 Zoo's settings
(MinAtar, which RL Zoo does not cover: the `minatar` preset's own settings on MinAtar's network), same seeds.

Both implementations train the same env for the same budget and are evaluated on the same schedule with
``ppo_core.sharing.evaluation.evaluate`` (deterministic, env seeds 1,000,000.., the lab's standard seeds), at the first
update boundary at or after every ``--eval-every`` env steps and at the end; the clock pauses while evaluating,
so "training seconds" are training's own. Wall-clock to the same score is the first evaluation at or above a
score, per run; the table gives the medians and their ratio SB3 / ours.

    nice -n 5 python -m bench.mujoco_quality --env halfcheetah --seeds 0-4 --sb3-seeds 0,1
    python -m bench.mujoco_quality --env minatar-breakout --seeds 0 --sb3-seeds 0 --eval-every 100000

The MinAtar keys (``minatar-breakout``, ``minatar-spaceinvaders``, ``minatar-asterix``) train the `minatar`
preset on that game; SB3 trains a CnnPolicy whose features extractor is MinAtar's body (the lab's grid CNN:
one 3x3 convolution of 16, 128 units), shared by linear actor and critic heads as the preset's, on the lab's own
env (uint8 0/255 channel-first grids, episode cap), with the preset's PPO settings (its value clipping is SB3's
``clip_range_vf``; a linear learning-rate schedule as the preset's annealing).

``--set KEY=VALUE`` (repeatable, the CLI's syntax) changes our preset for a settings experiment; SB3 keeps RL Zoo's
settings, and the results file records the changes.

``--merge FILE[:ours|:sb3] ...`` prints one table over results files of separate runs (more seeds later, or one
side's runs with other settings).

Jobs run one at a time (a shared 2-core machine), interleaved by seed (ours s0, sb3 s0, ours s1, ...), each in
a fresh single-thread process; the results file is rewritten after every job, so a session cut short keeps
what finished. Results: ``bench/results/mujoco_quality-<env>-<stamp>.json`` and a markdown table on stdout.
"""

from __future__ import annotations

import argparse
import json
import math
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from bench import common
from bench.common import (
    dispatch,
    emit_result,
    finish_worker,
    log,
    machine_info,
    median,
    parse_int_list,
    quiet_single_thread,
    save_results,
    start_worker,
)

#: RL Baselines3 Zoo, hyperparams/ppo.yml (HalfCheetah-v3, Hopper-v3, BipedalWalker-v3 with the lr this lab uses):
#: (n_envs, PPO kwargs, policy_kwargs); ``normalize: true`` = VecNormalize(gamma=gamma) for all three.
SB3_ZOO: dict[str, tuple[int, dict[str, Any], dict[str, Any]]] = {
    "halfcheetah": (1, {"n_steps": 512, "batch_size": 64, "gamma": 0.98, "learning_rate": 2.0633e-05,
                        "ent_coef": 0.000401762, "clip_range": 0.1, "n_epochs": 20, "gae_lambda": 0.92,
                        "max_grad_norm": 0.8, "vf_coef": 0.58096},
                    {"log_std_init": -2, "ortho_init": False, "activation": "relu", "net_arch": [256, 256]}),
    "hopper": (1, {"n_steps": 512, "batch_size": 32, "gamma": 0.999, "learning_rate": 9.80828e-05,
                   "ent_coef": 0.00229519, "clip_range": 0.2, "n_epochs": 5, "gae_lambda": 0.99,
                   "max_grad_norm": 0.7, "vf_coef": 0.835671},
               {"log_std_init": -2, "ortho_init": False, "activation": "relu", "net_arch": [256, 256]}),
    "bipedalwalker": (32, {"n_steps": 2048, "batch_size": 64, "gae_lambda": 0.95, "gamma": 0.999, "n_epochs": 10,
                           "ent_coef": 0.0, "learning_rate": 3e-4, "clip_range": 0.18}, {}),
}
#: The MinAtar games compared (bench key -> MinAtar's Gymnasium id), each trained with the `minatar` preset.
MINATAR_GAMES = {"minatar-breakout": "MinAtar/Breakout-v1", "minatar-spaceinvaders": "MinAtar/SpaceInvaders-v1",
                 "minatar-asterix": "MinAtar/Asterix-v1"}
#: Scores whose wall-clock is compared (per env), besides each run's final evaluation.
SCORES = {"halfcheetah": (1000.0, 2000.0, 3000.0, 4000.0, 5000.0), "hopper": (1000.0, 2000.0, 3000.0),
          "bipedalwalker": (100.0, 200.0, 250.0), "minatar-breakout": (5.0, 10.0),
          "minatar-spaceinvaders": (20.0, 50.0), "minatar-asterix": (5.0, 10.0)}


def our_preset(env: str) -> Any:
    """The preset a bench key trains (a MinAtar key: the `minatar` preset on that game)."""
    from ppo_core.config.presets import get_preset

    if env in MINATAR_GAMES:
        return get_preset("minatar").replace(env_id=MINATAR_GAMES[env])
    return get_preset(env)


def sb3_minatar_settings(cfg: Any) -> tuple[int, dict[str, Any]]:
    """SB3's PPO arguments equal to the `minatar` preset's (n_envs, kwargs): the same rollout, batch, epochs,
    losses and schedule, so the two implementations differ in code, not in settings."""
    batch = cfg.num_envs * cfg.num_steps // cfg.num_minibatches
    return cfg.num_envs, {"n_steps": cfg.num_steps, "batch_size": batch, "n_epochs": cfg.update_epochs,
                          "gamma": cfg.gamma, "gae_lambda": cfg.gae_lambda, "clip_range": cfg.clip_coef,
                          "clip_range_vf": cfg.clip_coef if cfg.clip_vloss else None, "ent_coef": cfg.ent_coef,
                          "vf_coef": cfg.vf_coef, "max_grad_norm": cfg.max_grad_norm,
                          "learning_rate": cfg.learning_rate, "normalize_advantage": cfg.norm_adv}


class Tracker:
    """The evaluation schedule and the training clock (paused while evaluating)."""

    def __init__(self, env_id: str, eval_every: int, episodes: int) -> None:
        self.env_id, self.eval_every, self.episodes = env_id, eval_every, episodes
        self.next_eval = eval_every
        self.started = time.perf_counter()
        self.started_cpu = time.process_time()  # this process's CPU time: robust to the neighbours' load
        self.eval_total = self.eval_cpu = 0.0
        self.trace: list[dict[str, float]] = []

    def train_seconds(self) -> float:
        return time.perf_counter() - self.started - self.eval_total

    def train_cpu_seconds(self) -> float:
        return time.process_time() - self.started_cpu - self.eval_cpu

    def evaluate(self, step: int, policy: Any, episodes: int | None = None) -> None:
        """Evaluate on the standard seeds (``episodes``, default the schedule's: the final one may be longer)."""
        from ppo_core.sharing.evaluation import evaluate
        from ppo_core.sharing.results import STANDARD_SEED

        episodes = episodes or self.episodes
        seconds, cpu = self.train_seconds(), self.train_cpu_seconds()
        t0, cpu0 = time.perf_counter(), time.process_time()
        result = evaluate(policy, episodes=episodes, seed=STANDARD_SEED, deterministic=True,
                          num_envs=min(episodes, 16))
        self.eval_total += time.perf_counter() - t0
        self.eval_cpu += time.process_time() - cpu0
        self.trace.append({"global_step": step, "train_seconds": seconds, "train_cpu_seconds": cpu,
                           "mean": result.mean, "std": result.std})
        # Every point also goes to a progress file at once: a run the session cuts short still has its curve.
        common.RESULTS_DIR.mkdir(parents=True, exist_ok=True)
        with (common.RESULTS_DIR / "mujoco_quality-progress.jsonl").open("a") as handle:
            handle.write(json.dumps({"tag": common.LOG_TAG.strip(), **self.trace[-1]}) + "\n")
        log(f"step {step:>9,}  train {seconds:8.1f}s (cpu {cpu:8.1f}s)  eval mean {result.mean:9.1f} ± "
            f"{result.std:7.1f}")
        self.next_eval = (step // self.eval_every + 1) * self.eval_every

    def maybe(self, step: int, policy_factory: Any) -> None:
        if step >= self.next_eval:
            self.evaluate(step, policy_factory())


class SB3Policy:
    """An SB3 model + its frozen VecNormalize observation statistics, as ``evaluate`` calls a policy."""

    def __init__(self, model: Any, vecnorm: Any, env_id: str, env_source: Any = None) -> None:
        self.model, self.vecnorm, self.env_id = model, vecnorm, env_id
        self.env_source = env_source  # evaluation makes this env (the lab's MinAtar frames), as training did

    def __call__(self, obs: np.ndarray, deterministic: bool = True) -> np.ndarray:
        seen = obs if self.vecnorm is None else self.vecnorm.normalize_obs(obs)
        actions, _ = self.model.predict(seen, deterministic=deterministic)
        return actions  # predict clips Box actions to the space itself


def sb3_grid_cnn() -> type:
    """MinAtar's network body as an SB3 features extractor: the lab's GridCNN layers (scaled by SB3's own
    ``normalize_images``), so both sides train the same network."""
    import torch
    from stable_baselines3.common.torch_layers import BaseFeaturesExtractor

    from ppo_core.algorithm.cnn import GRID_FEATURES

    class GridExtractor(BaseFeaturesExtractor):
        def __init__(self, observation_space: Any) -> None:
            super().__init__(observation_space, GRID_FEATURES)
            channels, height, width = observation_space.shape
            self.body = torch.nn.Sequential(
                torch.nn.Conv2d(channels, 16, 3, stride=1), torch.nn.ReLU(), torch.nn.Flatten(),
                torch.nn.Linear(16 * (height - 2) * (width - 2), GRID_FEATURES), torch.nn.ReLU())

        def forward(self, observations: torch.Tensor) -> torch.Tensor:
            return self.body(observations)

    return GridExtractor


def sb3_setup(env: str, seed: int) -> dict[str, Any]:
    """What SB3 trains for a bench key: its vec env, the env's source for evaluation (MinAtar: the lab's frames),
    the policy class and kwargs, PPO's kwargs, and those settings as JSON for the results file."""
    import torch
    from stable_baselines3.common.env_util import make_vec_env
    from stable_baselines3.common.vec_env import VecNormalize

    from ppo_core.envs.maker import EnvSource, make_env

    cfg = our_preset(env)
    if env in MINATAR_GAMES:
        source = EnvSource.of(cfg)
        n_envs, kwargs = sb3_minatar_settings(cfg)
        rate = kwargs["learning_rate"]
        return {"vec": make_vec_env(lambda: make_env(source), n_envs=n_envs, seed=seed), "source": source,
                "policy": "CnnPolicy", "recorded": {"n_envs": n_envs, **kwargs, "policy": "MinAtar body, shared"},
                "kwargs": {**kwargs, "learning_rate": lambda remaining: rate * remaining},  # the preset's annealing
                "policy_kwargs": {"features_extractor_class": sb3_grid_cnn(), "net_arch": [],
                                  "share_features_extractor": True}}
    n_envs, kwargs, policy_kwargs = SB3_ZOO[env]
    policy_kwargs = dict(policy_kwargs)
    if policy_kwargs.pop("activation", None) == "relu":
        policy_kwargs["activation_fn"] = torch.nn.ReLU
    vec = VecNormalize(make_vec_env(cfg.env_id, n_envs=n_envs, seed=seed), gamma=kwargs["gamma"])
    return {"vec": vec, "source": None, "policy": "MlpPolicy", "kwargs": kwargs, "policy_kwargs": policy_kwargs,
            "recorded": {"n_envs": n_envs, **kwargs, "policy_kwargs": SB3_ZOO[env][2]}}


def run_sb3(env: str, seed: int, steps: int, eval_every: int, episodes: int,
            final_episodes: int | None = None) -> dict[str, Any]:
    from stable_baselines3 import PPO
    from stable_baselines3.common.callbacks import BaseCallback
    from stable_baselines3.common.vec_env import VecNormalize

    env_id = our_preset(env).env_id
    setup = sb3_setup(env, seed)
    vec, source = setup["vec"], setup["source"]
    vecnorm = vec if isinstance(vec, VecNormalize) else None
    tracker = Tracker(env_id, eval_every, episodes)

    class EvalCallback(BaseCallback):
        def _on_rollout_start(self) -> None:  # right after the previous rollout's train(): an update boundary
            tracker.maybe(self.num_timesteps, lambda: SB3Policy(self.model, vecnorm, env_id, source))

        def _on_step(self) -> bool:
            return True

    model = PPO(setup["policy"], vec, seed=seed, device="cpu", verbose=0, policy_kwargs=setup["policy_kwargs"],
                **setup["kwargs"])
    model.learn(total_timesteps=steps, callback=EvalCallback())
    train_seconds = tracker.train_seconds()
    tracker.evaluate(int(model.num_timesteps), SB3Policy(model, vecnorm, env_id, source), final_episodes)
    vec.close()
    return {"impl": "sb3", "env": env, "seed": seed, "final_step": int(model.num_timesteps),
            "train_seconds": train_seconds, "trace": tracker.trace, "hyperparameters": setup["recorded"]}


def run_ours(env: str, seed: int, steps: int, eval_every: int, episodes: int,
             sets: Sequence[str] = (), final_episodes: int | None = None) -> dict[str, Any]:
    from ppo_core.cli.train import parse_sets
    from ppo_core.common.records import BaseSink, UpdateRecord
    from ppo_core.training.trainer import Trainer

    cfg = our_preset(env).replace(**parse_sets(sets)).replace(
        seed=seed, total_timesteps=steps, target_return=None, tensorboard=False, checkpoint_history_every=0)
    if env in MINATAR_GAMES:  # this bench evaluates both sides itself: the run's own evaluations would cost ours only
        cfg = cfg.replace(eval_every=0, deliver="final")
    tracker = Tracker(cfg.env_id, eval_every, episodes)
    holder: dict[str, Any] = {}

    class EvalSink(BaseSink):
        def on_update(self, record: UpdateRecord) -> None:
            if record.global_step < steps:  # the end is evaluated below, after the run
                tracker.maybe(record.global_step, lambda: holder["trainer"].policy())

    with tempfile.TemporaryDirectory(prefix="mujoco-") as tmp:
        trainer = Trainer(cfg, Path(tmp), sinks=[EvalSink()])
        holder["trainer"] = trainer
        outcome = trainer.run()
        train_seconds = tracker.train_seconds()
        tracker.evaluate(outcome.global_step, trainer.policy(), final_episodes)
    return {"impl": "ours", "env": env, "seed": seed, "overrides": list(sets), "final_step": outcome.global_step,
            "status": outcome.status, "train_seconds": train_seconds, "trace": tracker.trace,
            "engine": trainer.engine_choice.describe(), "hyperparameters": cfg.to_dict()}


def worker_main(args: argparse.Namespace) -> None:
    quiet_single_thread()
    impl, seed = args.impl, args.seed[0]
    common.LOG_TAG = f" [{args.env} {impl} s{seed}]"
    started = time.perf_counter()
    if impl == "sb3":
        result = run_sb3(args.env, seed, args.steps, args.eval_every, args.eval_episodes, args.final_episodes)
    else:
        result = run_ours(args.env, seed, args.steps, args.eval_every, args.eval_episodes, args.sets,
                          args.final_episodes)
    result["process_seconds"] = time.perf_counter() - started
    emit_result(result)


def orchestrate(args: argparse.Namespace) -> None:
    sb3_seeds = set(args.sb3_seeds)
    jobs = [(impl, s) for s in sorted(set(args.seed) | sb3_seeds) for impl in ("ours", "sb3")
            if (impl == "ours" and s in args.seed) or (impl == "sb3" and s in sb3_seeds)]
    extra = ["--env", args.env, "--steps", str(args.steps), "--eval-every", str(args.eval_every),
             "--eval-episodes", str(args.eval_episodes), *(f"--set={item}" for item in args.sets)]
    if args.final_episodes:
        extra += ["--final-episodes", str(args.final_episodes)]
    log(f"{len(jobs)} jobs, one at a time: {jobs}")
    payload: dict[str, Any] = {"command": args.command_line, "machine": machine_info(),
                               "started_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
                               "env": args.env, "overrides": args.sets, "steps": args.steps,
                               "eval_every": args.eval_every, "eval_episodes": args.eval_episodes,
                               "final_episodes": args.final_episodes or args.eval_episodes, "results": []}
    path = save_results(f"mujoco_quality-{args.env}", payload)
    for impl, seed in jobs:
        proc = start_worker("bench.mujoco_quality", ["--impl", impl, "--seeds", str(seed), *extra])
        try:
            result = finish_worker(proc, f"{impl} s{seed}")
        except (RuntimeError, ValueError) as exc:  # one broken run must not lose the others' results
            result = {"impl": impl, "seed": seed, "error": str(exc), "trace": []}
        payload["results"].append(result)
        path.write_text(json.dumps(payload, indent=2))
        log(f"done {impl} s{seed}: final {result['trace'][-1]['mean'] if result['trace'] else 'failed'}")
    print(markdown(payload))
    log(f"results: {path}")


def merge(specs: Sequence[str]) -> dict[str, Any]:
    """Several results files as one payload, for one table over seeds measured in separate runs of this bench.

    Each spec is ``FILE`` (all its runs) or ``FILE:ours`` / ``FILE:sb3`` (one side's). Files of different envs,
    budgets or evaluation schedules are refused: their traces do not line up."""
    payload: dict[str, Any] | None = None
    for spec in specs:
        name, _, impl = spec.rpartition(":") if spec.endswith((":ours", ":sb3")) else (spec, "", "")
        data = json.loads(Path(name).read_text())
        shape = {key: data[key] for key in ("env", "steps", "eval_every", "eval_episodes")}
        if payload is None:
            payload = {**shape, "command": "merged: " + " ".join(specs), "results": []}
        elif any(payload[key] != value for key, value in shape.items()):
            raise SystemExit(f"{name}: measures {shape}, not {({k: payload[k] for k in shape})}; merge files of "
                             "one env, budget and evaluation schedule")
        payload["results"] += [r for r in data["results"] if not impl or r["impl"] == impl]
    if payload is None:
        raise SystemExit("--merge needs at least one results file")
    return payload


def trace_table(payload: dict[str, Any]) -> str:
    """Each run's evaluation means along its schedule, its final mean ± std, and its training / CPU seconds."""
    results = sorted((r for r in payload["results"] if not r.get("error")), key=lambda r: (r["impl"], r["seed"]))
    if not results:
        return ""
    points = max(len(r["trace"]) for r in results)
    at = [(i + 1) * payload["eval_every"] for i in range(points - 1)]
    steps = [f"{n / 1e6:g}M" if n >= 1_000_000 else f"{n / 1000:g}k" for n in at]
    lines = ["| run | " + " | ".join(steps) + " | final | training s / CPU s |",
             "|---" * (points + 2) + "|"]
    for r in results:
        *along, last = r["trace"]
        cells = [f"{p['mean']:,.0f}" for p in along] + [""] * (points - 1 - len(along))
        lines.append(f"| {r['impl']} s{r['seed']} | " + " | ".join(cells) + f" | **{last['mean']:,.1f} ± "
                     f"{last['std']:,.1f}** | {last['train_seconds']:,.0f} / {last.get('train_cpu_seconds', 0):,.0f} |")
    return "\n".join(lines)


def first_reaching(trace: list[dict[str, float]], score: float) -> dict[str, float] | None:
    return next((p for p in trace if p["mean"] >= score), None)


def markdown(payload: dict[str, Any]) -> str:
    """Per-run traces, final scores and training time, then per score: medians of steps/seconds to reach it, ratio."""
    results = [r for r in payload["results"] if not r.get("error")]
    lines = [trace_table(payload), "",
             "| impl | seed | final step | final eval mean ± std | training s | evaluations |",
             "|---|---|---|---|---|---|"]
    for r in sorted(results, key=lambda r: (r["impl"], r["seed"])):
        last = r["trace"][-1]
        lines.append(f"| {r['impl']} | {r['seed']} | {r['final_step']:,} | {last['mean']:.1f} ± {last['std']:.1f} | "
                     f"{r['train_seconds']:.0f} | {len(r['trace'])} |")
    for r in payload["results"]:
        if r.get("error"):
            lines.append(f"| {r['impl']} | {r['seed']} | failed: {r['error']} | | | |")
    lines += ["", "| impl | runs | final mean (median of runs) | final mean ± std over runs |", "|---|---|---|---|"]
    for impl in ("ours", "sb3"):
        finals = [r["trace"][-1]["mean"] for r in results if r["impl"] == impl]
        if finals:
            lines.append(f"| {impl} | {len(finals)} | {median(finals):.1f} | {np.mean(finals):.1f} ± "
                         f"{np.std(finals):.1f} |")
    lines += ["", "| score | ours: reached | ours: median steps / training s / CPU s | sb3: reached | "
                  "sb3: median steps / training s / CPU s | wall-clock ratio SB3 / ours | CPU-time ratio |",
              "|---|---|---|---|---|---|---|"]
    for score in SCORES.get(payload["env"], ()):
        cells, secs, cpus = [], {}, {}
        for impl in ("ours", "sb3"):
            runs = [r for r in results if r["impl"] == impl]
            hits = [first_reaching(r["trace"], score) for r in runs]
            # a run that never reached the score counts as infinitely slow: a median is finite if most reached it
            steps = [h["global_step"] if h else math.inf for h in hits]
            seconds = [h["train_seconds"] if h else math.inf for h in hits]
            cpu = [h.get("train_cpu_seconds", math.nan) if h else math.inf for h in hits]
            secs[impl], cpus[impl] = median(seconds), median(cpu)
            cells += [f"{sum(h is not None for h in hits)}/{len(runs)}",
                      f"{median(steps):,.0f} / {median(seconds):.0f} / {median(cpu):.0f}" if runs else "-"]
        ratio = (f"{secs['sb3'] / secs['ours']:.2f}x" if all(math.isfinite(v) for v in secs.values()) else "-")
        cpu_ratio = (f"{cpus['sb3'] / cpus['ours']:.2f}x" if all(math.isfinite(v) for v in cpus.values()) else "-")
        lines.append(f"| {score:g} | " + " | ".join(cells) + f" | {ratio} | {cpu_ratio} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--env", choices=sorted([*SB3_ZOO, *MINATAR_GAMES]), default="halfcheetah",
                        help="the preset (and its env), or a MinAtar game (the minatar preset)")
    parser.add_argument("--impl", choices=("ours", "sb3"), default="ours", help=argparse.SUPPRESS)
    parser.add_argument("--seeds", dest="seed", type=parse_int_list, default=[0], help="our seeds, e.g. 0-4")
    parser.add_argument("--sb3-seeds", type=parse_int_list, default=[0], help="SB3's seeds (a subset: it is slow)")
    parser.add_argument("--steps", type=int, default=1_000_000, help="env steps per run (both implementations)")
    parser.add_argument("--eval-every", type=int, default=50_000, help="env steps between evaluations")
    parser.add_argument("--eval-episodes", type=int, default=10, help="episodes per evaluation")
    parser.add_argument("--final-episodes", type=int, default=None,
                        help="episodes of the evaluation at the end (default: --eval-episodes; 100 is the standard)")
    parser.add_argument("--set", dest="sets", metavar="KEY=VALUE", action="append", default=[],
                        help="change one of our preset's hyperparameters (ours only; SB3 keeps RL Zoo's), "
                             "e.g. --set num_steps=2048 for a settings experiment")
    parser.add_argument("--merge", nargs="+", metavar="FILE[:ours|:sb3]",
                        help="print one table over results files of separate runs (same env and schedule)")
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.merge:
        print(markdown(merge(args.merge)))
        return
    dispatch(args, argv, "bench.mujoco_quality", worker_main, orchestrate)


if __name__ == "__main__":
    main()

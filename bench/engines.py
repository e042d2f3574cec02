"""The minibatch step of each engine (and, optionally, of an older checkout) on a preset's networks.

    python -m bench.engines --preset seed --repeats 5
    python -m bench.engines --preset seed,fast --repeats 5 --baseline /path/to/older/checkout

One PPO update (``ppo.ppo_update``: update_epochs x num_minibatches gradient steps, Adam included) over a
synthetic rollout batch of the preset's size, with the preset's networks (built by
``networks.build_networks`` for LunarLanderContinuous's spaces: 8 observations, 2 actions) and loss
settings. No env is stepped: this is the learner alone, what an engine changes. Each measurement runs in a
fresh single-thread process; kinds alternate (fused, autograd[, baseline], fused, ...) so all see the same
machine over the same minutes. Reported per kind: the median over repeats of the per-gradient-step time
(wall and CPU) of the best of ``--updates`` updates after one warm-up update, and each repeat's ratio to
the fused run of the same round. ``--baseline`` runs the same measurement with the ``ppo_core`` of another
checkout (e.g. ``git worktree add /tmp/old <commit>``): its update API before the engines is detected.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from typing import Any

from bench.common import (
    dispatch,
    emit_result,
    finish_worker,
    log,
    machine_info,
    median,
    quiet_single_thread,
    save_results,
    start_worker,
)

KINDS = ("fused", "autograd")


def measure(preset: str, kind: str, updates: int, seed: int) -> dict[str, Any]:
    """Time ``updates`` updates of the preset's learner; the engine is ``kind`` (or the baseline's own)."""
    import torch

    from ppo_core.algorithm import ppo
    from ppo_core.algorithm.buffer import RolloutBatch
    from ppo_core.algorithm.loss import LossSettings
    from ppo_core.algorithm.networks import build_networks, build_optimizer
    from ppo_core.config.presets import get_preset
    from ppo_core.envs.factory import SpaceSpec

    cfg = get_preset(preset)
    spec = SpaceSpec(8, False, 2, (-1.0, -1.0), (1.0, 1.0))
    torch.manual_seed(seed)
    actor, critic = build_networks(spec, cfg)
    optimizer = build_optimizer(actor, critic, cfg)
    g = torch.Generator().manual_seed(seed)
    n = cfg.batch_size
    obs = torch.randn(n, spec.obs_dim, generator=g)
    with torch.no_grad():
        actions, log_probs = actor.sample(obs, g)
    values, advantages = torch.randn(n, generator=g), torch.randn(n, generator=g)
    batch = RolloutBatch(obs, actions, log_probs, values, advantages, values + advantages)
    settings = LossSettings.from_config(cfg)
    generator = torch.Generator().manual_seed(seed + 1)
    if hasattr(ppo, "minibatch_grads"):  # a checkout from before the engines: one hand-derived path
        def update() -> Any:
            return ppo.ppo_update(actor, critic, optimizer, batch, settings, generator)
    else:
        from ppo_core.algorithm.engines import make_engine

        engine = make_engine(kind, actor, critic, optimizer)

        def update() -> Any:
            return ppo.ppo_update(engine, batch, settings, generator)

    update()  # warm-up: allocator, lazy imports
    steps = settings.update_epochs * settings.num_minibatches
    walls, cpus = [], []
    for _ in range(updates):
        started, started_cpu = time.perf_counter(), time.process_time()
        update()
        walls.append(time.perf_counter() - started)
        cpus.append(time.process_time() - started_cpu)
    return {"preset": preset, "kind": kind, "steps_per_update": steps, "update_s": walls, "update_cpu_s": cpus,
            "step_us": min(walls) / steps * 1e6, "step_cpu_us": min(cpus) / steps * 1e6,
            "load_avg_1min": os.getloadavg()[0]}


def worker_main(args: argparse.Namespace) -> None:
    if args.code:
        sys.path.insert(0, args.code)  # the baseline's ppo_core, ahead of this checkout's
    quiet_single_thread()
    emit_result(measure(args.preset, args.kind, args.updates, args.seed))


def orchestrate(args: argparse.Namespace) -> None:
    info = machine_info()
    kinds = list(args.engines) + (["baseline"] if args.baseline else [])
    runs: dict[str, dict[str, list[dict[str, Any]]]] = {p: {k: [] for k in kinds} for p in args.presets}
    for repeat in range(args.repeats):
        for preset in args.presets:
            for kind in kinds:
                extra = ["--code", args.baseline] if kind == "baseline" else []
                worker_args = ["--preset", preset, "--kind", "fused" if kind == "baseline" else kind,
                               "--updates", str(args.updates), "--seed", str(args.seed), *extra]
                result = finish_worker(start_worker("bench.engines", worker_args), f"{preset} {kind}")
                runs[preset][kind].append(result)
                log(f"repeat {repeat + 1}/{args.repeats} {preset} {kind}: {result['step_us']:.0f} us per gradient "
                    f"step ({result['step_cpu_us']:.0f} us CPU), load {result['load_avg_1min']:.1f}")
    payload = {"command": args.command_line, "machine": info, "updates": args.updates, "repeats": args.repeats,
               "baseline": args.baseline, "runs": runs}
    path = save_results("engines", payload)
    print(markdown(payload))
    log(f"results: {path}")


def markdown(payload: dict[str, Any]) -> str:
    rows = ["| preset | kind | median us per gradient step | each repeat | median CPU us | vs fused, each round |"
            " load (1-min) |", "|---|---|---|---|---|---|---|"]
    for preset, kinds in payload["runs"].items():
        fused = kinds.get("fused") or []
        for kind, group in kinds.items():
            label = f"baseline ({payload['baseline']})" if kind == "baseline" else kind
            each = ", ".join(f"{r['step_us']:.0f}" for r in group)
            ratios = (", ".join(f"{r['step_us'] / f['step_us']:.2f}" for r, f in zip(group, fused, strict=False))
                      if fused else "-")
            loads = ", ".join(f"{r['load_avg_1min']:.1f}" for r in group)
            rows.append(f"| {preset} | {label} | {median([r['step_us'] for r in group]):.0f} | {each} | "
                        f"{median([r['step_cpu_us'] for r in group]):.0f} | {ratios} | {loads} |")
    return "\n".join(rows)


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="seed", help="comma list of presets whose networks to use")
    parser.add_argument("--engines", default="fused,autograd", help="comma list of engines (fused, autograd)")
    parser.add_argument("--baseline", help="a checkout of older code to measure beside (its own ppo_core)")
    parser.add_argument("--repeats", type=int, default=5, help="rounds (each kind in a fresh process)")
    parser.add_argument("--updates", type=int, default=3, help="timed updates per process (the best counts)")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--kind", help=argparse.SUPPRESS)
    parser.add_argument("--code", help=argparse.SUPPRESS)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    args.presets = [p.strip() for p in args.preset.split(",") if p.strip()]
    args.engines = [e.strip() for e in args.engines.split(",") if e.strip()]
    if not set(args.engines) <= set(KINDS) or not args.engines:
        parser.error(f"--engines must be a comma list of {', '.join(KINDS)}, got {args.engines!r}")
    if args.repeats < 1 or args.updates < 1:
        parser.error("--repeats and --updates must be >= 1")
    if args.baseline and not os.path.isdir(os.path.join(args.baseline, "ppo_core")):
        parser.error(f"--baseline {args.baseline!r} has no ppo_core folder")
    dispatch(args, argv, "bench.engines", worker_main, orchestrate)


if __name__ == "__main__":
    main()

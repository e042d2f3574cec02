"""Do two dashboard runs really train in parallel? One run alone, then two at once, through the run manager.

Each run is a worker process launched by ``RunManager`` exactly as the dashboard launches it (same config:
the notebook's ``seed`` preset on LunarLanderContinuous-v3, a fixed step budget). The throughput of each run
is its steady-state steps per second, from the store's metrics rows: steps between its first and last
update divided by the training wall time between them (process start-up and the first update's warm-up
excluded). With one core per worker, each of the two runs should keep >= 0.8 of the solo throughput.

The machine may be shared, so it also reports each worker's CPU share (CPU seconds per wall second) and
which rounds were undisturbed (every worker had >= 0.9 of a core): only those measure our parallelism.

    python -m bench.two_runs                  # 10 updates (40,960 steps) per run
    python -m bench.two_runs --steps 81920 --repeats 2
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

if __package__ in (None, ""):  # run as a file: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from ppo_core.common.records import ACTIVE_STATUSES
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.presets import get_preset
from ppo_core.envs.factory import check_config
from ppo_core.runs.manager import RunManager
from ppo_core.store.run_store import RunStore

TARGET_RATIO = 0.8
UNDISTURBED_SHARE = 0.9  # CPU seconds per wall second a worker needs for its round to count as undisturbed


def steady_sps(store: RunStore, run_id: int) -> float:
    """Steps per second between the first and the last update of a run (the first one includes warm-up)."""
    rows = store.metrics(run_id)
    if len(rows) < 2:
        raise RuntimeError(f"run {run_id} has {len(rows)} updates; give it a larger --steps")
    first, last = rows[0], rows[-1]
    return (last["global_step"] - first["global_step"]) / (last["wall_time"] - first["wall_time"])


def cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a live process (Linux), to tell "slow" from "starved by neighbours"."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except (OSError, IndexError):
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def run_batch(manager: RunManager, config: PPOConfig, names: list[str]) -> tuple[list[float], list[float]]:
    """Launch ``names`` at once with the same config, wait for all; return each run's steady SPS and CPU
    share: CPU seconds its worker used per wall second from its first update on (1.0 = a whole core).
    A share well below 1 means other processes took the core, not that the runs slowed each other."""
    ids = [manager.launch(config, name=name)[0] for name in names]
    first: dict[int, tuple[float, float]] = {}  # run -> (wall, cpu) at its first metrics row
    last: dict[int, tuple[float, float]] = {}  # run -> latest (wall, cpu) sample while it ran
    while any(manager.store.get_run(i)["status"] in ACTIVE_STATUSES for i in ids):
        for run_id in ids:
            pid = manager.store.get_run(run_id)["pid"]
            used = cpu_seconds(pid) if pid and pid != os.getpid() else None
            if used is None:
                continue
            sample = (time.monotonic(), used)
            if run_id not in first and manager.store.metrics(run_id):
                first[run_id] = sample
            last[run_id] = sample
        time.sleep(0.2)
    shares = []
    for run_id in ids:
        run = manager.store.get_run(run_id)
        if run["status"] != "completed":
            raise RuntimeError(f"run {run['name']} ended {run['status']}: {run['message']}")
        (w0, c0), (w1, c1) = first.get(run_id, (0.0, 0.0)), last.get(run_id, (0.0, 0.0))
        shares.append((c1 - c0) / (w1 - w0) if w1 > w0 else float("nan"))
    return [steady_sps(manager.store, run_id) for run_id in ids], shares


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--preset", default="seed", help="preset to train (default: seed, the notebook's)")
    parser.add_argument("--steps", type=int, default=40_960, help="env steps per run (default 40960)")
    parser.add_argument("--repeats", type=int, default=1, help="solo + pair rounds (median reported)")
    parser.add_argument("--executor", default="process", choices=("process", "thread"))
    parser.add_argument("--json", action="store_true", help="also print the result as one JSON line")
    args = parser.parse_args(argv)

    config = get_preset(args.preset).replace(total_timesteps=args.steps, target_return=None)
    check_config(config)
    load_before = os.getloadavg()[0]
    solo: list[float] = []
    pairs: list[list[float]] = []
    solo_shares: list[float] = []
    shares: list[float] = []
    started = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="ppo-lab-two-runs-") as home:
        manager = RunManager(Path(home), max_concurrent=2, executor=args.executor)
        try:
            for round_ in range(args.repeats):
                sps, share = run_batch(manager, config, [f"solo-{round_}"])
                solo += sps
                solo_shares += share
                print(f"round {round_ + 1}: solo {sps[0]:,.0f} SPS (cpu share {share[0]:.2f})", file=sys.stderr,
                      flush=True)
                sps, share = run_batch(manager, config, [f"pair-{round_}-a", f"pair-{round_}-b"])
                pairs.append(sps)
                shares += share
                print(f"round {round_ + 1}: pair {sps[0]:,.0f} + {sps[1]:,.0f} SPS (cpu share {share[0]:.2f}, "
                      f"{share[1]:.2f})", file=sys.stderr, flush=True)
        finally:
            manager.shutdown()
    solo_sps = statistics.median(solo)
    pair_a = statistics.median(p[0] for p in pairs)
    pair_b = statistics.median(p[1] for p in pairs)
    ratios = [pair_a / solo_sps, pair_b / solo_sps]
    ok = all(r >= TARGET_RATIO for r in ratios)
    # Diagnostic, not the target: throughput per CPU-second, pair vs solo. Near 1.0 means the two runs do
    # not slow each other down per unit of CPU (no shared lock, no shared GIL); the wall-clock ratio then
    # only drops when neighbours take CPU away.
    solo_per_cpu = statistics.median(sps / share for sps, share in zip(solo, solo_shares, strict=True))
    pair_flat = [sps for pair in pairs for sps in pair]
    pair_per_cpu = statistics.median(sps / share for sps, share in zip(pair_flat, shares, strict=True))
    per_cpu_ratio = pair_per_cpu / solo_per_cpu
    result: dict[str, Any] = {
        "preset": args.preset, "env_id": config.env_id, "steps_per_run": args.steps, "repeats": args.repeats,
        "executor": args.executor, "solo_sps": round(solo_sps, 1), "pair_sps": [round(pair_a, 1), round(pair_b, 1)],
        "ratio_vs_solo": [round(r, 3) for r in ratios], "target": TARGET_RATIO, "pass": ok,
        "solo_cpu_share_median": round(statistics.median(solo_shares), 2),
        "pair_cpu_share_median": round(statistics.median(shares), 2),
        "sps_per_cpu_second_ratio": round(per_cpu_ratio, 3), "cpu_count": os.cpu_count(),
        "load_avg_before": round(load_before, 2),
        "load_avg_after": round(os.getloadavg()[0], 2), "seconds": round(time.monotonic() - started, 1),
    }
    print(f"two runs at once vs one alone ({args.preset} preset, {config.env_id}, {args.steps:,} steps per run, "
          f"{args.executor} executor, {args.repeats} round(s), {os.cpu_count()} CPUs)")
    print(f"  solo run          {solo_sps:10,.0f} SPS")
    for label, sps, ratio in (("pair run a", pair_a, ratios[0]), ("pair run b", pair_b, ratios[1])):
        print(f"  {label}        {sps:10,.0f} SPS   ratio {ratio:.2f}")
    print(f"  target >= {TARGET_RATIO} each: {'PASS' if ok else 'FAIL'}")
    print(f"  CPU share of the workers (CPU s / wall s, 1.0 = a whole core): solo "
          f"{result['solo_cpu_share_median']:.2f}, pair {result['pair_cpu_share_median']:.2f}; load average "
          f"{load_before:.1f} before, {result['load_avg_after']:.1f} after")
    print(f"  diagnostic: SPS per CPU-second, pair vs solo: {per_cpu_ratio:.2f} (near 1 = the runs do not slow "
          "each other; a low wall-clock ratio with this near 1 means neighbours took the CPU)")
    # On a shared machine a round only says something about our runs if nothing else took their cores.
    rounds = [{"solo_sps": round(solo[i], 1), "pair_sps": [round(x, 1) for x in pairs[i]],
               "ratios": [round(x / solo[i], 3) for x in pairs[i]],
               "cpu_shares": [round(solo_shares[i], 2), *(round(x, 2) for x in shares[2 * i:2 * i + 2])]}
              for i in range(args.repeats)]
    undisturbed = [r for r in rounds if min(r["cpu_shares"]) >= UNDISTURBED_SHARE]
    result["rounds"] = rounds
    result["undisturbed_rounds"] = len(undisturbed)
    print(f"  undisturbed rounds (every worker had >= {UNDISTURBED_SHARE} of a core): {len(undisturbed)} of "
          f"{len(rounds)}" + "".join(f"; ratios {r['ratios'][0]:.2f}, {r['ratios'][1]:.2f} (solo "
                                      f"{r['solo_sps']:,.0f} SPS)" for r in undisturbed))
    if args.json:
        print(json.dumps(result))
    return 0 if ok else 1


if __name__ == "__main__":
    raise SystemExit(main())

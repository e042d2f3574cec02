"""What writing TensorBoard event files costs a run: the same CLI training with ``tensorboard`` on vs off.

A: ``python -m ppo_core train --preset fast --total-timesteps N --set tensorboard=true`` (the default),
B: the same with ``tensorboard=false``. Each run is a fresh process (one temporary lab home); rounds go
A B, B A, A B, ... so a trend in the machine's load cancels; throughput is each run's steady-state steps per
second from the store (first update excluded, as in bench/two_runs.py), and next to it the CPU seconds the
process spent per 1,000 steps over the same updates (steadier than wall time when other work shares the
cores). The verdict is median(A) / median(B) of the steps per second, target >= 0.98 (no measurable cost).
Then the same number of rounds with A and B trained side by side (started together, one core each), whose
per-round ratio does not move with the machine's load: both runs see the same neighbours at the same time.

Then the same deterministic training in this process, on and off alternately: CPU ms per update of the whole
process and of the training thread (``time.process_time`` / ``time.thread_time``, updates 2..n). And the sink
alone: the time the training thread spends in ``TensorBoardSink.on_update`` + ``on_episodes`` per update
(what the loop waits for), and the CPU the whole process spends per update with
the writer thread's protobuf building, CRCs and writes included (``time.process_time``), for a fast-preset
sized update (its 13 scalars and 8 finished episodes).

    python -m bench.tensorboard_cost                          # fast preset, 40 updates per run, 3 rounds
    python -m bench.tensorboard_cost --steps 163840 --repeats 4
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import statistics
import sys
import tempfile
import time
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import log, machine_info, quiet_single_thread, save_results
from bench.dashboard_sps import train_cli
from bench.two_runs import cpu_seconds, steady_sps
from ppo_core.common.records import BaseSink, EpisodeRecord, TrainResult, UpdateRecord
from ppo_core.sharing.tensorboard_sink import TB_DIR, TensorBoardSink
from ppo_core.store.run_store import RunStore

TARGET_RATIO = 0.98


def train_once(home: Path, name: str, preset: str, steps: int, tensorboard: bool) -> tuple[float, float]:
    """One CLI run in a fresh process: its steady-state steps per second (from the store) and CPU seconds per
    1,000 steps (the process's user + system time between its first and last update, sampled from /proc when
    each metrics row appears; less sensitive than wall time to other processes on a shared machine)."""
    proc = train_cli(home, name, preset, steps, (f"tensorboard={'true' if tensorboard else 'false'}",))
    store = RunStore(home)
    samples: list[tuple[float, int]] = []  # (process CPU seconds, global_step of the newest metrics row)
    rows = 0
    try:
        while proc.poll() is None:
            run = store.find_run(name)
            metrics = store.metrics(run["id"], since_step=samples[-1][1] if samples else -1) if run else []
            cpu = cpu_seconds(proc.pid)
            if metrics and cpu is not None:
                rows += len(metrics)
                samples.append((cpu, metrics[-1]["global_step"]))
            time.sleep(0.05)
        _, err = proc.communicate()
        if proc.returncode != 0:
            raise RuntimeError(f"{name} exited with {proc.returncode}: {err[-2000:]}")
        if (home / name / TB_DIR).exists() != tensorboard:
            raise RuntimeError(f"{name}: tb/ {'missing' if tensorboard else 'written although off'}")
        sps = steady_sps(store, store.find_run(name)["id"])
    finally:
        store.close()
    (cpu_a, step_a), (cpu_b, step_b) = samples[0], samples[-1]
    return sps, (cpu_b - cpu_a) / (step_b - step_a) * 1000


def sink_cost(updates: int = 2000, episodes_per_update: int = 8) -> dict[str, float]:
    """Microseconds per update the training thread spends in the sink, and process CPU per update."""
    record = UpdateRecord(update=1, global_step=2048, wall_time=1.0, policy_loss=-0.01, value_loss=0.5,
                          entropy=2.1, approx_kl=0.01, clip_fraction=0.1, explained_variance=0.8,
                          learning_rate=3e-4, action_std=0.6, sps=8000.0, mean_return_100=-120.0, epochs_done=10,
                          extra={"rollout_seconds": 0.15, "update_seconds": 0.1})
    with tempfile.TemporaryDirectory(prefix="tb-cost-") as folder:
        sink = TensorBoardSink()
        sink.on_start({"env_id": "LunarLanderContinuous-v3", "learning_rate": 3e-4}, Path(folder), 0)
        in_sink = 0.0
        cpu_before = time.process_time()
        for i in range(updates):
            step = 2048 * (i + 1)
            episodes = [EpisodeRecord(i * episodes_per_update + k, step, 1.0, -100.0 + k, 300)
                        for k in range(episodes_per_update)]
            record = dataclasses.replace(record, update=i + 1, global_step=step)
            started = time.perf_counter()
            sink.on_episodes(episodes)
            sink.on_update(record)
            in_sink += time.perf_counter() - started
        sink.on_end(TrainResult("completed", "", 2048 * updates, -100.0, None, Path(folder)))  # drains the queue
        cpu = time.process_time() - cpu_before
        size = sum(p.stat().st_size for p in (Path(folder) / TB_DIR).iterdir())
    return {"training_thread_us_per_update": in_sink / updates * 1e6,
            "process_cpu_us_per_update": cpu / updates * 1e6, "bytes_per_update": size / updates}


class _Clock(BaseSink):
    """Process CPU (all threads) and the training thread's own CPU at each update's report."""

    def __init__(self) -> None:
        self.marks: list[tuple[float, float]] = []

    def on_update(self, record: UpdateRecord) -> None:
        self.marks.append((time.process_time(), time.thread_time()))


def in_process(preset: str, steps: int, tensorboard: bool) -> tuple[float, float]:
    """The same deterministic training (same seed, same work) in this process: CPU ms per update of the
    process and of the training thread, updates 2..n. The difference on - off is the sink's whole cost."""
    from ppo_core.config.presets import get_preset
    from ppo_core.training.trainer import Trainer

    cfg = get_preset(preset).replace(target_return=None, tensorboard=tensorboard)
    per_update = cfg.num_envs * cfg.num_steps
    cfg = cfg.replace(total_timesteps=max(3, steps // per_update) * per_update)
    clock = _Clock()
    with tempfile.TemporaryDirectory(prefix="tb-cost-run-") as folder:
        Trainer(cfg, Path(folder) / "run", sinks=[TensorBoardSink(), clock] if tensorboard else [clock]).run()
    (process_a, thread_a), (process_b, thread_b) = clock.marks[1], clock.marks[-1]
    n = len(clock.marks) - 2
    return (process_b - process_a) / n * 1e3, (thread_b - thread_a) / n * 1e3


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="fast")
    parser.add_argument("--steps", type=int, default=81_920, help="env steps per run (fast: 40 updates)")
    parser.add_argument("--repeats", type=int, default=3, help="A B rounds")
    args = parser.parse_args()
    on, off, cpu_on, cpu_off = [], [], [], []
    with tempfile.TemporaryDirectory(prefix="tb-cost-home-") as home_text:
        home = Path(home_text)
        for round_ in range(args.repeats):
            order = (True, False) if round_ % 2 == 0 else (False, True)  # A B, B A, ...: a load trend cancels
            for tensorboard in order:
                label = "on" if tensorboard else "off"
                sps, cpu = train_once(home, f"r{round_}-{label}", args.preset, args.steps, tensorboard)
                (on if tensorboard else off).append(sps)
                (cpu_on if tensorboard else cpu_off).append(cpu)
                log(f"round {round_ + 1}: tensorboard {label}: {sps:,.0f} steps/s, {cpu:.3f} CPU s per 1k steps, "
                    f"load {os.getloadavg()[0]:.1f}")
    ratio = statistics.median(on) / statistics.median(off)
    paired = []  # on / off of two runs trained side by side (one core each): both see the same neighbours
    with tempfile.TemporaryDirectory(prefix="tb-cost-home-") as home_text, ThreadPoolExecutor(2) as pool:
        home = Path(home_text)
        for round_ in range(args.repeats):
            futures = {tb: pool.submit(train_once, home, f"p{round_}-{'on' if tb else 'off'}", args.preset,
                                       args.steps, tb) for tb in ((True, False) if round_ % 2 == 0 else (False, True))}
            (sps_on, _), (sps_off, _) = futures[True].result(), futures[False].result()
            paired.append(sps_on / sps_off)
            log(f"side by side {round_ + 1}: on {sps_on:,.0f}, off {sps_off:,.0f} steps/s: {paired[-1]:.3f}, "
                f"load {os.getloadavg()[0]:.1f}")
    quiet_single_thread()
    inproc: dict[bool, list[tuple[float, float]]] = {True: [], False: []}
    for round_ in range(args.repeats):
        for tensorboard in ((True, False) if round_ % 2 == 0 else (False, True)):
            inproc[tensorboard].append(in_process(args.preset, args.steps, tensorboard))
            log(f"in-process round {round_ + 1}: tensorboard {'on' if tensorboard else 'off'}: "
                f"{inproc[tensorboard][-1][0]:.1f} ms CPU per update ({inproc[tensorboard][-1][1]:.1f} on the "
                "training thread)")
    cpu_update = {tb: statistics.median(x[0] for x in rows) for tb, rows in inproc.items()}
    thread_update = {tb: statistics.median(x[1] for x in rows) for tb, rows in inproc.items()}
    cpu_ratio = statistics.median(cpu_on) / statistics.median(cpu_off)
    micro = sink_cost()
    result = {"command": "python -m bench.tensorboard_cost " + " ".join(sys.argv[1:]), "preset": args.preset,
              "steps": args.steps, "sps_tensorboard_on": on, "sps_tensorboard_off": off, "ratio_of_medians": ratio,
              "cpu_s_per_1k_steps_on": cpu_on, "cpu_s_per_1k_steps_off": cpu_off, "cpu_ratio": cpu_ratio,
              "side_by_side_ratios": paired,
              "target": TARGET_RATIO, "sink": micro,
              "in_process_ms_per_update": {"on": inproc[True], "off": inproc[False]}, "machine": machine_info()}
    path = save_results("tensorboard_cost", result)
    print(f"tensorboard on : {', '.join(f'{r:,.0f}' for r in on)} steps/s (median {statistics.median(on):,.0f})")
    print(f"tensorboard off: {', '.join(f'{r:,.0f}' for r in off)} steps/s (median {statistics.median(off):,.0f})")
    print(f"ratio of medians on/off: {ratio:.3f} (target >= {TARGET_RATIO}) -> "
          f"{'met' if ratio >= TARGET_RATIO else 'NOT met'}")
    print(f"side by side, on/off per round: {', '.join(f'{r:.3f}' for r in paired)} "
          f"(median {statistics.median(paired):.3f})")
    print(f"CPU seconds per 1k steps on/off: {statistics.median(cpu_on):.3f} / {statistics.median(cpu_off):.3f} "
          f"= {cpu_ratio:.3f}")
    print(f"in-process, same training: CPU ms per update on/off {cpu_update[True]:.1f} / {cpu_update[False]:.1f} "
          f"(training thread {thread_update[True]:.1f} / {thread_update[False]:.1f})")
    print(f"sink per update: {micro['training_thread_us_per_update']:.0f} us on the training thread, "
          f"{micro['process_cpu_us_per_update']:.0f} us of CPU with the writer thread, "
          f"{micro['bytes_per_update']:.0f} bytes; results in {path}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

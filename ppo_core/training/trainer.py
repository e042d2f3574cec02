"""The PPO training loop: rollouts, updates, checkpoints, reporting to sinks, obeying a control.

Speed notes (docs/benchmarks-archive.md §1 and §12 have the measurements):
- ``torch.set_num_threads(1)``: intra-op threads only add synchronisation to matrices this small, and
  several runs share the cores.
- the update's gradients come from the engine the config picks (ppo_core.algorithm.engines: the hand-derived
  ``fused`` one wherever it can run the networks); denormal floats are flushed during updates (ppo.py).
- rollout inference in ``torch.inference_mode`` with the trainer's own generator; per vector step only the
  actor's forward and the sampling run, log-probs and values come from one batched pass per rollout
  (buffer.RolloutBuffer.evaluate); observations reach torch through ``torch.from_numpy`` and land in
  preallocated buffers (buffer.py).
- per-env bookkeeping (episode returns/lengths) is numpy over the vector, no per-env Python loop.
- envs.SameStepVectorEnv (Gymnasium's SAME_STEP autoreset without SyncVectorEnv's generality) and no
  passive env checker (envs.py).

The engine that runs is reported at the start of every session (an ``engine`` event, data ``{"engine",
"requested", "reason"}``), saved in checkpoints (key ``engine``) and named at the end of the result's message.

After each update, in this order: the UpdateRecord is reported; the health watchdog judges it (health.py:
signals become ``health`` events, a fatal one ends the run ``diverged`` keeping final.pt); a periodic
evaluation runs when ``eval_every`` steps were crossed (reported with ``on_evaluation`` before any decision,
its time kept out of ``wall_time`` and summed in ``eval_seconds``); latest/best and the checkpoint history
(``checkpoint_history_every``) are written; then the stop rules are checked. ``sps`` is this update's steps
over the wall time since the previous record (start-up reported once as ``extra["startup_seconds"]``).

Randomness: network init uses torch's generator seeded with ``seed`` inside ``fork_rng`` (the caller's
global RNG is left alone); action sampling, minibatch shuffling and env reset seeds each come from a
generator the trainer owns and saves in checkpoints, so runs are repeatable and resumes continue them.
"""

from __future__ import annotations

import copy
import dataclasses
import re
import time
import warnings
from collections import deque
from collections.abc import Sequence
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import torch

from ppo_core.algorithm.buffer import RolloutBatch, RolloutBuffer
from ppo_core.algorithm.engines import make_engine
from ppo_core.algorithm.health import HealthMonitor, HealthSignal
from ppo_core.algorithm.loss import LossSettings
from ppo_core.algorithm.networks import GSDEActor, build_optimizer, num_parameters
from ppo_core.algorithm.normalization import ObsNormalizer, ReturnScaler, ValueNormalizer
from ppo_core.algorithm.ppo import UpdateResult, kl_adaptive_lr, minibatch_orders, ppo_update, update_part
from ppo_core.algorithm.recurrent import build_any_networks
from ppo_core.algorithm.rollout import RolloutShard, draw_noise, hold_noise
from ppo_core.algorithm.sequences import RolloutMemory, SequenceBatch, evaluate_sequences
from ppo_core.common.paths import lab_home
from ppo_core.common.paths import run_dir as named_run_dir
from ppo_core.common.records import (
    CheckpointKind,
    Control,
    EpisodeRecord,
    EvaluationRecord,
    NullControl,
    RunStatus,
    Sink,
    TrainResult,
    UpdateRecord,
)
from ppo_core.config.env_aliases import current_env_id, resolve_env_id
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import LIVE_FIELDS, ConfigError
from ppo_core.envs.factory import check_config
from ppo_core.sharing.policy import Policy
from ppo_core.sharing.results import (
    evaluation_sentence,
    seeds_text,
    training_reset_seed,
)
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.training.checkpointing import (
    RunCheckpoints,
    parameters_sha256,
)
from ppo_core.training.engine_choice import engine_for
from ppo_core.training.evaluations import RunEvaluations
from ppo_core.training.parallel import SecondWorker
from ppo_core.training.weight_loads import WeightLoads


class Trainer(RunCheckpoints, WeightLoads):
    """One PPO run. Build it, call :meth:`run` once; :meth:`policy` snapshots the current policy."""

    def __init__(self, config: PPOConfig, run_dir: Path | str | None, *, sinks: Sequence[Sink] = (),
                 control: Control | None = None, resume_from: Path | str | None = None) -> None:
        torch.set_num_threads(1)
        self.spec = check_config(config)
        self.config = config
        self.env_id, self.alias_note = resolve_env_id(config.env_id)
        self.run_dir = Path(run_dir) if run_dir is not None else named_run_dir(lab_home(), _auto_name(config))
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.sinks = list(sinks)
        self.control: Control = control if control is not None else NullControl()

        cfg = self.config
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(cfg.seed)
            self.actor, self.critic = build_any_networks(self.spec, cfg)
        self.optimizer = build_optimizer(self.actor, self.critic, cfg)
        self.engine_choice = engine_for(cfg, self.actor, self.critic)
        self.engine = make_engine(self.engine_choice.name, self.actor, self.critic, self.optimizer)
        self.action_generator = torch.Generator().manual_seed(cfg.seed)
        # Separate from action sampling so that an update's minibatch order depends only on the checkpoint,
        # not on how many actions were sampled since (what makes the resume test exact).
        self.shuffle_generator = torch.Generator().manual_seed(cfg.seed + 1)
        self.np_rng = np.random.default_rng(cfg.seed)  # env reset seeds after a resume
        self.obs_normalizer = ObsNormalizer(self.spec.obs_dim, cfg.obs_clip) if cfg.norm_obs else None
        self.return_scaler = (ReturnScaler(cfg.num_envs, cfg.gamma, cfg.reward_clip)
                              if cfg.reward_mode == "scale_returns" else None)
        self.value_normalizer = ValueNormalizer() if cfg.normalize_value else None
        self._sde = isinstance(self.actor, GSDEActor)  # its noise: an exploration matrix per env, held for steps
        self.buffer = RolloutBuffer(cfg.num_steps, cfg.num_envs, self.spec.obs_dim, self.spec.action_columns,
                                    self.spec.discrete, self.actor.noise_dim if self._sde else self.spec.noise_dim,
                                    self.spec.obs_shape)
        self.settings = LossSettings.from_config(cfg)
        self.base_learning_rate = cfg.learning_rate
        self.adaptive_lr = cfg.learning_rate  # lr_schedule='kl_adaptive': moved after each update, checkpointed

        self.global_step = 0
        self.update = 0  # updates completed
        self.episodes = 0  # episodes finished
        self.best_mean_return: float | None = None
        self.recent_returns: deque[float] = deque(maxlen=100)
        # How many of recent_returns another run played (a fork's parent, a PBT donor): while any are left, the
        # 100-episode mean is reported (for ranking) but is not this run's best (it showed the donor's).
        self.borrowed_returns = 0
        self.resumed_from_step = 0
        self._wall_offset = 0.0  # wall time of earlier sessions of this run (evaluations excluded)
        self._session_start = time.perf_counter()
        self._startup_seconds: float | None = None  # open_envs of this session, reported on its first record
        self._last_record_wall = 0.0  # wall_time() of the previous UpdateRecord: sps counts from there
        self.health = HealthMonitor(self.config)
        # The periodic and standard evaluations, their clock and the checkpoint they choose (evaluations.py).
        self.evaluations = RunEvaluations(lambda: self.config, self.env_id, self.run_dir, self._emit, self._event)
        self._latest_update: int | None = None  # the update latest.pt was written at in this session
        # Envs [0, own) are stepped here; with workers=2 the rest by a second process (parallel.py).
        own = cfg.num_envs if cfg.workers == 1 else cfg.num_envs // 2
        self._shard = RolloutShard(cfg, self.spec, self.buffer, self.actor, self.critic, 0, own,
                                   obs_normalizer=self.obs_normalizer, return_scaler=self.return_scaler)
        self._second: SecondWorker | None = None
        # A recurrent policy's per-env state, carried across steps and rollouts, fresh with every episode.
        self._memory = (RolloutMemory(self.actor, self.critic, cfg.num_steps, cfg.num_envs)
                        if cfg.recurrent != "none" else None)
        self._shard.memory = self._memory
        self._ep_returns = np.zeros(cfg.num_envs, dtype=np.float64)
        self._ep_lengths = np.zeros(cfg.num_envs, dtype=np.int64)
        if resume_from is not None:
            self._restore(load_checkpoint(resume_from))
            if not Path(resume_from).resolve().is_relative_to(self.run_dir.resolve()):  # a fork, not a resume
                self.borrowed_returns = len(self.recent_returns)
                self.best_mean_return = None  # the parent's best is the parent's
                self.evaluations.selection = None

    # ------------------------------------------------------------------ the loop
    def run(self) -> TrainResult:
        """Train until total_timesteps, target_return, a stop request or divergence."""
        cfg = self.config
        self._session_start = time.perf_counter()
        self.evaluations.session_seconds = 0.0
        self._emit("on_start", cfg.to_dict(), self.run_dir, self.resumed_from_step)
        if self.alias_note:
            warnings.warn(self.alias_note, stacklevel=2)
            self._event("note", self.alias_note)
        choice = self.engine_choice
        self._event("engine", f"engine: {choice.describe()}",
                    {"engine": choice.name, "requested": choice.requested, "reason": choice.reason})
        cfg.save(self.run_dir / "config.json")
        try:
            opening = time.perf_counter()
            self.open_envs()
            self._startup_seconds = time.perf_counter() - opening
            self._last_record_wall = self.wall_time()  # start-up is reported apart, not in the first sps
            while self.update < cfg.num_updates:
                self._take_load()  # an update boundary: the next rollout and update use whatever it loaded
                started, steps_before = time.perf_counter(), self.global_step
                batch = self.collect_rollout()
                if batch is None:
                    return self._end("stopped", f"stopped on request at step {self.global_step}")
                rollout_seconds = time.perf_counter() - started
                if not (torch.isfinite(self.buffer.rewards).all() and torch.isfinite(self.buffer.obs).all()):
                    return self._diverged("the environment returned NaN/inf observations or rewards in this rollout")
                self._apply_live_changes(self.control.take_changes())
                learning_rate = self.current_learning_rate()
                stats = self.apply_update(batch)
                if stats.problem:
                    return self._diverged(stats.problem)
                seconds = time.perf_counter() - started
                mean100 = self.mean_return_100()
                record = self._update_record(stats, learning_rate, self.global_step - steps_before,
                                             rollout_seconds, seconds)
                self._emit("on_update", record)
                fatal = self._check_health(record)
                if fatal is not None:
                    return self._health_diverged(fatal)
                # Reports first, decisions after: an evaluation is emitted before anything that may use it
                # (self.evaluations.last is there for a stop rule on the evaluated score).
                if _crossed(steps_before, self.global_step, cfg.eval_every):
                    self.evaluate_now()
                    if cfg.stop_when_solved and self.evaluations.solved_on_standard(self.policy, self.global_step,
                                                                                    self._second):
                        return self._solved()
                self._checkpoint_after_update(mean100)
                if _crossed(steps_before, self.global_step, cfg.checkpoint_history_every):
                    self.save_history()
                if cfg.target_return is not None and mean100 is not None and mean100 >= cfg.target_return:
                    return self._end("completed", f"reached target_return {cfg.target_return:g}: mean return "
                                                  f"of the last {len(self.recent_returns)} episodes is {mean100:.2f}")
            return self._end("completed", f"trained {self.global_step} steps ({self.update} updates)")
        finally:
            self.close_envs()

    def open_envs(self) -> None:
        """Create and reset the envs (first session: seed = cfg.seed; after a resume: a fresh seed); with
        workers=2 start the second process, which resets its share of them."""
        if self._shard.is_open:
            return
        reset_seed = self.config.seed if self.update == 0 else int(self.np_rng.integers(2**31 - 1))
        reset_seed = training_reset_seed(reset_seed, self.config.num_envs)  # never the standard evaluation's
        if self.config.workers > 1:
            self._second = SecondWorker(self.config, self.spec, self.buffer, self.optimizer,
                                        num_parameters(self.actor), self._shard.count, reset_seed,
                                        self.obs_normalizer, self.return_scaler)
            self._shard.lockstep = self._second.lockstep
        self._shard.open(reset_seed)
        if self._second is not None:
            self._second.wait_ready()
        self._ep_returns[:] = 0.0
        self._ep_lengths[:] = 0

    def close_envs(self) -> None:
        self._shard.close()
        self._shard.lockstep = None
        if self._second is not None:
            self._second.close()
            self._second = None

    def collect_rollout(self) -> RolloutBatch | None:
        """Step the envs num_steps times; None if a stop was requested (polled before every vector step).

        A stopped rollout is dropped whole: the run's steps, episodes and checkpoint stay those of its last
        update (a resume starts fresh episodes anyway, the envs' physics cannot be saved).
        """
        cfg, second = self.config, self._second
        assert self._shard.is_open, "call open_envs() first"
        draw_noise(self.buffer, self.action_generator, self.spec.gumbel_noise)
        if self._sde:
            hold_noise(self.buffer.noise, cfg.sde_sample_freq)
        if second is not None:
            second.begin_collect()
        complete = self._shard.collect(self.control.stop_requested)
        if second is not None:
            complete = second.end_collect(stop=not complete) and complete
        if not complete:
            return None
        if self._memory is not None:
            evaluate_sequences(self.buffer, self._memory)
        elif second is None:
            self.buffer.evaluate(self.actor, self.critic)
        else:
            second.begin_values()
            self.buffer.evaluate(self.actor, None)
            second.end_values()
        self._record_episodes()
        batch = self.buffer.batch(gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                                  standardize=cfg.reward_mode == "standardize_rollout")
        if self.value_normalizer is not None:  # the update trains the critic on these targets, standardised
            self.value_normalizer.update(batch.returns, self.critic)
        return batch if self._memory is None else SequenceBatch.of(batch, self._memory)

    def apply_update(self, batch: RolloutBatch) -> UpdateResult:
        """One PPO update on ``batch`` at the current learning rate; counts it unless it diverged."""
        self.optimizer.lr = self.current_learning_rate()
        if self._second is None:
            stats = ppo_update(self.engine, batch, self.settings, self.shuffle_generator)
        else:
            stats = self._split_update(batch, self._second)
        if stats.problem is None:
            self.update += 1
            if self.config.lr_schedule == "kl_adaptive":
                self.adaptive_lr = kl_adaptive_lr(self.adaptive_lr, stats.approx_kl, self.config.kl_threshold,
                                                  self.base_learning_rate)
        return stats

    def _split_update(self, batch: RolloutBatch, second: SecondWorker) -> UpdateResult:
        """ppo_update with the critic's gradient steps in the second process (parallel.py says why)."""
        orders = minibatch_orders(batch.size, self.settings.update_epochs, self.shuffle_generator)
        second.begin_update(self.settings, self.optimizer, orders)
        actor_part = self.optimizer.part(0, num_parameters(self.actor))
        engine = make_engine(self.engine_choice.name, self.actor, None, actor_part)
        try:
            stats = update_part(engine, batch, self.settings, orders, second.partner)
        finally:
            critic = second.end_update()
        self.optimizer.steps = actor_part.steps
        return dataclasses.replace(stats, value_loss=critic.value_loss, problem=stats.problem or critic.problem)

    def _update_record(self, stats: UpdateResult, learning_rate: float, steps: int, rollout_seconds: float,
                       seconds: float) -> UpdateRecord:
        """The update's diagnostics. ``sps`` is honest throughput: this update's steps over the training wall
        time since the previous record (sinks, checkpoint saves and polling included; evaluations and the
        session's start-up excluded, the latter reported once as ``startup_seconds``)."""
        wall = self.wall_time()
        elapsed, self._last_record_wall = wall - self._last_record_wall, wall
        extra = {"rollout_seconds": rollout_seconds, "update_seconds": seconds - rollout_seconds,
                 "eval_seconds": self.eval_seconds}
        if self._startup_seconds is not None:
            extra["startup_seconds"], self._startup_seconds = self._startup_seconds, None
        if self.borrowed_returns:  # the store does not raise the run's best on a window that is not its own
            extra["borrowed_returns"] = self.borrowed_returns
        return UpdateRecord(
            **stats.measured(), update=self.update, global_step=self.global_step, wall_time=wall,
            learning_rate=learning_rate, action_std=self.actor.action_std(), sps=steps / max(elapsed, 1e-9),
            mean_return_100=self.mean_return_100(), extra=extra)

    # ------------------------------------------------------------------ health and evaluation
    def _check_health(self, record: UpdateRecord) -> HealthSignal | None:
        """Report each health signal that started at this update; return the first fatal one."""
        started = self.health.observe(record, self.recent_returns, self.episodes)
        for signal in started:
            kind = "fatal" if signal.fatal else "warning"
            self._event("health", f"{kind} at update {signal.update}: {signal.describe()}", signal.data())
        return next((s for s in started if s.fatal), None)

    # ------------------------------------------------------------------ rollout helpers
    def _record_episodes(self) -> None:
        """Count the rollout's steps and report its finished episodes, step by step in env order (so the
        records do not depend on which process stepped which env), stamped with the step's wall time."""
        num_envs, start_step = self.config.num_envs, self.global_step
        rewards, dones = self.buffer.raw_rewards.numpy(), self.buffer.dones.numpy() > 0.5
        offset = self._wall_offset - self._session_start - self.evaluations.session_seconds
        for t in range(self.config.num_steps):
            self._ep_returns += rewards[t]
            self._ep_lengths += 1
            self.global_step = start_step + (t + 1) * num_envs
            if not dones[t].any():
                continue
            now = offset + float(self._shard.step_clock[t])
            records = []
            for i in np.flatnonzero(dones[t]):  # loops over finished episodes only (rare), not over envs
                ret = float(self._ep_returns[i])
                records.append(EpisodeRecord(self.episodes, self.global_step, now, ret, int(self._ep_lengths[i])))
                if self.borrowed_returns and len(self.recent_returns) == self.recent_returns.maxlen:
                    self.borrowed_returns -= 1  # the oldest, a borrowed one, drops out
                self.recent_returns.append(ret)
                self.episodes += 1
            self._ep_returns[dones[t]] = 0.0
            self._ep_lengths[dones[t]] = 0
            self._emit("on_episodes", records)

    # ------------------------------------------------------------------ schedule and live changes
    def current_learning_rate(self) -> float:
        """The learning rate of the next update under lr_schedule: the base, the base linearly annealed to 0, or
        where the KL-adaptive schedule has moved it."""
        schedule = self.config.lr_schedule
        if schedule == "kl_adaptive":
            return self.adaptive_lr
        if schedule == "linear":
            return self.base_learning_rate * max(0.0, 1.0 - self.update / self.config.num_updates)
        return self.base_learning_rate

    def _apply_live_changes(self, changes: dict[str, float | None]) -> None:
        if not changes:
            return
        accepted: dict[str, float | None] = {}
        for name, value in changes.items():
            try:
                if name not in LIVE_FIELDS:
                    raise ConfigError(name, value, "not changeable during a run; live fields: "
                                                   + ", ".join(LIVE_FIELDS))
                candidate = self.config.replace(**{name: value}).validate()
            except ConfigError as exc:
                self._event("hparam_rejected", str(exc), {"field": name, "value": value})
                continue
            accepted[name] = getattr(candidate, name)
            self.config = candidate
        if not accepted:
            return
        self.settings = LossSettings.from_config(self.config)
        if "learning_rate" in accepted:  # a live learning rate replaces the schedule's base (and where it is now)
            self.base_learning_rate = self.adaptive_lr = self.config.learning_rate
        text = ", ".join(f"{k}={v!r}" for k, v in accepted.items())
        self._event("hparam_change", f"applied at update {self.update + 1}: {text}", {"changes": accepted})

    # ------------------------------------------------------------------ weight loads (PBT's in-process exploit)

    # ------------------------------------------------------------------ statistics
    def wall_time(self) -> float:
        """Seconds of training over all sessions of this run (periodic evaluations excluded)."""
        return self._wall_offset + (time.perf_counter() - self._session_start) - self.evaluations.session_seconds

    def evaluate_now(self, episodes: int | None = None, seed: int | None = None,
                     source: str = "training") -> EvaluationRecord:
        """Evaluate the current deterministic policy now (default: the periodic evaluation's episodes and seeds),
        reported and kept out of :meth:`wall_time` (evaluations.py)."""
        return self.evaluations.evaluate(self.policy(), self.global_step, self._second, episodes, seed, source)

    @property
    def eval_seconds(self) -> float:
        """Seconds spent in evaluations over all sessions of this run (not in wall_time)."""
        return self.evaluations.seconds

    @property
    def selection(self) -> dict[str, Any] | None:
        """deliver='best_eval': what best.pt was chosen by (its periodic evaluation), None before a choice."""
        return self.evaluations.selection

    def mean_return_100(self) -> float | None:
        """The notebook's rule: the mean of the last min(100, n) episode returns (None before the first)."""
        return float(np.mean(self.recent_returns)) if self.recent_returns else None

    def policy(self) -> Policy:
        """A snapshot of the current policy (copied weights, frozen observation statistics)."""
        normalizer = self.obs_normalizer.frozen_copy() if self.obs_normalizer is not None else None
        return Policy(copy.deepcopy(self.actor), copy.deepcopy(self.critic), self.spec, self.config, normalizer,
                      self.global_step, seed=self.config.seed)

    # ------------------------------------------------------------------ checkpoints

    # ------------------------------------------------------------------ endings and reporting
    def _end(self, status: RunStatus, message: str, *, also: Sequence[CheckpointKind] = ()) -> TrainResult:
        """Write latest.pt, final.pt (and ``also``) from one payload, so they are the same bytes, and keep the
        evaluation of exactly these weights (if one was just made) as final.pt's."""
        # deliver='best_eval' before its first periodic evaluation: nothing was chosen, nor is at the end
        evaluations = self.evaluations
        nothing_chosen = evaluations.delivering and evaluations.selection is None
        if (status == "completed" and self.config.eval_every and not evaluations.evaluated(self.global_step)
                and not nothing_chosen):
            self.evaluate_now()  # the end of the score curve (a stop request is obeyed at once instead)
        if evaluations.improves_selection(self.global_step) and "best" not in also:
            also = (*also, "best")  # the end's evaluation won: best.pt is final.pt's bytes, with its evaluation
        payload = self.checkpoint_payload()
        for kind in (*also, "latest"):
            self.save(kind, payload)
        # these very weights just evaluated: the store keeps those numbers as final.pt's
        final = self.save("final", payload, evaluations.kept_record(self.global_step, "final"))
        delivered, path = self._deliver(status)
        return self._result(status, message + delivered, final, path)

    def _deliver(self, status: RunStatus) -> tuple[str, Path | None]:
        return self.evaluations.deliver(status, self.global_step, self._second)

    def _solved(self) -> TrainResult:
        """``stop_when_solved``: the weights the standard evaluation solved become best.pt and final.pt."""
        result = self.evaluations.last
        assert result is not None
        self.evaluations.choose_solved()
        return self._end("completed", f"{evaluation_sentence(result.mean, self.global_step, self.env_id)} "
                                      f"(± {result.std:.1f}, {seeds_text(result.seed, result.episodes)})",
                         also=("best",))

    def _diverged(self, problem: str) -> TrainResult:
        # The weights in memory are NaN now: no checkpoint is written, the last good latest.pt stays.
        message = (f"diverged at update {self.update + 1} (step {self.global_step}): {problem}; "
                   f"the last good checkpoint is kept. Try a lower learning_rate (now "
                   f"{self.current_learning_rate():g}), max_grad_norm, or norm_obs")
        delivered, path = self._deliver("diverged")  # reported before the ending, which stays the last event
        self._event("diverged", message)
        latest = self.run_dir / "latest.pt"
        return self._result("diverged", message + delivered, latest if latest.exists() else None, path)

    def _health_diverged(self, signal: HealthSignal) -> TrainResult:
        """A collapsed policy ends the run diverged. Its weights are finite, so final.pt keeps them (to replay
        what it does: the CLI prints it); latest.pt stays the last periodic checkpoint and best.pt the best
        mean, the ones to fork from."""
        final = self.save("final")
        kept = ("no latest.pt yet" if not (self.run_dir / "latest.pt").exists()
                else f"latest.pt is from update {self._latest_update}" if self._latest_update is not None
                else "latest.pt is from an earlier session")
        message = (f"diverged at update {signal.update} (step {signal.global_step}): {signal.describe()}; final.pt "
                   f"holds the collapsed policy, {kept}. Try a lower learning_rate (now "
                   f"{self.base_learning_rate:g}), max_grad_norm, or norm_obs")
        delivered, path = self._deliver("diverged")  # reported before the ending, which stays the last event
        self._event("diverged", message, signal.data())
        return self._result("diverged", message + delivered, final, path)

    def _result(self, status: RunStatus, message: str, final: Path | None,
                delivered: Path | None = None) -> TrainResult:
        message = f"{message}; {self.engine_choice.name} engine"  # every ending says what computed the gradients
        result = TrainResult(status, message, self.global_step, self.best_mean_return, final, self.run_dir,
                             delivered)
        self._emit("on_end", result)
        return result

    def _event(self, kind: str, message: str, data: dict[str, Any] | None = None) -> None:
        self._emit("on_event", kind, message, self.global_step, data or {})

    def _emit(self, method: str, *args: Any) -> None:
        for sink in self.sinks:
            getattr(sink, method)(*args)


def train(config: PPOConfig, run_dir: Path | str | None = None, *, sinks: Sequence[Sink] = (),
          control: Control | None = None, resume_from: Path | str | None = None) -> TrainResult:
    """Train ``config`` to the end (see Trainer); run_dir=None puts the run under the lab home."""
    return Trainer(config, run_dir, sinks=sinks, control=control, resume_from=resume_from).run()


def _crossed(before: int, after: int, every: int | None) -> bool:
    """Whether the steps (before, after] passed a multiple of ``every`` (None or 0: never)."""
    return bool(every) and before // every < after // every


def _auto_name(cfg: PPOConfig) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    env = re.sub(r"[^A-Za-z0-9._-]", "_", current_env_id(cfg.env_id))[:50]
    return f"{env}-s{cfg.seed}-{stamp}"


__all__ = ["Trainer", "parameters_sha256", "train"]

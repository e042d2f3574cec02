"""The PPO training loop: rollouts, updates, checkpoints, reporting to sinks, obeying a control.

Speed notes (BENCHMARKS.md has the measurements):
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
import hashlib
import random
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
from ppo_core.algorithm.engines import EngineChoice, EngineUnsupported, choose_engine, make_engine
from ppo_core.algorithm.health import HealthMonitor, HealthSignal
from ppo_core.algorithm.loss import LossSettings
from ppo_core.algorithm.networks import build_networks, build_optimizer, num_parameters
from ppo_core.algorithm.normalization import ObsNormalizer, ReturnScaler
from ppo_core.algorithm.ppo import UpdateStats, minibatch_orders, ppo_update, update_part
from ppo_core.algorithm.rollout import RolloutShard, draw_noise
from ppo_core.common.paths import lab_home
from ppo_core.common.paths import run_dir as named_run_dir
from ppo_core.common.records import (
    CheckpointKind,
    CheckpointRecord,
    Control,
    EpisodeRecord,
    EvaluationRecord,
    NullControl,
    RunStatus,
    Sink,
    TrainResult,
    UpdateRecord,
    WeightLoad,
)
from ppo_core.common.version import __version__
from ppo_core.config.ppo_config import LIVE_FIELDS, ConfigError, PPOConfig, format_layers
from ppo_core.envs.factory import check_config
from ppo_core.envs.names import resolve_env_id
from ppo_core.sharing.evaluation import EvalResult, evaluate
from ppo_core.sharing.kept_evaluations import record_of
from ppo_core.sharing.policy import Policy
from ppo_core.sharing.results import (
    STANDARD_EPISODES,
    STANDARD_SEED,
    evaluation_sentence,
    is_standard,
    seeds_text,
    training_reset_seed,
)
from ppo_core.store.checkpoint import FORMAT, FORMAT_VERSION, CheckpointError, load_checkpoint, save_checkpoint
from ppo_core.store.history import history_path, prune_history
from ppo_core.training.parallel import SecondWorker


class Trainer:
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
            self.actor, self.critic = build_networks(self.spec, cfg)
        self.optimizer = build_optimizer(self.actor, self.critic, cfg)
        self.engine_choice = _choose_engine(cfg, self.actor, self.critic)
        self.engine = make_engine(self.engine_choice.name, self.actor, self.critic, self.optimizer)
        self.action_generator = torch.Generator().manual_seed(cfg.seed)
        # Separate from action sampling so that an update's minibatch order depends only on the checkpoint,
        # not on how many actions were sampled since (what makes the resume test exact).
        self.shuffle_generator = torch.Generator().manual_seed(cfg.seed + 1)
        self.np_rng = np.random.default_rng(cfg.seed)  # env reset seeds after a resume
        self.obs_normalizer = ObsNormalizer(self.spec.obs_dim, cfg.obs_clip) if cfg.norm_obs else None
        self.return_scaler = (ReturnScaler(cfg.num_envs, cfg.gamma, cfg.reward_clip)
                              if cfg.reward_mode == "scale_returns" else None)
        self.buffer = RolloutBuffer(cfg.num_steps, cfg.num_envs, self.spec.obs_dim, self.spec.action_dim,
                                    self.spec.discrete, self.spec.obs_shape)
        self.settings = LossSettings.from_config(cfg)
        self.base_learning_rate = cfg.learning_rate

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
        self._eval_offset = 0.0  # evaluation seconds of earlier sessions
        self._session_eval_seconds = 0.0  # evaluation seconds of this session (kept out of wall_time)
        self._startup_seconds: float | None = None  # open_envs of this session, reported on its first record
        self._last_record_wall = 0.0  # wall_time() of the previous UpdateRecord: sps counts from there
        self.health = HealthMonitor(self.config)
        self.last_evaluation: EvalResult | None = None  # the newest periodic evaluation (for stop rules)
        self.last_evaluation_step: int | None = None
        self._latest_update: int | None = None  # the update latest.pt was written at in this session
        # Envs [0, own) are stepped here; with workers=2 the rest by a second process (parallel.py).
        own = cfg.num_envs if cfg.workers == 1 else cfg.num_envs // 2
        self._shard = RolloutShard(cfg, self.spec, self.buffer, self.actor, self.critic, 0, own,
                                   obs_normalizer=self.obs_normalizer, return_scaler=self.return_scaler)
        self._second: SecondWorker | None = None
        self._ep_returns = np.zeros(cfg.num_envs, dtype=np.float64)
        self._ep_lengths = np.zeros(cfg.num_envs, dtype=np.int64)
        if resume_from is not None:
            self._restore(load_checkpoint(resume_from))
            if not Path(resume_from).resolve().is_relative_to(self.run_dir.resolve()):  # a fork, not a resume
                self.borrowed_returns = len(self.recent_returns)
                self.best_mean_return = None  # the parent's best is the parent's

    # ------------------------------------------------------------------ the loop
    def run(self) -> TrainResult:
        """Train until total_timesteps, target_return, a stop request or divergence."""
        cfg = self.config
        self._session_start = time.perf_counter()
        self._session_eval_seconds = 0.0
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
                # (self.last_evaluation is there for a stop rule on the evaluated score).
                if _crossed(steps_before, self.global_step, cfg.eval_every):
                    self.evaluate_now()
                    if cfg.stop_when_solved and self._solved_on_standard():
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
        draw_noise(self.buffer, self.action_generator, self.spec.discrete)
        if second is not None:
            second.begin_collect()
        complete = self._shard.collect(self.control.stop_requested)
        if second is not None:
            complete = second.end_collect(stop=not complete) and complete
        if not complete:
            return None
        if second is None:
            self.buffer.evaluate(self.actor, self.critic)
        else:
            second.begin_values()
            self.buffer.evaluate(self.actor, None)
            second.end_values()
        self._record_episodes()
        return self.buffer.batch(gamma=cfg.gamma, gae_lambda=cfg.gae_lambda,
                                 standardize=cfg.reward_mode == "standardize_rollout")

    def apply_update(self, batch: RolloutBatch) -> UpdateStats:
        """One PPO update on ``batch`` at the current learning rate; counts it unless it diverged."""
        self.optimizer.lr = self.current_learning_rate()
        if self._second is None:
            stats = ppo_update(self.engine, batch, self.settings, self.shuffle_generator)
        else:
            stats = self._split_update(batch, self._second)
        if stats.problem is None:
            self.update += 1
        return stats

    def _split_update(self, batch: RolloutBatch, second: SecondWorker) -> UpdateStats:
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

    def _update_record(self, stats: UpdateStats, learning_rate: float, steps: int, rollout_seconds: float,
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
            update=self.update, global_step=self.global_step, wall_time=wall,
            policy_loss=stats.policy_loss, value_loss=stats.value_loss, entropy=stats.entropy,
            approx_kl=stats.approx_kl, clip_fraction=stats.clip_fraction,
            explained_variance=stats.explained_variance, learning_rate=learning_rate,
            action_std=self.actor.action_std(), sps=steps / max(elapsed, 1e-9),
            mean_return_100=self.mean_return_100(), epochs_done=stats.epochs_done, extra=extra)

    # ------------------------------------------------------------------ health and evaluation
    def _check_health(self, record: UpdateRecord) -> HealthSignal | None:
        """Report each health signal that started at this update; return the first fatal one."""
        started = self.health.observe(record, self.recent_returns, self.episodes)
        for signal in started:
            kind = "fatal" if signal.fatal else "warning"
            self._event("health", f"{kind} at update {signal.update}: {signal.describe()}", signal.data())
        return next((s for s in started if s.fatal), None)

    def evaluate_now(self, episodes: int | None = None, seed: int | None = None,
                     source: str = "training") -> EvaluationRecord:
        """Evaluate the current deterministic policy on fixed seeds (default: the periodic evaluation's) and
        report it (``on_evaluation``).

        Its wall time is kept out of :meth:`wall_time` (and so out of sps and time-to-solve) and summed in
        :attr:`eval_seconds`; the result stays in :attr:`last_evaluation` for the loop's decisions.
        """
        cfg = self.config
        episodes = cfg.eval_episodes if episodes is None else episodes
        seed = cfg.eval_seed if seed is None else seed
        started = time.perf_counter()
        if self._second is not None:  # workers=2: the second process plays half of the episodes meanwhile
            result = self._second.evaluate_beside(self.policy(), episodes, seed, self.env_id)
        else:
            result = evaluate(self.policy(), episodes=episodes, seed=seed, env_id=self.env_id)
        seconds = time.perf_counter() - started
        self._session_eval_seconds += seconds
        record = record_of(result, env_id=self.env_id, global_step=self.global_step, seconds=seconds,
                           source=source)
        self.last_evaluation, self.last_evaluation_step = result, self.global_step
        self._emit("on_evaluation", record)
        return record

    def _solved_on_standard(self) -> bool:
        """``stop_when_solved``: whether the weights just evaluated are solved by the standard evaluation.

        A periodic evaluation that is not the standard one (fewer episodes, other seeds) only nominates: the
        standard evaluation is then run (source ``standard``) and decides, so a run never ends "solved" on a
        score its final checkpoint would not get on the seeds every page and command shows."""
        last = self.last_evaluation
        if last is None or not last.solved:
            return False
        if is_standard(last):
            return True
        self.evaluate_now(STANDARD_EPISODES, STANDARD_SEED, source="standard")
        standard = self.last_evaluation
        assert standard is not None
        if not standard.solved:
            self._event("note", f"the periodic evaluation's mean {last.mean:.1f} reached the solved threshold, but "
                                f"{evaluation_sentence(standard.mean, self.global_step, self.env_id)}: "
                                "training goes on")
        return bool(standard.solved)

    @property
    def eval_seconds(self) -> float:
        """Seconds spent in periodic evaluations over all sessions of this run (not in wall_time)."""
        return self._eval_offset + self._session_eval_seconds

    # ------------------------------------------------------------------ rollout helpers
    def _record_episodes(self) -> None:
        """Count the rollout's steps and report its finished episodes, step by step in env order (so the
        records do not depend on which process stepped which env), stamped with the step's wall time."""
        num_envs, start_step = self.config.num_envs, self.global_step
        rewards, dones = self.buffer.raw_rewards.numpy(), self.buffer.dones.numpy() > 0.5
        offset = self._wall_offset - self._session_start - self._session_eval_seconds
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
        """The learning rate of the next update: the base, linearly annealed to 0 when anneal_lr."""
        if not self.config.anneal_lr:
            return self.base_learning_rate
        return self.base_learning_rate * max(0.0, 1.0 - self.update / self.config.num_updates)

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
        self.base_learning_rate = self.config.learning_rate  # a live learning rate replaces the schedule's base
        text = ", ".join(f"{k}={v!r}" for k, v in accepted.items())
        self._event("hparam_change", f"applied at update {self.update + 1}: {text}", {"changes": accepted})

    # ------------------------------------------------------------------ weight loads (PBT's in-process exploit)
    def _take_load(self) -> None:
        take = getattr(self.control, "take_load", None)  # optional in the Control protocol
        request = take() if take is not None else None
        if request is not None:
            self.load_weights(request)

    def load_weights(self, request: WeightLoad) -> bool:
        """Continue from another run's checkpoint, at an update boundary: actor, critic, optimiser (moments and
        step count) and the observation / return statistics come from ``request.checkpoint``; this run's
        global step, update count, episodes, RNG, best, health state and budget stay its own. Then the live
        ``request.changes`` are applied and latest.pt is written (a resume continues the loaded weights). The
        100-episode training mean restarts from the checkpoint's recent episodes, as a fork's would.

        Events: ``weights_loaded`` (data: the request's data, ``request_id``, ``checkpoint_step``,
        ``checkpoint_update``, ``checkpoint_mean``, ``weights_sha256`` of the weights now in memory) or
        ``load_rejected`` (``reason``; a checkpoint of another env or network shape, an unreadable file,
        workers=2 with normalisers), after which training goes on unchanged. Returns whether it loaded."""
        base = {"checkpoint": str(request.checkpoint), **request.data, "request_id": request.request_id,
                "changes": dict(request.changes)}
        try:
            payload = load_checkpoint(request.checkpoint)
            self._check_loadable(payload)
        except (CheckpointError, ConfigError) as exc:
            return self._load_rejected(request, base, str(exc))
        except (KeyError, TypeError, AttributeError) as exc:  # a checkpoint dict missing a piece
            return self._load_rejected(request, base, f"an incomplete checkpoint ({type(exc).__name__}: {exc})")
        before = self._weight_state()
        try:
            self._set_weight_state(payload)
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            self._set_weight_state(before)
            first_line = str(exc).splitlines()[0] if str(exc) else ""
            return self._load_rejected(request, base, f"{type(exc).__name__}: {first_line}")
        # The 100-episode mean follows the weights, as a fork's does: the donor's recent episodes replace this
        # run's, which another policy played (else a copied PBT member is ranked, and screened for "solved",
        # by its old returns until 100 new episodes have pushed them out).
        self.recent_returns.clear()
        self.recent_returns.extend(float(r) for r in payload.get("recent_returns") or [])
        self.last_evaluation_step = None  # the last evaluation no longer describes the weights in memory
        self.borrowed_returns = len(self.recent_returns)
        step, mean = int(payload["global_step"]), payload.get("mean_return_100")
        mean_text = f"{mean:.1f}" if isinstance(mean, (int, float)) else "none yet"
        self._event("weights_loaded", f"loaded the weights of {Path(request.checkpoint).name} (its step {step:,}, "
                                      f"100-episode mean {mean_text}) at step {self.global_step:,}",
                    {**base, "checkpoint_step": step, "checkpoint_update": int(payload["update"]),
                     "checkpoint_mean": mean, "weights_sha256": parameters_sha256(self.actor, self.critic)})
        self._apply_live_changes(dict(request.changes))
        self.save("latest")
        return True

    def _load_rejected(self, request: WeightLoad, base: dict[str, Any], reason: str) -> bool:
        self._event("load_rejected", f"did not load {Path(request.checkpoint).name}: {reason}; training goes on "
                                     "with this run's own weights", {**base, "reason": reason})
        return False

    def _check_loadable(self, payload: dict[str, Any]) -> None:
        """ConfigError / CheckpointError unless ``payload``'s weights and statistics fit this trainer."""
        saved = payload["config"]
        if resolve_env_id(str(saved.get("env_id")))[0] != self.env_id:
            raise ConfigError("env_id", self.config.env_id,
                              f"must match the checkpoint being loaded ({saved.get('env_id')!r})")
        _check_same_networks(saved, self.config, "being loaded")
        for side, module in (("actor", self.actor), ("critic", self.critic)):
            own = {k: tuple(v.shape) for k, v in module.state_dict().items()}
            theirs = {k: tuple(v.shape) for k, v in payload[side].items()}
            if own != theirs:
                raise CheckpointError(f"its {side} has other shapes ({theirs}) than this run's ({own})")
        if tuple(payload["optimizer"]["exp_avg"].shape) != tuple(self.optimizer.exp_avg.shape):
            raise CheckpointError("its optimizer state does not match these networks")
        if self.obs_normalizer is not None and payload.get("obs_rms") is None:
            raise CheckpointError("it has no observation statistics and this run normalises observations")
        if self.config.workers > 1 and (self.obs_normalizer is not None or self.return_scaler is not None):
            raise ConfigError("workers", self.config.workers,
                              "1 for a live weight load with norm_obs or scale_returns: the second process keeps "
                              "its own copy of those statistics, which a load cannot reach (fork instead)")

    def _weight_state(self) -> dict[str, Any]:
        """What a load replaces, copied (to put back if a load fails half-way)."""
        return {"actor": _cloned(self.actor.state_dict()), "critic": _cloned(self.critic.state_dict()),
                "optimizer": self.optimizer.state_dict(),
                "obs_rms": self.obs_normalizer.state_dict() if self.obs_normalizer is not None else None,
                "return_rms": self.return_scaler.state_dict() if self.return_scaler is not None else None}

    def _set_weight_state(self, state: dict[str, Any]) -> None:
        # load_state_dict copies into the parameters in place, so they stay views into the optimizer's flat
        # vector, which with workers=2 is shared with the second process: it trains the loaded critic too.
        self.actor.load_state_dict(state["actor"])
        self.critic.load_state_dict(state["critic"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.optimizer.eps = self.config.adam_eps  # this run's setting; the moments and step count carry over
        if self.obs_normalizer is not None:
            self.obs_normalizer.load_state_dict(state["obs_rms"])
        if self.return_scaler is not None and state.get("return_rms") is not None:
            self.return_scaler.load_state_dict(state["return_rms"])

    # ------------------------------------------------------------------ statistics
    def wall_time(self) -> float:
        """Seconds of training over all sessions of this run (periodic evaluations excluded)."""
        return self._wall_offset + (time.perf_counter() - self._session_start) - self._session_eval_seconds

    def mean_return_100(self) -> float | None:
        """The notebook's rule: the mean of the last min(100, n) episode returns (None before the first)."""
        return float(np.mean(self.recent_returns)) if self.recent_returns else None

    def policy(self) -> Policy:
        """A snapshot of the current policy (copied weights, frozen observation statistics)."""
        normalizer = self.obs_normalizer.frozen_copy() if self.obs_normalizer is not None else None
        return Policy(copy.deepcopy(self.actor), copy.deepcopy(self.critic), self.spec, self.config, normalizer,
                      self.global_step, seed=self.config.seed)

    # ------------------------------------------------------------------ checkpoints
    def checkpoint_payload(self) -> dict[str, Any]:
        """Everything needed to resume this run or replay its policy (see DESIGN.md, Checkpoints)."""
        return {
            "format": FORMAT, "format_version": FORMAT_VERSION, "library_version": __version__,
            "config": self.config.to_dict(), "spaces": self.spec.to_dict(), "engine": self.engine_choice.name,
            # clones: the parameters are views into one flat vector, and saving a view would save it all
            "actor": _cloned(self.actor.state_dict()), "critic": _cloned(self.critic.state_dict()),
            "optimizer": self.optimizer.state_dict(),
            "obs_rms": self.obs_normalizer.state_dict() if self.obs_normalizer is not None else None,
            "return_rms": self.return_scaler.state_dict() if self.return_scaler is not None else None,
            "global_step": self.global_step, "update": self.update, "episodes": self.episodes,
            "wall_time": self.wall_time(), "best_mean_return": self.best_mean_return,
            "mean_return_100": self.mean_return_100(), "recent_returns": list(self.recent_returns),
            "borrowed_returns": self.borrowed_returns,
            "eval_seconds": self.eval_seconds, "health": self.health.state_dict(),
            "rng": {"torch": torch.get_rng_state(), "action_generator": self.action_generator.get_state(),
                    "shuffle_generator": self.shuffle_generator.get_state(),
                    "numpy": _plain(self.np_rng.bit_generator.state), "python": random.getstate()},
        }

    def save(self, kind: CheckpointKind, payload: dict[str, Any] | None = None,
             evaluation: EvaluationRecord | None = None) -> Path:
        """Write run_dir/<kind>.pt (``payload``: one already taken, to write the same bytes) and tell the sinks
        (``evaluation``: of exactly these weights, see CheckpointRecord)."""
        path = save_checkpoint(self.run_dir / f"{kind}.pt", payload or self.checkpoint_payload())
        if kind == "latest":
            self._latest_update = self.update
        mean = None if self.borrowed_returns else self.mean_return_100()  # a borrowed window is not this file's
        self._emit("on_checkpoint", CheckpointRecord(kind, path, self.global_step, mean, evaluation))
        return path

    def save_history(self) -> Path:
        """Keep a copy of the policy in history/step_<N>.pt and thin the history to checkpoint_history_max.

        Not reported through ``on_checkpoint`` (the store keeps one row per run and kind): readers list the
        files with ``ppo_core.store.history.list_history``.
        """
        path = save_checkpoint(history_path(self.run_dir, self.global_step), self.checkpoint_payload())
        prune_history(self.run_dir, self.config.checkpoint_history_max)
        return path

    def _checkpoint_after_update(self, mean100: float | None) -> None:
        if self.update % self.config.checkpoint_every == 0:
            self.save("latest")
        floor = self.config.best_min_return
        improved = (mean100 is not None and not self.borrowed_returns
                    and (self.best_mean_return is None or mean100 > self.best_mean_return))
        if improved and (floor is None or mean100 > floor):
            self.best_mean_return = mean100
            self.save("best")

    def _restore(self, payload: dict[str, Any]) -> None:
        saved = payload["config"]
        # What the saved weights and statistics mean; everything else may change on resume or fork.
        if resolve_env_id(str(saved.get("env_id")))[0] != self.env_id:
            raise ConfigError("env_id", self.config.env_id,
                              f"must match the checkpoint being resumed ({saved.get('env_id')!r})")
        _check_same_networks(saved, self.config)
        try:
            self.actor.load_state_dict(payload["actor"])
            self.critic.load_state_dict(payload["critic"])
            self.optimizer.load_state_dict(payload["optimizer"])
            self.optimizer.eps = self.config.adam_eps  # a fork may change it; the moments carry over
            if self.obs_normalizer is not None:
                self.obs_normalizer.load_state_dict(payload["obs_rms"])
            if self.return_scaler is not None and payload["return_rms"] is not None:
                self.return_scaler.load_state_dict(payload["return_rms"])
            rng = payload["rng"]
            self.action_generator.set_state(rng["action_generator"])
            self.shuffle_generator.set_state(rng["shuffle_generator"])
            self.np_rng.bit_generator.state = rng["numpy"]
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            raise CheckpointError(f"cannot resume from this checkpoint: {type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
        self.global_step = int(payload["global_step"])
        self.update = int(payload["update"])
        self.episodes = int(payload["episodes"])
        self._wall_offset = float(payload["wall_time"])
        self._eval_offset = float(payload.get("eval_seconds") or 0.0)  # absent before periodic evaluation
        self.health.load_state_dict(payload.get("health"))
        self.best_mean_return = payload["best_mean_return"]
        self.recent_returns.extend(float(r) for r in payload["recent_returns"])
        self.borrowed_returns = int(payload.get("borrowed_returns") or 0)  # absent before issue 22
        self.resumed_from_step = self.global_step

    # ------------------------------------------------------------------ endings and reporting
    def _end(self, status: RunStatus, message: str, *, also: Sequence[CheckpointKind] = ()) -> TrainResult:
        """Write latest.pt, final.pt (and ``also``) from one payload, so they are the same bytes, and keep the
        evaluation of exactly these weights (if one was just made) as final.pt's."""
        if status == "completed" and self.config.eval_every and self.last_evaluation_step != self.global_step:
            self.evaluate_now()  # the end of the score curve (a stop request is obeyed at once instead)
        payload = self.checkpoint_payload()
        for kind in (*also, "latest"):
            self.save(kind, payload)
        evaluated = None
        if self.last_evaluation is not None and self.last_evaluation_step == self.global_step:
            # these very weights were just evaluated: the store keeps those numbers as final.pt's
            evaluated = record_of(self.last_evaluation, env_id=self.env_id, global_step=self.global_step,
                                  seconds=0.0, source="final", checkpoint_kind="final")
        final = self.save("final", payload, evaluated)
        return self._result(status, message, final)

    def _solved(self) -> TrainResult:
        """``stop_when_solved``: the weights the standard evaluation solved become best.pt and final.pt."""
        result = self.last_evaluation
        assert result is not None
        return self._end("completed", f"{evaluation_sentence(result.mean, self.global_step, self.env_id)} "
                                      f"(± {result.std:.1f}, {seeds_text(result.seed, result.episodes)})",
                         also=("best",))

    def _diverged(self, problem: str) -> TrainResult:
        # The weights in memory are NaN now: no checkpoint is written, the last good latest.pt stays.
        message = (f"diverged at update {self.update + 1} (step {self.global_step}): {problem}; "
                   f"the last good checkpoint is kept. Try a lower learning_rate (now "
                   f"{self.current_learning_rate():g}), max_grad_norm, or norm_obs")
        self._event("diverged", message)
        latest = self.run_dir / "latest.pt"
        return self._result("diverged", message, latest if latest.exists() else None)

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
        self._event("diverged", message, signal.data())
        return self._result("diverged", message, final)

    def _result(self, status: RunStatus, message: str, final: Path | None) -> TrainResult:
        message = f"{message}; {self.engine_choice.name} engine"  # every ending says what computed the gradients
        result = TrainResult(status, message, self.global_step, self.best_mean_return, final, self.run_dir)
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


def _choose_engine(cfg: PPOConfig, actor: torch.nn.Module, critic: torch.nn.Module) -> EngineChoice:
    """The engine for these networks (config.engine resolved); fused asked for where it cannot run, or
    workers=2 on autograd, is the ConfigError validation would have raised."""
    try:
        choice = choose_engine(cfg.engine, actor, critic)
    except EngineUnsupported as exc:
        raise ConfigError("engine", cfg.engine, f"the fused engine cannot run this network: {exc}; use "
                                                "engine='autograd' or 'auto'") from None
    if cfg.workers > 1 and choice.name != "fused":
        raise ConfigError("workers", cfg.workers, f"needs the fused engine (this run's is {choice.describe()})")
    return choice


def _check_same_networks(saved: dict[str, Any], cfg: PPOConfig, what: str = "being resumed") -> None:
    """A resume must build the networks (and the observation statistics) the checkpoint holds. Checkpoints
    from before actor_layers/critic_layers/layer_norm describe them by hidden_size x num_layers."""
    old = PPOConfig.from_dict({k: v for k, v in saved.items() if k in cfg.to_dict()}, validate=False)
    for name in ("norm_obs", "activation", "layer_norm", "shared_encoder", "frame_skip", "resize", "grayscale",
                 "frame_stack"):  # the last four: the frames the network was trained on (ppo_core/envs/pixels.py)
        if getattr(old, name) != getattr(cfg, name):
            raise ConfigError(name, getattr(cfg, name), f"must match the checkpoint {what} "
                                                        f"({getattr(old, name)!r})")
    for side in ("actor", "critic"):
        before, now = getattr(old, f"{side}_hidden"), getattr(cfg, f"{side}_hidden")
        if before != now:
            explicit = getattr(cfg, f"{side}_layers") is not None or getattr(old, f"{side}_layers") is not None
            name = (f"{side}_layers" if explicit else "hidden_size" if old.hidden_size != cfg.hidden_size
                    else "num_layers")
            raise ConfigError(name, getattr(cfg, name), f"must match the checkpoint {what} (its {side} has "
                                                        f"hidden layers {format_layers(before)})")


def parameters_sha256(*modules: torch.nn.Module) -> str:
    """SHA-256 of the modules' parameter values (in ``parameters()`` order): equal iff the weights are bit-equal."""
    digest = hashlib.sha256()
    for module in modules:
        for p in module.parameters():
            digest.update(p.detach().contiguous().numpy().tobytes())
    return digest.hexdigest()


def _crossed(before: int, after: int, every: int | None) -> bool:
    """Whether the steps (before, after] passed a multiple of ``every`` (None or 0: never)."""
    return bool(every) and before // every < after // every


def _auto_name(cfg: PPOConfig) -> str:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    env = re.sub(r"[^A-Za-z0-9._-]", "_", resolve_env_id(cfg.env_id)[0])[:50]
    return f"{env}-s{cfg.seed}-{stamp}"


def _cloned(state: dict[str, torch.Tensor]) -> dict[str, torch.Tensor]:
    return {key: value.detach().clone() for key, value in state.items()}


def _plain(value: Any) -> Any:
    """numpy's bit-generator state as plain dicts/ints (loadable with weights_only=True)."""
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, (np.integer,)):
        return int(value)
    return value


__all__ = ["Trainer", "parameters_sha256", "train"]

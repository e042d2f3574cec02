"""The PPO training loop: rollouts, updates, checkpoints, reporting to sinks, obeying a control (why it is fast:
docs/DESIGN.md, "The loop's speed").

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

from ppo_core.algorithm.buffer import RolloutBatch
from ppo_core.algorithm.engines import make_engine
from ppo_core.algorithm.health import HealthMonitor, HealthSignal
from ppo_core.algorithm.loss import LossSettings
from ppo_core.algorithm.networks import build_optimizer
from ppo_core.algorithm.normalization import ObsNormalizer, ReturnScaler, ValueNormalizer
from ppo_core.algorithm.ppo import UpdateResult, kl_adaptive_lr, ppo_update
from ppo_core.algorithm.recurrent import build_any_networks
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
    WeightLoad,
)
from ppo_core.config.env_aliases import current_env_id, resolve_env_id
from ppo_core.config.live_changes import apply_live_changes
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.envs.factory import check_config
from ppo_core.sharing.policy import Policy
from ppo_core.sharing.results import (
    evaluation_sentence,
    seeds_text,
    training_reset_seed,
)
from ppo_core.store.checkpoint import CheckpointError, load_checkpoint
from ppo_core.training.checkpointing import CheckpointFiles, payload_header, rng_state
from ppo_core.training.engine_choice import engine_for
from ppo_core.training.evaluations import RunEvaluations
from ppo_core.training.rollouts import RolloutCollector
from ppo_core.training.weight_loads import WeightLoader
from ppo_core.training.weights import NetworkWeights, check_same_networks, parameters_sha256


class Trainer:
    """One PPO run. Build it, call :meth:`run` once; :meth:`policy` snapshots the current policy.

    Its parts, each given what it reads: ``rollouts`` (envs, rollouts, ended episodes), ``weights`` (networks,
    optimiser, statistics), ``checkpoints`` (the files), ``loader`` (PBT's weight loads), ``evaluations``
    (periodic and standard evaluations, the delivered checkpoint). Counters, RNGs and the loop are its own.
    """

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
        self.weights = NetworkWeights(self.actor, self.critic, self.optimizer, self.obs_normalizer,
                                      self.return_scaler, self.value_normalizer, lambda: self.config)
        self.checkpoints = CheckpointFiles(self.run_dir, self._emit)
        self.loader = WeightLoader(self.weights, self.env_id, lambda: self.config, self._event)
        self.rollouts = RolloutCollector(cfg, self.spec, self.actor, self.critic, self.optimizer,
                                         self.action_generator, self.obs_normalizer, self.return_scaler,
                                         self.value_normalizer)
        self.buffer = self.rollouts.buffer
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
                                                                                    self.rollouts.second):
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
        if self.rollouts.is_open:
            return
        reset_seed = self.config.seed if self.update == 0 else int(self.np_rng.integers(2**31 - 1))
        self.rollouts.open(training_reset_seed(reset_seed, self.config.num_envs))  # never the standard evaluation's

    def close_envs(self) -> None:
        self.rollouts.close()

    def collect_rollout(self) -> RolloutBatch | None:
        """Step the envs num_steps times; None if a stop was requested (polled before every vector step).

        A stopped rollout is dropped whole: the run's steps, episodes and checkpoint stay those of its last
        update (a resume starts fresh episodes anyway, the envs' physics cannot be saved).
        """
        if not self.rollouts.collect(self.control.stop_requested):
            return None
        self._record_episodes()
        return self.rollouts.batch()

    def apply_update(self, batch: RolloutBatch) -> UpdateResult:
        """One PPO update on ``batch`` at the current learning rate; counts it unless it diverged."""
        self.optimizer.lr = self.current_learning_rate()
        second = self.rollouts.second  # workers=2: the critic's gradient steps there (parallel.py says why)
        stats = (ppo_update(self.engine, batch, self.settings, self.shuffle_generator) if second is None else
                 second.split_update(self.engine_choice.name, self.actor, self.optimizer, batch, self.settings,
                                     self.shuffle_generator))
        if stats.problem is None:
            self.update += 1
            if self.config.lr_schedule == "kl_adaptive":
                self.adaptive_lr = kl_adaptive_lr(self.adaptive_lr, stats.approx_kl, self.config.kl_threshold,
                                                  self.base_learning_rate)
        return stats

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

    # ------------------------------------------------------------------ health and episodes
    def _check_health(self, record: UpdateRecord) -> HealthSignal | None:
        """Report each health signal that started at this update; return the first fatal one."""
        started = self.health.observe(record, self.recent_returns, self.episodes)
        for signal in started:
            kind = "fatal" if signal.fatal else "warning"
            self._event("health", f"{kind} at update {signal.update}: {signal.describe()}", signal.data())
        return next((s for s in started if s.fatal), None)

    def _record_episodes(self) -> None:
        """Count the rollout's steps and report its finished episodes, step by step in env order, stamped with
        the step's wall time."""
        num_envs, start_step = self.config.num_envs, self.global_step
        offset = self._wall_offset - self._session_start - self.evaluations.session_seconds
        for t, clock, ended in self.rollouts.finished_episodes():
            self.global_step = start_step + (t + 1) * num_envs
            records = []
            for ret, length in ended:
                records.append(EpisodeRecord(self.episodes, self.global_step, offset + clock, ret, length))
                if self.borrowed_returns and len(self.recent_returns) == self.recent_returns.maxlen:
                    self.borrowed_returns -= 1  # the oldest, a borrowed one, drops out
                self.recent_returns.append(ret)
                self.episodes += 1
            self._emit("on_episodes", records)
        self.global_step = start_step + self.config.num_steps * num_envs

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
        self.config, accepted, rejected = apply_live_changes(self.config, changes)
        for name, value, problem in rejected:
            self._event("hparam_rejected", str(problem), {"field": name, "value": value})
        if not accepted:
            return
        self.settings = LossSettings.from_config(self.config)
        if "learning_rate" in accepted:  # a live learning rate replaces the schedule's base (and where it is now)
            self.base_learning_rate = self.adaptive_lr = self.config.learning_rate
        text = ", ".join(f"{k}={v!r}" for k, v in accepted.items())
        self._event("hparam_change", f"applied at update {self.update + 1}: {text}", {"changes": accepted})

    # ------------------------------------------------------------------ weight loads (PBT's in-process exploit)
    def _take_load(self) -> None:
        take = getattr(self.control, "take_load", None)  # optional in the Control protocol
        request = take() if take is not None else None
        if request is not None:
            self.load_weights(request)

    def load_weights(self, request: WeightLoad) -> bool:
        """Continue from another run's checkpoint at an update boundary (weight_loads.py takes its weights in, or
        refuses it and training goes on); this run's step, updates, episodes, RNG, best, health and budget stay
        its own. Then ``request.changes`` apply and latest.pt is written. Returns whether it loaded."""
        payload = self.loader.load(request)
        if payload is None:
            return False
        # The donor's recent episodes replace this run's, which another policy played (else a copied PBT member
        # is ranked, and screened for "solved", by its old returns until 100 new episodes push them out).
        self.recent_returns.clear()
        self.recent_returns.extend(float(r) for r in payload.get("recent_returns") or [])
        self.borrowed_returns = len(self.recent_returns)
        self.evaluations.last_step = None  # the last evaluation no longer describes the weights in memory
        self.loader.report(request, payload, self.global_step)
        self._apply_live_changes(dict(request.changes))
        self.save("latest")
        return True

    # ------------------------------------------------------------------ statistics
    def wall_time(self) -> float:
        """Seconds of training over all sessions of this run (periodic evaluations excluded)."""
        return self._wall_offset + (time.perf_counter() - self._session_start) - self.evaluations.session_seconds

    def evaluate_now(self, episodes: int | None = None, seed: int | None = None,
                     source: str = "training") -> EvaluationRecord:
        """Evaluate the current deterministic policy now (default: the periodic evaluation's episodes and seeds),
        reported and kept out of :meth:`wall_time` (evaluations.py)."""
        return self.evaluations.evaluate(self.policy(), self.global_step, self.rollouts.second, episodes, seed, source)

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
    def checkpoint_payload(self) -> dict[str, Any]:
        """Everything needed to resume this run or replay its policy (see DESIGN.md, Checkpoints)."""
        return {
            **payload_header(self.config, self.spec, self.engine_choice.name), **self.weights.state(),
            "adaptive_lr": self.adaptive_lr, "global_step": self.global_step, "update": self.update,
            "episodes": self.episodes, "wall_time": self.wall_time(), "best_mean_return": self.best_mean_return,
            "mean_return_100": self.mean_return_100(), "recent_returns": list(self.recent_returns),
            "borrowed_returns": self.borrowed_returns, "selection": self.evaluations.selection,
            "eval_seconds": self.eval_seconds, "health": self.health.state_dict(),
            "rng": rng_state(self.action_generator, self.shuffle_generator, self.np_rng),
        }

    def save(self, kind: CheckpointKind, payload: dict[str, Any] | None = None,
             evaluation: EvaluationRecord | None = None) -> Path:
        """Write run_dir/<kind>.pt (``payload``: one already taken, to write the same bytes)."""
        mean = None if self.borrowed_returns else self.mean_return_100()  # a borrowed window is not this file's
        return self.checkpoints.write(kind, payload or self.checkpoint_payload(), mean, evaluation)

    def save_history(self) -> Path:
        """Keep a copy of the policy in history/step_<N>.pt (checkpoint_history_max of them)."""
        return self.checkpoints.write_history(self.checkpoint_payload(), self.config.checkpoint_history_max)

    def _checkpoint_after_update(self, mean100: float | None) -> None:
        # deliver='best_eval': best.pt is the best periodic evaluation's weights. Chosen before latest.pt is written,
        # so a resume from it knows this choice too.
        selected = self.evaluations.improves_selection(self.global_step)
        if self.update % self.config.checkpoint_every == 0:
            self.save("latest")
        floor = self.config.best_min_return
        improved = (mean100 is not None and not self.borrowed_returns
                    and (self.best_mean_return is None or mean100 > self.best_mean_return))
        if improved and (floor is None or mean100 > floor):
            self.best_mean_return = mean100
            if not self.evaluations.delivering:
                self.save("best")
        if selected:  # best.pt of the selection just made, keeping its periodic evaluation as the file's
            self.save("best", None, self.evaluations.kept_record(self.global_step, "best"))

    def _restore(self, payload: dict[str, Any]) -> None:
        """A resume's (or fork's) start: the payload's weights, RNG states and counters, after checking that
        they mean the same env and networks; everything else may change on resume or fork."""
        check_same_networks(payload["config"], self.config, self.env_id)
        try:
            self.weights.load(payload)
            if payload.get("adaptive_lr") is not None:  # absent from checkpoints of older versions
                self.adaptive_lr = float(payload["adaptive_lr"])
            rng = payload["rng"]
            self.action_generator.set_state(rng["action_generator"])
            self.shuffle_generator.set_state(rng["shuffle_generator"])
            self.np_rng.bit_generator.state = rng["numpy"]
        except (KeyError, RuntimeError, TypeError, ValueError) as exc:
            raise CheckpointError(f"cannot resume from this checkpoint: {type(exc).__name__}: "
                                  f"{str(exc).splitlines()[0] if str(exc) else ''}") from None
        self.global_step, self.update = int(payload["global_step"]), int(payload["update"])
        self.episodes, self._wall_offset = int(payload["episodes"]), float(payload["wall_time"])
        self.evaluations.offset_seconds = float(payload.get("eval_seconds") or 0.0)  # absent before evaluations
        self.health.load_state_dict(payload.get("health"))
        self.best_mean_return = payload["best_mean_return"]
        self.recent_returns.extend(float(r) for r in payload["recent_returns"])
        self.evaluations.selection = payload.get("selection")  # absent before deliver='best_eval'
        self.borrowed_returns = int(payload.get("borrowed_returns") or 0)  # absent from checkpoints of older versions
        self.resumed_from_step = self.global_step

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
        delivered, path = self.evaluations.deliver(status, self.global_step, self.rollouts.second)
        return self._result(status, message + delivered, final, path)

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
        delivered, path = self.evaluations.deliver("diverged", self.global_step, self.rollouts.second)
        self._event("diverged", message)  # after the delivery's: the ending stays the last event
        latest = self.run_dir / "latest.pt"
        return self._result("diverged", message + delivered, latest if latest.exists() else None, path)

    def _health_diverged(self, signal: HealthSignal) -> TrainResult:
        """A collapsed policy ends the run diverged. Its weights are finite, so final.pt keeps them (to replay
        what it does: the CLI prints it); latest.pt stays the last periodic checkpoint and best.pt the best
        mean, the ones to fork from."""
        final = self.save("final")
        at = self.checkpoints.latest_update
        kept = ("no latest.pt yet" if not (self.run_dir / "latest.pt").exists()
                else f"latest.pt is from update {at}" if at is not None else "latest.pt is from an earlier session")
        message = (f"diverged at update {signal.update} (step {signal.global_step}): {signal.describe()}; final.pt "
                   f"holds the collapsed policy, {kept}. Try a lower learning_rate (now "
                   f"{self.base_learning_rate:g}), max_grad_norm, or norm_obs")
        delivered, path = self.evaluations.deliver("diverged", self.global_step, self.rollouts.second)
        self._event("diverged", message, signal.data())  # after the delivery's: the ending stays the last event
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

"""method optuna: an Optuna study whose trials are ordinary runs, pruned from their stored curves.

Why Optuna: its samplers (TPE, random, CMA-ES through the ``cmaes`` package), pruners (median, successive
halving) and parameter importances (PED-ANOVA, its default, needs nothing beyond numpy/scipy; fanova would
need scikit-learn) are the well-kept versions of what RL Zoo's users tune PPO with. The study lives in
Optuna's own RDB storage, a SQLite file in the lab home (``optuna.sqlite3``, one study per sweep, named as
the sweep), so it outlives the runner and can be resumed.

The runner uses the ask-and-tell interface: it asks a trial, launches it as a run on a RunManager (process
workers or Ray), and every ``report_every`` env steps reads the run's stored 100-episode training mean and
reports it at that exact step (steps line up across trials whatever their batch size, which the median
pruner needs). A pruned trial's run is stopped with a checkpoint and ends "pruned" (``RunManager.prune``).
A trial whose runner died is never left RUNNING: on resume (or after an interrupt) it is closed as FAIL
(user attr ``superseded``) and re-queued with the same params (``enqueue_trial``); the re-queued trial
resumes the same run from its latest.pt (user attrs ``resume_run``, ``continues_trial``).
"""

from __future__ import annotations

import concurrent.futures
import functools
import math
import statistics
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import sqlalchemy.exc

from ppo_core.common.records import ACTIVE_STATUSES
from ppo_core.config.values import ConfigError
from ppo_core.search.records import SweepStore
from ppo_core.search.spec import OptunaSettings, RandomParam, SweepSpec, describe_params
from ppo_core.sharing.kept_evaluations import evaluate_and_keep
from ppo_core.sharing.results import STANDARD_SEED
from ppo_core.store.liveness import mark_abandoned_runs

OPTUNA_FILENAME = "optuna.sqlite3"
POLL_SECONDS = 0.5
#: Statuses in which a trial's run is over (what the trial becomes is decided by _finish).
_ENDED = ("completed", "stopped", "failed", "diverged", "interrupted", "pruned")

Log = Callable[[str], None]


# ---------------------------------------------------------------------- the study
def storage_url(home: Path | str) -> str:
    return f"sqlite:///{Path(home).expanduser().resolve() / OPTUNA_FILENAME}"


_storage_lock = threading.Lock()


@functools.lru_cache(maxsize=8)
def _storage(url: str) -> Any:
    import optuna

    optuna.logging.set_verbosity(optuna.logging.WARNING)  # no INFO line per trial on stderr
    for attempt in range(5):
        try:
            # A 30 s busy timeout: the runner writes while the dashboard reads the same file.
            return optuna.storages.RDBStorage(url, engine_kwargs={"connect_args": {"timeout": 30}})
        except sqlalchemy.exc.OperationalError as exc:  # another process created the tables at the same moment
            if "already exists" not in str(exc) or attempt == 4:
                raise
            time.sleep(0.2)
    raise AssertionError("unreachable")


def open_storage(home: Path | str) -> Any:
    """The lab's Optuna RDB storage (created on first use; one per file and process)."""
    with _storage_lock:
        return _storage(storage_url(home))


def make_sampler(settings: OptunaSettings) -> Any:
    import optuna

    seed, startup = settings.sample_seed, settings.sampler_startup
    if settings.sampler == "random":
        return optuna.samplers.RandomSampler(seed=seed)
    if settings.sampler == "cmaes":  # categorical dimensions fall back to random sampling (Optuna warns)
        return optuna.samplers.CmaEsSampler(seed=seed, n_startup_trials=startup, warn_independent_sampling=False)
    # constant_liar: trials running side by side are assumed to score badly, so TPE spreads them out.
    return optuna.samplers.TPESampler(seed=seed, n_startup_trials=startup, constant_liar=True)


def make_pruner(settings: OptunaSettings) -> Any:
    import optuna

    if settings.pruner == "median":
        return optuna.pruners.MedianPruner(n_startup_trials=settings.pruner_startup,
                                           n_warmup_steps=settings.warmup_steps)
    if settings.pruner == "halving":
        return optuna.pruners.SuccessiveHalvingPruner(min_resource=settings.min_resource or settings.report_every,
                                                      reduction_factor=settings.reduction_factor)
    return optuna.pruners.NopPruner()


def study_exists(home: Path | str, name: str) -> bool:
    import optuna

    return any(s.study_name == name for s in optuna.get_all_study_summaries(open_storage(home)))


def create_study(home: Path | str, spec: SweepSpec) -> Any:
    """A new study for ``spec`` (ConfigError naming ``name`` if Optuna's storage has one of that name)."""
    import optuna

    assert spec.optuna is not None
    try:
        return optuna.create_study(storage=open_storage(home), study_name=spec.name, direction=spec.optuna.direction,
                                   sampler=make_sampler(spec.optuna), pruner=make_pruner(spec.optuna))
    except optuna.exceptions.DuplicatedStudyError:
        raise ConfigError("name", spec.name, f"a sweep name whose Optuna study is free ({spec.name!r} exists in "
                          f"{OPTUNA_FILENAME})") from None


def load_study(home: Path | str, name: str, spec: SweepSpec | None = None) -> Any:
    """The study of sweep ``name`` (with ``spec``'s sampler and pruner to go on with it; without: to read)."""
    import optuna

    kwargs = {}
    if spec is not None and spec.optuna is not None:
        kwargs = {"sampler": make_sampler(spec.optuna), "pruner": make_pruner(spec.optuna)}
    return optuna.load_study(study_name=name, storage=open_storage(home), **kwargs)


def suggest_params(trial: Any, space: dict[str, RandomParam]) -> dict[str, Any]:
    """The trial's values for every dimension of the search space (Optuna's distributions)."""
    out: dict[str, Any] = {}
    for name, param in space.items():
        if param.choices is not None:
            out[name] = trial.suggest_categorical(name, list(param.choices))
        elif param.is_int:
            out[name] = trial.suggest_int(name, math.ceil(param.low), math.floor(param.high), log=param.log)
        else:
            out[name] = trial.suggest_float(name, param.low, param.high, log=param.log)
    return out


def is_superseded(frozen: Any) -> bool:
    return bool(frozen.user_attrs.get("superseded"))


# ---------------------------------------------------------------------- the runner
@dataclass
class _Active:
    """A trial being trained: its run and how far its curve has been read and reported."""

    trial: Any  # optuna.Trial
    run_id: int
    last_step: int = -1  # the newest metrics row read
    next_report: int = 0  # the next multiple of report_every to report at
    reported: tuple[int, float] | None = None  # the last (step, value) reported
    evaluation: concurrent.futures.Future | None = None


@dataclass
class OptunaRunner:
    """Drives one study: asks trials while slots are free, reports, prunes, tells. Not thread-safe."""

    manager: Any  # RunManager
    spec: SweepSpec
    sweep_id: int
    study: Any
    log: Log = print
    active: dict[int, _Active] = field(default_factory=dict)
    failed_runs: int = 0

    def __post_init__(self) -> None:
        assert self.spec.optuna is not None
        self.settings: OptunaSettings = self.spec.optuna
        self.store = self.manager.store
        self.sweeps = SweepStore(self.manager.home)
        self._evaluator = concurrent.futures.ThreadPoolExecutor(max_workers=1, thread_name_prefix="ppo-lab-eval")

    # ------------------------------------------------------------------ the loop
    def run(self, interrupted: threading.Event) -> str:
        """Poll until the study has its trials (outcome "completed"/"failed"), a stop was asked ("stopped")
        or ``interrupted`` is set ("interrupted"). Runs of an interrupted study are left for a resume."""
        try:
            while not interrupted.is_set():
                if self.sweeps.stop_requested(self.sweep_id):
                    self._wait_for_stopped_runs(interrupted)
                    self.close_orphans()
                    self.drain_evaluations()
                    return "stopped"
                if not self.poll():
                    return "failed" if self.failed_runs else "completed"
                interrupted.wait(POLL_SECONDS)
            return "interrupted"
        finally:
            self._evaluator.shutdown(wait=True)

    def poll(self) -> bool:
        """One round: read, report, prune, finish, then ask new trials. False once nothing is left to do."""
        for number in list(self.active):
            self._advance(self.active[number])
        self._ask_while_free()
        return bool(self.active) or self._remaining() > 0

    def _remaining(self) -> int:
        import optuna

        trials = self.study.get_trials(deepcopy=False)
        counted = [t for t in trials if not is_superseded(t)
                   and t.state in (optuna.trial.TrialState.COMPLETE, optuna.trial.TrialState.PRUNED,
                                   optuna.trial.TrialState.FAIL)]
        return self.settings.trials - len(counted) - len(self.active)

    def _ask_while_free(self) -> None:
        while len(self.active) < self.spec.max_concurrent and self._remaining() > 0:
            self._start(self.study.ask())

    def _start(self, trial: Any) -> None:
        import optuna

        params = suggest_params(trial, self.settings.space)
        resume_run = trial.user_attrs.get("resume_run")
        if resume_run is not None and self._resumable(resume_run):
            self.manager.resume(resume_run)
            self.sweeps.set_trial(self.sweep_id, resume_run, trial.number)
            run_id = int(resume_run)
            self.log(f"  trial {trial.number}: continues trial {trial.user_attrs.get('continues_trial')} "
                     f"(run {self.store.get_run(run_id)['name']}, resumed from its latest.pt)")
        else:
            seed = self.spec.seeds[0]
            try:
                config = self.spec.base.replace(**params, seed=seed).validate()
                name = f"{self.spec.name}-t{trial.number:03d}"
                run_id = self.manager.launch(config, name=name)[0]
            except ValueError as exc:  # ConfigError (a combination the ranges allow but the config does not)
                trial.set_user_attr("error", str(exc))
                self.study.tell(trial, state=optuna.trial.TrialState.FAIL)
                self.log(f"  trial {trial.number}: {describe_params(params)}: not started ({exc})")
                return
            self.sweeps.add_run(self.sweep_id, run_id, trial.number, seed, params)
            self.log(f"  trial {trial.number}: {describe_params(params)} -> run {name}")
        trial.set_user_attr("run_id", run_id)
        trial.set_user_attr("run_name", self.store.get_run(run_id)["name"])
        self.active[trial.number] = _Active(trial, run_id, next_report=self.settings.report_every)

    def _resumable(self, run_id: int) -> bool:
        try:
            return self.store.get_run(run_id)["status"] in ("stopped", "interrupted")
        except ValueError:
            return False  # deleted meanwhile: a fresh run instead

    # ------------------------------------------------------------------ one active trial
    def _advance(self, item: _Active) -> None:
        if item.evaluation is not None:
            if item.evaluation.done():
                self._finish_evaluation(item)
            return
        run = self.store.get_run(item.run_id)
        training = run["status"] in ACTIVE_STATUSES
        for step in self._report(item):
            # Asked after each report, as Optuna's own loop does: however late this runner reads the curve,
            # the decision at a step is the one it would have taken watching live.
            if training and item.trial.should_prune():
                self._prune(item, step)
                return
        if run["status"] in _ENDED:
            self._finish(item, run)

    def _report(self, item: _Active) -> Iterator[int]:
        """Report every multiple of report_every the run's stored curve has passed, yielding each step."""
        every = self.settings.report_every
        for row in self.store.metrics(item.run_id, since_step=item.last_step):
            item.last_step = int(row["global_step"])
            value = row["mean_return_100"]
            if value is None:
                continue
            while item.last_step >= item.next_report:
                item.trial.report(float(value), item.next_report)
                item.reported = (item.next_report, float(value))
                item.next_report += every
                yield item.reported[0]

    def _prune(self, item: _Active, step: int) -> None:
        import optuna

        reason = self._prune_reason(item, step)
        run = self.manager.prune(item.run_id, reason)
        if run["status"] != "pruned":  # it ended on its own meanwhile
            for _ in self._report(item):
                pass
            self._finish(item, run)
            return
        item.trial.set_user_attr("run_status", "pruned")
        self.study.tell(item.trial, state=optuna.trial.TrialState.PRUNED)
        del self.active[item.trial.number]
        self.log(f"  trial {item.trial.number}: {reason}")

    def _prune_reason(self, item: _Active, step: int) -> str:
        import optuna

        value = item.reported[1] if item.reported else None
        text = f"100-episode mean {value:.1f}" if value is not None else "no score"
        if self.settings.pruner == "median":
            done = self.study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
            others = [t.intermediate_values[step] for t in done if step in t.intermediate_values]
            median = f" below the median {statistics.median(others):.1f} of {len(others)} completed trials" \
                if others else ""
            return f"pruned by the median pruner at step {step:,}: {text}{median} at that step"
        return (f"pruned by the successive-halving pruner at step {step:,}: {text} is not in the top "
                f"1/{self.settings.reduction_factor} of the trials at that rung")

    def _finish(self, item: _Active, run: dict[str, Any]) -> None:
        import optuna

        trial, status = item.trial, run["status"]
        if status in ("stopped", "interrupted") and self.sweeps.stop_requested(self.sweep_id):
            return  # the sweep is stopping: close_orphans re-queues this trial for a resume
        trial.set_user_attr("run_status", status)
        if status == "completed" and self.settings.objective == "eval":
            final = next((c for c in self.store.checkpoints(item.run_id) if c["kind"] == "final" and c["exists"]),
                         None)
            if final is not None:
                item.evaluation = self._evaluator.submit(self._evaluate, item.run_id, final["path"])
                return
        del self.active[trial.number]
        if status == "completed":
            value = run["last_mean_return"]
            if value is None:
                trial.set_user_attr("error", "no episode finished: no 100-episode mean")
                self.study.tell(trial, state=optuna.trial.TrialState.FAIL)
                self.failed_runs += 1
                self.log(f"  trial {trial.number}: no episode finished, no score")
                return
            trial.set_user_attr("train_mean", value)
            self.study.tell(trial, float(value))
            self.log(f"  trial {trial.number}: completed, final 100-episode mean {value:.1f}")
        elif status == "pruned":
            self.study.tell(trial, state=optuna.trial.TrialState.PRUNED)
        else:
            trial.set_user_attr("error", f"run {status}: {run['message'] or ''}".strip())
            self.study.tell(trial, state=optuna.trial.TrialState.FAIL)
            self.failed_runs += status in ("failed", "diverged", "interrupted")
            self.log(f"  trial {trial.number}: run {status} ({run['message']})")

    def _evaluate(self, run_id: int, path: str) -> dict[str, Any]:

        # The first eval_episodes of the standard evaluation's seeds (all of it at 100): unseen in training.
        return evaluate_and_keep(self.store, path, episodes=self.settings.eval_episodes, seed=STANDARD_SEED,
                                 source="cli",
                                 run_id=run_id, checkpoint_kind="final")

    def _finish_evaluation(self, item: _Active) -> None:
        import optuna

        trial = item.trial
        del self.active[trial.number]
        try:
            row = item.evaluation.result()
        except Exception as exc:  # noqa: BLE001 - a broken file fails this trial, not the study
            trial.set_user_attr("error", f"evaluation failed: {type(exc).__name__}: {exc}")
            self.study.tell(trial, state=optuna.trial.TrialState.FAIL)
            self.failed_runs += 1
            self.log(f"  trial {trial.number}: evaluation failed ({type(exc).__name__}: {exc})")
            return
        trial.set_user_attr("eval_mean", row["mean"])
        trial.set_user_attr("eval_std", row["std"])
        trial.set_user_attr("evaluation_id", row["id"])
        trial.set_user_attr("train_mean", self.store.get_run(item.run_id)["last_mean_return"])
        self.study.tell(trial, float(row["mean"]))
        self.log(f"  trial {trial.number}: completed, deterministic evaluation {row['mean']:.1f} ± {row['std']:.1f} "
                 f"over {self.settings.eval_episodes} episodes")

    # ------------------------------------------------------------------ closing trials a runner left
    def _wait_for_stopped_runs(self, interrupted: threading.Event) -> None:
        """After a stop request: until every active run has ended (stop_sweep stopped them)."""
        while not interrupted.is_set():
            for number in list(self.active):
                self._advance(self.active[number])  # a run that completed meanwhile is still told
            if all(i.evaluation is None and self.store.get_run(i.run_id)["status"] in _ENDED
                   for i in self.active.values()):
                return
            interrupted.wait(0.2)

    def drain_evaluations(self) -> None:
        """Wait for the evaluations under way and tell their trials (before the runner exits)."""
        for item in list(self.active.values()):
            if item.evaluation is not None:
                concurrent.futures.wait([item.evaluation])
                self._finish_evaluation(item)

    def close_orphans(self) -> list[int]:
        """Close every RUNNING trial no runner is training (a dead runner's, or ours after an interrupt):
        a finished run is told as what it became; an unfinished one is told FAIL (``superseded``) and its
        params re-queued so that the next ask resumes the same run. Returns the re-queued trial numbers."""
        import optuna


        mark_abandoned_runs(self.store)
        requeued = []
        self.active.clear()
        for frozen in self.study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.RUNNING,)):
            trial = optuna.trial.Trial(self.study, frozen._trial_id)
            run_id = frozen.user_attrs.get("run_id")
            run = self._run_or_none(run_id)
            if run is not None and run["status"] in ACTIVE_STATUSES:
                # Alive after all (adopted by our manager, or another process still trains it): go on with it.
                self.active[frozen.number] = _Active(trial, int(run_id), next_report=self.settings.report_every)
                continue
            if run is not None and run["status"] in ("completed", "pruned", "failed", "diverged"):
                item = _Active(trial, int(run_id), next_report=self.settings.report_every)
                self.active[frozen.number] = item
                for _ in self._report(item):
                    pass
                self._finish(item, run)
                continue
            trial.set_user_attr("superseded", True)
            self.study.tell(trial, state=optuna.trial.TrialState.FAIL)
            attrs = {"continues_trial": frozen.number}
            if run is not None:
                attrs["resume_run"] = int(run_id)
            self.study.enqueue_trial(frozen.params, user_attrs=attrs)
            requeued.append(frozen.number)
            self.log(f"  trial {frozen.number}: its runner stopped while it trained; closed and re-queued "
                     f"({'its run resumes from latest.pt' if run is not None else 'a fresh run'})")
        return requeued

    def _run_or_none(self, run_id: Any) -> dict[str, Any] | None:
        if run_id is None:
            return None
        try:
            return self.store.get_run(int(run_id))
        except ValueError:
            return None


# ---------------------------------------------------------------------- read side (pages, CLI summary)
def study_trials(home: Path | str, name: str) -> list[dict[str, Any]]:
    """Every trial of sweep ``name``'s study as a plain dict: number, state, value, params, intermediate
    ({step: value}), run_id, user_attrs, start/end timestamps. [] if there is no such study yet."""
    try:
        study = load_study(home, name)
    except KeyError:
        return []
    rows = []
    for t in study.get_trials(deepcopy=False):
        rows.append({"number": t.number, "state": t.state.name.lower(), "value": t.value, "params": dict(t.params),
                     "intermediate": dict(sorted(t.intermediate_values.items())),
                     "run_id": t.user_attrs.get("run_id"), "user_attrs": dict(t.user_attrs),
                     "superseded": is_superseded(t),
                     "start": t.datetime_start.timestamp() if t.datetime_start else None,
                     "end": t.datetime_complete.timestamp() if t.datetime_complete else None})
    return rows


def best_trial(trials: list[dict[str, Any]], direction: str = "maximize") -> dict[str, Any] | None:
    done = [t for t in trials if t["state"] == "complete" and t["value"] is not None]
    if not done:
        return None
    return (max if direction == "maximize" else min)(done, key=lambda t: t["value"])


def param_importances(home: Path | str, name: str) -> dict[str, float]:
    """Optuna's parameter importances (its default evaluator, PED-ANOVA) over the completed trials; {} while
    there are too few of them to say."""
    import optuna

    try:
        study = load_study(home, name)
        complete = study.get_trials(deepcopy=False, states=(optuna.trial.TrialState.COMPLETE,))
        if len(complete) < 2:
            return {}
        return dict(optuna.importance.get_param_importances(study))
    except (KeyError, ValueError, RuntimeError, ZeroDivisionError):
        return {}

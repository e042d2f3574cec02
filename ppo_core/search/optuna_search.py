"""method optuna: an Optuna study whose trials are ordinary runs, pruned from their stored curves.

Why Optuna: its samplers (TPE, random, CMA-ES through the ``cmaes`` package), pruners (median, successive
halving) and parameter importances (PED-ANOVA, its default, needs nothing beyond numpy/scipy; fanova would
need scikit-learn) are the well-kept versions of what RL Zoo's users tune PPO with. The study lives in
Optuna's own RDB storage, a SQLite file in the lab home (``optuna.sqlite3``, one study per sweep, named as
the sweep), so it outlives the runner and can be resumed.

The runner (``optuna_runner.py``) asks a trial, trains it as one run per seed of the sweep (a seed group)
and tells the aggregate of the seeds' scores (``seed_groups.py``); pruning works on the aggregated
intermediate values, and a dead runner's trials are re-queued whole.
"""

from __future__ import annotations

import functools
import math
import threading
import time
from pathlib import Path
from typing import Any

import sqlalchemy.exc

from ppo_core.config.values import ConfigError
from ppo_core.search.spec import OptunaSettings, SweepSpec
from ppo_core.search.spec_values import RandomParam

OPTUNA_FILENAME = "optuna.sqlite3"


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
        study = optuna.create_study(storage=open_storage(home), study_name=spec.name, direction=spec.optuna.direction,
                                    sampler=make_sampler(spec.optuna), pruner=make_pruner(spec.optuna))
        for point in spec.optuna.enqueue:  # asked first, in order (then the sampler's own)
            study.enqueue_trial(point)
        return study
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

"""The sweep file: what to search and how, validated in full before anything is recorded or started.

A sweep file (YAML or JSON) names a method and its search::

    name: lr-ent                      # optional (default: the file's stem); prefixes every run's name
    method: grid                      # grid | random | optuna | pbt (default: grid, or random with random:)
    preset: pendulum                  # optional base preset (default: PPOConfig's defaults)
    config: {num_envs: 8}             # optional overrides of the base (or a path to a config file)
    budget: 200000                    # optional: total_timesteps of every run (of every PBT member)
    seeds: [0, 1]                     # grid/random: every trial once per seed; optuna: one seed; pbt: one a member
    executor: process                 # process | thread | ray
    max_concurrent: 2                 # runs of this sweep training at once (pbt: at least the population)
    ray_address: null                 # with executor ray: the cluster (null: a local Ray instance)

    # method grid:   grid: {learning_rate: [1e-4, 3e-4], ent_coef: [0.0, 0.01]}    (every combination)
    # method random: random: {learning_rate: {low: 1e-5, high: 1e-3, log: true}, activation: [relu, tanh]}
    #                trials: 8, sample_seed: 0
    # method optuna: space: (as random), trials: 24, sample_seed: 0,
    #                sampler: tpe | random | cmaes  (or {type: tpe, startup_trials: 5}),
    #                pruner: median | halving | none (or {type: median, startup_trials: N, warmup_steps: 0};
    #                        startup_trials: completed trials before any is pruned, default
    #                        max(1, min(5, trials // 3)): 2 of 6, 5 of 24;
    #                        {type: halving, min_resource: <steps>, reduction_factor: 3}),
    #                objective: train_mean | eval, eval_episodes: 10, direction: maximize | minimize,
    #                report_every: <env steps between intermediate values>
    # method pbt:    space: (live fields only: learning_rate, ent_coef, clip_coef, target_kl), population: 4,
    #                interval: <env steps>, fraction: 0.25, factors: [0.8, 1.25], resample_probability: 0.25,
    #                init: sample | config | [{learning_rate: 3e-3}, ...] (one a member), sample_seed: 0

Every error is a :class:`~ppo_core.config.ppo_config.ConfigError` naming the key (``space.learning_rate``,
``population``, ...) and what is allowed, raised before any row, study or run exists.
"""

from __future__ import annotations

import difflib
import itertools
import math
import random
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, get_type_hints

from ppo_core.common.paths import check_run_name
from ppo_core.common.untrusted import UntrustedTextError, load_file
from ppo_core.config.form import field_spec
from ppo_core.config.ppo_config import PPOConfig, coerce, read_config_file
from ppo_core.config.presets import get_preset
from ppo_core.config.values import LIVE_FIELDS, ConfigError
from ppo_core.envs.factory import check_config

EXECUTOR_NAMES = ("process", "thread", "ray")
METHODS = ("grid", "random", "optuna", "pbt")
COMMON_KEYS = ("name", "method", "preset", "config", "budget", "seeds", "executor", "max_concurrent", "ray_address")
#: Keys that belong to some methods only (a key given to another method is refused, naming where it belongs).
METHOD_KEYS: dict[str, tuple[str, ...]] = {
    "grid": ("grid",),
    "random": ("random",),
    "space": ("optuna", "pbt"),
    "trials": ("random", "optuna"),
    "sample_seed": ("random", "optuna", "pbt"),
    "sampler": ("optuna",),
    "pruner": ("optuna",),
    "objective": ("optuna",),
    "direction": ("optuna",),
    "eval_episodes": ("optuna",),
    "report_every": ("optuna",),
    "population": ("pbt",),
    "interval": ("pbt",),
    "fraction": ("pbt",),
    "factors": ("pbt",),
    "resample_probability": ("pbt",),
    "init": ("pbt",),
}
SWEEP_KEYS = COMMON_KEYS + tuple(METHOD_KEYS)
SAMPLERS = ("tpe", "random", "cmaes")
PRUNERS = ("median", "halving", "none")
OBJECTIVES = ("train_mean", "eval")
DIRECTIONS = ("maximize", "minimize")
PBT_INITS = ("sample", "config")
MAX_RUNS = 1000  # a typo like a 100-value grid of 5 params must not queue ten billion runs
MAX_POPULATION = 256


# ---------------------------------------------------------------------- the parts of a spec
@dataclass(frozen=True)
class RandomParam:
    """A search dimension: a number range (``log``: uniform in log space) or a list of choices."""

    name: str
    low: float | None = None
    high: float | None = None
    log: bool = False
    choices: tuple[Any, ...] | None = None

    @property
    def is_int(self) -> bool:
        return self.choices is None and field_spec(self.name).kind is int

    def sample(self, rng: random.Random) -> Any:
        if self.choices is not None:
            return self.choices[rng.randrange(len(self.choices))]
        assert self.low is not None and self.high is not None
        if self.log:
            value = math.exp(rng.uniform(math.log(self.low), math.log(self.high)))
        else:
            value = rng.uniform(self.low, self.high)
        return self.clip(value)

    def clip(self, value: float) -> Any:
        """``value`` inside [low, high] (rounded for an int field)."""
        assert self.low is not None and self.high is not None
        if self.is_int:
            return int(min(max(round(value), math.ceil(self.low)), math.floor(self.high)))
        return float(min(max(value, self.low), self.high))

    def describe(self) -> str:
        if self.choices is not None:
            return f"{self.name} in {list(self.choices)}"
        return f"{self.name} in [{self.low:g}, {self.high:g}]" + (" (log)" if self.log else "")


@dataclass(frozen=True)
class Trial:
    """One point of a grid or random search: the swept values; every seed of the sweep runs it."""

    index: int  # 0-based, in the order trials are queued
    params: dict[str, Any]


@dataclass(frozen=True)
class OptunaSettings:
    """method optuna: how the study samples, prunes and scores its trials."""

    space: dict[str, RandomParam]
    trials: int
    sampler: str = "tpe"
    sampler_startup: int = 5  # trials sampled at random before TPE/CMA-ES model the results (RL Zoo: 5)
    pruner: str = "median"
    pruner_startup: int = 5  # median: trials completed before it prunes
    warmup_steps: int = 0  # median: env steps before a trial can be pruned
    min_resource: int | None = None  # halving: env steps of the first rung (None: report_every)
    reduction_factor: int = 3  # halving
    objective: str = "train_mean"
    direction: str = "maximize"
    eval_episodes: int = 10
    report_every: int = 10_000
    sample_seed: int = 0


@dataclass(frozen=True)
class PBTSettings:
    """method pbt: the population and how it exploits (copies) and explores (perturbs)."""

    space: dict[str, RandomParam]
    population: int
    interval: int
    fraction: float = 0.25
    factors: tuple[float, ...] = (0.8, 1.25)
    resample_probability: float = 0.25
    init: str | tuple[dict[str, Any], ...] = "sample"  # or one mapping of starting values per member
    sample_seed: int = 0


@dataclass(frozen=True)
class SweepSpec:
    """A validated sweep file."""

    name: str
    base: PPOConfig  # preset + config + budget, before the searched values
    trials: tuple[Trial, ...]  # grid / random only (optuna asks its trials as it goes; pbt has members)
    seeds: tuple[int, ...]
    executor: str = "process"
    max_concurrent: int = 2
    ray_address: str | None = None
    grid: dict[str, list[Any]] | None = None
    random: dict[str, RandomParam] | None = None
    sample_seed: int = 0
    preset: str | None = None
    source: dict[str, Any] = field(default_factory=dict)  # the file's mapping (a config file inlined): recorded
    method: str = "grid"
    optuna: OptunaSettings | None = None
    pbt: PBTSettings | None = None

    @property
    def params(self) -> list[str]:
        """The searched hyperparameters, in file order."""
        if self.optuna is not None:
            return list(self.optuna.space)
        if self.pbt is not None:
            return list(self.pbt.space)
        return list(self.grid or self.random or {})

    @property
    def num_runs(self) -> int:
        """Runs the search starts (optuna: one per trial; pbt: the first members, before any copy)."""
        if self.optuna is not None:
            return self.optuna.trials
        if self.pbt is not None:
            return self.pbt.population
        return len(self.trials) * len(self.seeds)

    def trial_config(self, trial: Trial) -> PPOConfig:
        return self.base.replace(**trial.params)

    def with_options(self, *, name: str | None = None, executor: str | None = None, max_concurrent: int | None = None,
                     ray_address: str | None = None) -> SweepSpec:
        """The same search with command-line / form overrides of where and how it runs (validated)."""
        data = dict(self.source)
        for key, value in (("name", name), ("executor", executor), ("max_concurrent", max_concurrent),
                           ("ray_address", ray_address)):
            if value is not None:
                data[key] = value
        return parse_sweep(data, default_name=self.name)


# ---------------------------------------------------------------------- reading and validating
def load_sweep_file(path: str | Path) -> SweepSpec:
    """Read and validate a YAML (.yaml/.yml) or JSON sweep file; ConfigError naming the field otherwise."""
    path = Path(path)
    try:
        data = load_file(path, what="the file")  # size, aliases and nesting bounded
    except UntrustedTextError as exc:
        raise ConfigError("sweep", str(path), f"a readable YAML or JSON sweep file ({exc})") from None
    return parse_sweep(data, default_name=path.stem, base_dir=path.parent)


def parse_sweep(data: Any, *, default_name: str = "sweep", base_dir: Path | None = None,
                config_root: Path | None = None) -> SweepSpec:
    """Validate a sweep mapping (see the module docstring) into a :class:`SweepSpec`.

    ``config_root`` is for sweeps typed into a web form: a ``config:`` path is then read only from inside
    that folder (the lab home), and what the file holds is never quoted back (see :func:`_form_config_file`).
    Without it (the CLI, the library), the path is the user's own, relative to ``base_dir``.
    """
    if not isinstance(data, Mapping):
        raise ConfigError("sweep", data, "a mapping with grid, random, space, seeds, ... (see ppo_core/search/spec.py)")
    for key in data:
        if key not in SWEEP_KEYS:
            close = difflib.get_close_matches(str(key), SWEEP_KEYS, n=2)
            hint = f"did you mean {', '.join(close)}? " if close else ""
            raise ConfigError(str(key), data[key], f"unknown sweep key; {hint}known: {', '.join(SWEEP_KEYS)}")
    name = _name(data.get("name"), default_name)
    data = dict(data)
    if isinstance(data.get("config"), str):  # a config file: inline it, so the recorded sweep stands on its own
        path = Path(data["config"])
        if config_root is not None:
            data["config"] = _form_config_file(path, config_root)
        else:
            data["config"] = read_config_file(path if path.is_absolute() or base_dir is None else base_dir / path)
    method = _method(data)
    for key, methods in METHOD_KEYS.items():
        if data.get(key) is not None and method not in methods:
            raise ConfigError(key, data[key], _only_with(key, methods))
    base, preset = _base_config(data)
    executor = data.get("executor", "process")
    if executor not in EXECUTOR_NAMES:
        raise ConfigError("executor", executor, f"one of {', '.join(EXECUTOR_NAMES)}")
    ray_address = data.get("ray_address")
    if ray_address is not None and (not isinstance(ray_address, str) or not ray_address.strip()):
        raise ConfigError("ray_address", ray_address, "a Ray address such as 'ray://head:10001' or 'auto', or null")
    sample_seed = _int("sample_seed", data.get("sample_seed", 0), low=0, high=2**31 - 1)
    common = {"name": name, "base": base, "executor": executor, "ray_address": ray_address.strip() if ray_address
              else None, "sample_seed": sample_seed, "preset": preset, "source": data, "method": method}
    if method == "optuna":
        return _optuna_spec(data, common)
    if method == "pbt":
        return _pbt_spec(data, common)
    return _grid_or_random_spec(data, common)


def _method(data: Mapping[str, Any]) -> str:
    method = data.get("method")
    if method is None:
        if data.get("grid") is not None and data.get("random") is not None:
            raise ConfigError("random", data["random"], "not together with grid: a sweep is a grid or a random search")
        return "random" if data.get("random") is not None else "grid"
    if method not in METHODS:
        raise ConfigError("method", method, f"one of {', '.join(METHODS)}")
    return method


def _only_with(key: str, methods: tuple[str, ...]) -> str:
    if key == "random":
        return "not together with grid: a sweep is a grid or a random search"
    why = " (a grid runs every combination)" if key == "trials" else ""
    return f"only with method {' or '.join(methods)}{why}"


def _grid_or_random_spec(data: Mapping[str, Any], common: dict[str, Any]) -> SweepSpec:
    base: PPOConfig = common["base"]
    grid = _grid(data["grid"]) if data.get("grid") is not None else None
    rand = _space("random", data["random"]) if data.get("random") is not None else None
    trials_count = _int("trials", data.get("trials", 1 if rand is None else None), low=1, high=MAX_RUNS)
    seeds = _seeds(data.get("seeds", [base.seed]))
    max_concurrent = _int("max_concurrent", data.get("max_concurrent", 2), low=1, high=256)
    if grid is not None:
        combos = [dict(zip(grid, values, strict=True)) for values in itertools.product(*grid.values())]
    elif rand is not None:
        rng = random.Random(common["sample_seed"])
        combos = [{p.name: p.sample(rng) for p in rand.values()} for _ in range(trials_count)]
    else:
        combos = [{}]  # only seeds: one trial of the base config
    if len(combos) * len(seeds) > MAX_RUNS:
        raise ConfigError("grid" if grid is not None else "trials", len(combos),
                          f"at most {MAX_RUNS} runs per sweep (trials x seeds = {len(combos)} x {len(seeds)})")
    trials = tuple(Trial(i, combo) for i, combo in enumerate(combos))
    env_ids = {base.env_id}
    for trial in trials:  # every run's config, before anything is queued
        for seed in seeds:
            env_ids.add(base.replace(**trial.params, seed=seed).validate().env_id)
    _check_envs(base, env_ids)
    return SweepSpec(trials=trials, seeds=tuple(seeds), max_concurrent=max_concurrent, grid=grid, random=rand,
                     **common)


def _optuna_spec(data: Mapping[str, Any], common: dict[str, Any]) -> SweepSpec:
    base: PPOConfig = common["base"]
    if data.get("space") is None:
        raise ConfigError("space", None, "the search space: {param: {low, high, log} or [choices]} (required)")
    space = _space("space", data["space"])
    trials = _int("trials", data.get("trials"), low=1, high=MAX_RUNS)
    seeds = _seeds(data.get("seeds", [base.seed]))
    if len(seeds) != 1:
        raise ConfigError("seeds", seeds, "one seed with method optuna (a trial is one run; train the best again "
                          "with more seeds afterwards)")
    max_concurrent = _int("max_concurrent", data.get("max_concurrent", 2), low=1, high=256)
    sampler, sampler_opts = _typed("sampler", data.get("sampler", "tpe"), SAMPLERS, ("startup_trials",))
    pruner, pruner_opts = _typed("pruner", data.get("pruner", "median"), PRUNERS,
                                 {"median": ("startup_trials", "warmup_steps"),
                                  "halving": ("min_resource", "reduction_factor"), "none": ()})
    budget = base.total_timesteps
    report_every = _int("report_every", data.get("report_every", max(base.batch_size, budget // 10)), low=1,
                        high=budget)
    objective = data.get("objective", "train_mean")
    if objective not in OBJECTIVES:
        raise ConfigError("objective", objective, "train_mean (the final 100-episode training mean) or eval (a "
                          "deterministic evaluation of the final checkpoint on env seeds 1,000,000..+eval_episodes-1)")
    direction = data.get("direction", "maximize")
    if direction not in DIRECTIONS:
        raise ConfigError("direction", direction, "maximize or minimize")
    if data.get("eval_episodes") is not None and objective != "eval":
        raise ConfigError("eval_episodes", data["eval_episodes"], "only with objective: eval")
    settings = OptunaSettings(
        space=space, trials=trials, sampler=sampler,
        sampler_startup=_int("sampler.startup_trials", sampler_opts.get("startup_trials", min(5, trials)), low=0,
                             high=MAX_RUNS),
        pruner=pruner,
        pruner_startup=_int("pruner.startup_trials",
                            pruner_opts.get("startup_trials", pruner_startup_default(trials)), low=0, high=MAX_RUNS),
        warmup_steps=_int("pruner.warmup_steps", pruner_opts.get("warmup_steps", 0), low=0, high=budget),
        min_resource=(_int("pruner.min_resource", pruner_opts["min_resource"], low=1, high=budget)
                      if pruner_opts.get("min_resource") is not None else None),
        reduction_factor=_int("pruner.reduction_factor", pruner_opts.get("reduction_factor", 3), low=2, high=100),
        objective=objective, direction=direction,
        eval_episodes=_int("eval_episodes", data.get("eval_episodes", 10), low=1, high=1000),
        report_every=report_every, sample_seed=common["sample_seed"])
    _check_space_configs(base.replace(seed=seeds[0]), space, "space")
    return SweepSpec(trials=(), seeds=tuple(seeds), max_concurrent=max_concurrent, optuna=settings, **common)


def _pbt_spec(data: Mapping[str, Any], common: dict[str, Any]) -> SweepSpec:
    base: PPOConfig = common["base"]
    if data.get("space") is None:
        raise ConfigError("space", None, f"the hyperparameters to perturb, live ones only ({', '.join(LIVE_FIELDS)}): "
                          "{param: {low, high, log} or [choices]} (required)")
    for key in data["space"] if isinstance(data["space"], Mapping) else ():
        if key in LIVE_FIELDS:
            continue
        _check_param(key, data["space"][key])  # an unknown name: its own message, with the close names
        raise ConfigError(f"space.{key}", data["space"][key], f"a live-changeable hyperparameter: one of "
                          f"{', '.join(LIVE_FIELDS)} (PBT changes them while its members train)")
    space = _space("space", data["space"])
    population = _int("population", data.get("population"), low=2, high=MAX_POPULATION)
    max_concurrent = _int("max_concurrent", data.get("max_concurrent", population), low=1, high=256)
    if max_concurrent < population:
        raise ConfigError("max_concurrent", max_concurrent, f"an integer >= population ({population}): PBT compares "
                          "members training side by side")
    budget = base.total_timesteps
    interval = _int("interval", data.get("interval"), low=1, high=budget)
    if interval >= budget:
        raise ConfigError("interval", interval, f"fewer env steps than the budget ({budget}): members are compared "
                          "every interval steps")
    fraction = _number("fraction", data.get("fraction", 0.25), low=0.0, high=0.5, low_open=True)
    factors = data.get("factors", [0.8, 1.25])
    if (not isinstance(factors, list) or not factors
            or any(isinstance(f, bool) or not isinstance(f, (int, float)) or not 0 < f for f in factors)):
        raise ConfigError("factors", factors, "a non-empty list of positive numbers (e.g. [0.8, 1.25])")
    resample = _number("resample_probability", data.get("resample_probability", 0.25), low=0.0, high=1.0)
    init = _pbt_init(data.get("init", "sample"), space, population)
    seeds = _seeds(data.get("seeds", [base.seed + i for i in range(population)]))
    if len(seeds) != population:
        raise ConfigError("seeds", seeds, f"one seed per member: {population} distinct seeds (default: "
                          f"{base.seed}..{base.seed + population - 1})")
    settings = PBTSettings(space=space, population=population, interval=interval, fraction=float(fraction),
                           factors=tuple(float(f) for f in factors), resample_probability=float(resample),
                           init=init, sample_seed=common["sample_seed"])
    _check_space_configs(base, space, "space")
    return SweepSpec(trials=(), seeds=tuple(seeds), max_concurrent=max_concurrent, pbt=settings, **common)


def _pbt_init(init: Any, space: dict[str, RandomParam], population: int) -> str | tuple[dict[str, Any], ...]:
    """``sample``, ``config``, or one mapping of starting values per member (inside the space)."""
    if isinstance(init, str) and init in PBT_INITS:
        return init
    if not isinstance(init, list) or len(init) != population or not all(isinstance(m, Mapping) for m in init):
        raise ConfigError("init", init, f"sample (each member's values drawn from space), config (every member starts "
                          f"from the base config's values) or a list of {population} mappings, one per member")
    hints = get_type_hints(PPOConfig)
    members = []
    for i, values in enumerate(init):
        member = {}
        for name, value in values.items():
            if name not in space:
                raise ConfigError(f"init[{i}].{name}", value, f"one of the space's fields: {', '.join(space)}")
            value = coerce(str(name), hints[str(name)], value)
            param = space[name]
            inside = value in param.choices if param.choices is not None else param.low <= value <= param.high
            if not inside:
                raise ConfigError(f"init[{i}].{name}", value, f"inside the space: {param.describe()}")
            member[str(name)] = value
        members.append(member)
    return tuple(members)


def _typed(key: str, value: Any, names: tuple[str, ...],
           options: tuple[str, ...] | dict[str, tuple[str, ...]]) -> tuple[str, dict[str, Any]]:
    """``value`` as (type, options): a bare name, or a mapping {type: name, option: value, ...}."""
    if isinstance(value, str):
        kind, opts = value, {}
    elif isinstance(value, Mapping) and "type" in value:
        kind, opts = value["type"], {k: v for k, v in value.items() if k != "type"}
    else:
        raise ConfigError(key, value, f"one of {', '.join(names)}, or {{type: <one of them>, <options>}}")
    if kind not in names:
        raise ConfigError(f"{key}.type" if isinstance(value, Mapping) else key, kind, f"one of {', '.join(names)}")
    allowed = options.get(kind, ()) if isinstance(options, dict) else options
    for option in opts:
        if option not in allowed:
            raise ConfigError(f"{key}.{option}", opts[option],
                              f"an option of the {kind} {key}: {', '.join(allowed)}" if allowed
                              else f"no options for {key} {kind}")
    return kind, dict(opts)


def _form_config_file(path: Path, root: Path) -> dict[str, Any]:
    """A ``config:`` file named in a web form: read only from inside ``root`` (symlinks resolved first, so
    one pointing out is refused too), never quoting its contents in an error (the form's user may not read
    the server's files; what a refused file held is not theirs to learn)."""
    root = root.resolve()
    target = (path if path.is_absolute() else root / path).resolve()
    shown = str(path)  # (ConfigError quotes it with a bound)
    if not target.is_relative_to(root):
        raise ConfigError("config", shown, "a config file inside the lab home: a sweep typed into the dashboard "
                          "reads no other file (or write the settings inline, config: {num_envs: 8})")
    try:
        return read_config_file(target)
    except ConfigError:
        raise ConfigError("config", shown, "a readable JSON or YAML mapping of known hyperparameters (check it "
                          "with python -m ppo_core train --config <file>)") from None


def _name(value: Any, default: str) -> str:
    name = default if value is None else value
    try:
        # Run names are <sweep>-t<trial>-seed<seed> / <sweep>-m<member>-g<copy>: room within the 80 allowed.
        check_run_name(name)
        if len(name) > 60:
            raise ValueError
    except (ValueError, TypeError):
        raise ConfigError("name", name, "1-60 letters, digits, '.', '_' or '-', starting with a letter or digit "
                          "(it prefixes the run names)") from None
    return name


def _base_config(data: Mapping[str, Any]) -> tuple[PPOConfig, str | None]:

    preset = data.get("preset")
    base = get_preset(preset) if preset is not None else PPOConfig()
    overrides = data.get("config") or {}
    if not isinstance(overrides, Mapping):
        raise ConfigError("config", overrides, "a mapping of hyperparameter names to values, or a config file path")
    base = base.replace(**overrides)
    if data.get("budget") is not None:
        spec = field_spec("total_timesteps")
        try:
            base = base.replace(total_timesteps=data["budget"])
            base.validate()
        except ConfigError:
            raise ConfigError("budget", data["budget"], f"env steps per run: {spec.range_text()}") from None
    base.validate()
    return base, preset


def _check_param(name: Any, values: Any) -> None:
    try:
        field_spec(str(name))
    except ConfigError as exc:  # an unknown name: say so with the values given and the closest real names
        raise ConfigError(str(name), values, exc.allowed) from None
    if name == "seed":
        raise ConfigError("seed", None, "not a swept hyperparameter: list the seeds under seeds")


def _grid(grid: Any) -> dict[str, list[Any]]:
    if not isinstance(grid, Mapping) or not grid:
        raise ConfigError("grid", grid, "a mapping of hyperparameter names to lists of values")
    hints = get_type_hints(PPOConfig)
    out: dict[str, list[Any]] = {}
    for name, values in grid.items():
        _check_param(name, values)
        if not isinstance(values, list) or not values:
            raise ConfigError(f"grid.{name}", values, "a non-empty list of values")
        out[str(name)] = [coerce(str(name), hints[str(name)], v) for v in values]
    return out


def _space(key: str, space: Any) -> dict[str, RandomParam]:
    """A search space (``random:`` / ``space:``): ranges inside each field's declared range, or choices."""
    if not isinstance(space, Mapping) or not space:
        raise ConfigError(key, space, "a mapping of hyperparameter names to {low, high, log} or [choices]")
    hints = get_type_hints(PPOConfig)
    out: dict[str, RandomParam] = {}
    for name, dist in space.items():
        _check_param(name, dist)
        name = str(name)
        spec = field_spec(name)
        if isinstance(dist, list):
            if not dist:
                raise ConfigError(f"{key}.{name}", dist, "a non-empty list of choices")
            out[name] = RandomParam(name, choices=tuple(coerce(name, hints[name], v) for v in dist))
            continue
        if not isinstance(dist, Mapping) or set(dist) - {"low", "high", "log"} or not {"low", "high"} <= set(dist):
            raise ConfigError(f"{key}.{name}", dist,
                              "{low: number, high: number, log: true|false} or a list of choices")
        if spec.kind not in (int, float):
            raise ConfigError(f"{key}.{name}", dist, f"a list of choices ({name} is not a number)")
        low, high = (coerce(name, hints[name], dist[k]) for k in ("low", "high"))
        log = dist.get("log", False)
        if not isinstance(log, bool):
            raise ConfigError(f"{key}.{name}.log", log, "true or false")
        if low is None or high is None or not low < high:
            raise ConfigError(f"{key}.{name}", dist, "low < high")
        if log and low <= 0:
            raise ConfigError(f"{key}.{name}.low", low, "> 0 with log: true")
        for end, bound in (("low", low), ("high", high)):  # both ends inside the field's own range
            _check_in_range(key, name, end, bound)
        out[name] = RandomParam(name, low=float(low), high=float(high), log=log)
    return out


def _check_in_range(key: str, name: str, end: str, value: float) -> None:
    spec = field_spec(name)
    too_low = spec.low is not None and (value <= spec.low if spec.low_open else value < spec.low)
    too_high = spec.high is not None and (value >= spec.high if spec.high_open else value > spec.high)
    if too_low or too_high:
        where = f"{key}.{name}" if key == "random" else f"{key}.{name}.{end}"  # random's kept as it was
        raise ConfigError(where, value, f"{name} is declared {spec.range_text()}")


def _check_space_configs(base: PPOConfig, space: dict[str, RandomParam], key: str) -> None:
    """Each end and choice of each dimension on the base config (catches e.g. num_minibatches that cannot
    divide the batch), and the env once."""
    env_ids = {base.env_id}
    for param in space.values():
        values = param.choices if param.choices is not None else (param.clip(param.low), param.clip(param.high))
        for value in values:
            try:
                env_ids.add(base.replace(**{param.name: value}).validate().env_id)
            except ConfigError as exc:
                if exc.field_name == param.name:
                    raise ConfigError(f"{key}.{param.name}", value, exc.allowed) from None
                raise
    _check_envs(base, env_ids)


def _check_envs(base: PPOConfig, env_ids: set[str]) -> None:

    for env_id in sorted(env_ids):  # making an env is slow: each distinct one once (env_id may be swept too)
        check_config(base.replace(env_id=env_id))


def _int(name: str, value: Any, *, low: int, high: int) -> int:
    if value is None:
        raise ConfigError(name, value, f"an integer in [{low}, {high}] (required)")
    if isinstance(value, bool) or not isinstance(value, int) or not low <= value <= high:
        raise ConfigError(name, value, f"an integer in [{low}, {high}]")
    return value


def _number(name: str, value: Any, *, low: float, high: float, low_open: bool = False) -> float:
    ok = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value > high or (value <= low if low_open else value < low):
        raise ConfigError(name, value, f"a number in {'(' if low_open else '['}{low:g}, {high:g}]")
    return float(value)


def _seeds(seeds: Any) -> list[int]:
    if isinstance(seeds, int) and not isinstance(seeds, bool):
        seeds = [seeds]
    if not isinstance(seeds, list) or not seeds:
        raise ConfigError("seeds", seeds, "a non-empty list of integers in [0, 2147483647]")
    for seed in seeds:
        if isinstance(seed, bool) or not isinstance(seed, int) or not 0 <= seed <= 2**31 - 1:
            raise ConfigError("seeds", seeds, "a non-empty list of integers in [0, 2147483647]")
    if len(set(seeds)) != len(seeds):
        raise ConfigError("seeds", seeds, "distinct seeds")
    return list(seeds)


def describe_params(params: Mapping[str, Any]) -> str:
    """``lr=0.001, activation=tanh``: values as a log line shows them."""
    return ", ".join(f"{k}={v:g}" if isinstance(v, float) else f"{k}={v}" for k, v in params.items())


def pruner_startup_default(trials: int) -> int:
    """Completed trials before the pruner may prune: a third of the study, 1 to 5. (It was min(5, trials): a
    6-trial median study then pruned at most one trial.)"""
    return max(1, min(5, trials // 3))

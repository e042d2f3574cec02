"""``python -m ppo_core train|resume|eval|list|sweep|export|bundle|store``: headless training and evaluation.

Every hyperparameter flag is generated from :func:`ppo_core.config.field_specs`, so the CLI accepts exactly
what the dashboard's form does, with the same ranges and messages. Runs land in the same store as the
dashboard's (``$PPO_LAB_HOME`` or ``./checkpoints``) and show up there live.

Bad input ends the process with exit code 2 and ONE line on stderr naming the field and what is allowed:
scripts and people both read that line, and a traceback would bury it.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import sys
from collections.abc import Sequence
from pathlib import Path
from types import FrameType
from typing import Any, NoReturn

from ppo_core.config import ConfigError, FieldSpec, PPOConfig, field_specs, read_config_file
from ppo_core.records import BaseSink, CheckpointRecord, EpisodeRecord, EvaluationRecord, TrainResult, UpdateRecord
from ppo_core.untrusted import quote

EXIT_OK = 0
EXIT_RUN_FAILED = 1  # the run itself ended badly (diverged / failed)
EXIT_BAD_INPUT = 2  # argparse's convention for usage errors
EXIT_ABORTED = 130  # a second Ctrl-C: the shell convention for death by SIGINT

#: Checkpoint files tried, in order, when ``eval`` is given a run folder instead of a file.
RUN_DIR_CHECKPOINTS = ("final.pt", "best.pt", "latest.pt")


class BadInput(Exception):
    """Input the user can fix; reported as one line, never as a traceback."""


class _OneLineParser(argparse.ArgumentParser):
    """argparse prints the whole usage block before its error; we print only the error line."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ---------------------------------------------------------------------------------------------- parser
def flag_name(spec: FieldSpec) -> str:
    """The CLI flag of a hyperparameter: ``learning_rate`` -> ``--learning-rate``."""
    return "--" + spec.name.replace("_", "-")


def build_parser(prog: str = "python -m ppo_core") -> argparse.ArgumentParser:
    """The full command line; hyperparameter flags come from the config's field declarations."""
    parser = _OneLineParser(prog=prog, description="PPO Lab: train and evaluate PPO agents.")
    commands = parser.add_subparsers(dest="command", metavar="{train,resume,eval,list,sweep,export,bundle,store}",
                                     parser_class=_OneLineParser)

    train = commands.add_parser(
        "train", help="train a PPO agent headless; prints the final checkpoint's path as its last line",
        description="Train headless. Values are layered: --preset (or the defaults), then --config, then "
                    "the hyperparameter flags, then --set. Ctrl-C stops cleanly (checkpoint saved).")
    from ppo_core.presets import preset_names

    train.add_argument("--preset", metavar="NAME", help=f"start from a named preset: {', '.join(preset_names())}")
    train.add_argument("--config", metavar="FILE", help="JSON or YAML file of hyperparameters")
    train.add_argument("--set", dest="sets", metavar="KEY=VALUE", action="append", default=[],
                       help="set any hyperparameter, e.g. --set learning_rate=3e-4 (repeatable)")
    train.add_argument("--name", help="run name (a folder under the lab home); default: automatic")
    train.add_argument("--no-progress", action="store_true", help="no progress bar (for logs)")
    groups: dict[str, argparse._ArgumentGroup] = {}
    for spec in field_specs():
        group = groups.get(spec.group) or train.add_argument_group(f"{spec.group} hyperparameters")
        groups[spec.group] = group
        flags = [flag_name(spec)] + (["--env"] if spec.name == "env_id" else [])
        help_text = f"{spec.help} Allowed: {spec.range_text()}. Default: {spec.default}."
        group.add_argument(*flags, dest=f"hp_{spec.name}", metavar=_metavar(spec), default=None,
                           help=help_text.replace("%", "%%"),
                           **({"nargs": "?", "const": "true"} if spec.kind is bool else {}))

    from ppo_core import cli_resume

    cli_resume.add_parser(commands)
    evaluate = commands.add_parser(
        "eval", help="deterministic mean ± std return of a checkpoint over fixed seeds",
        description="Evaluate a checkpoint: episode i runs on env seed SEED+i. The result is kept in the lab's "
                    "store, where the dashboard shows it without recomputing.")
    evaluate.add_argument("checkpoint", metavar="CHECKPOINT",
                          help="a .pt file, a run folder, or a run name under the lab home")
    evaluate.add_argument("--episodes", type=int, default=100, help="episodes to run (default 100)")
    evaluate.add_argument("--seed", type=int, default=1_000_000,
                          help="seed of the first episode (default 1000000: with 100 episodes, the standard "
                               "evaluation every page shows, on seeds training never uses)")
    evaluate.add_argument("--stochastic", action="store_true", help="sample actions instead of the mean")
    evaluate.add_argument("--no-progress", action="store_true", help="no progress bar")

    commands.add_parser("list", help="list the runs in the lab home")
    # Listed for --help only: main() hands `sweep ...` / `store ...` to the modules that own their flags.
    commands.add_parser("sweep", help="run a hyperparameter search (grid, random, optuna, pbt) from a YAML/JSON file",
                        add_help=False)
    commands.add_parser("store", help="check, back up or recover the lab's run store (store check|backup|recover)",
                        add_help=False)
    from ppo_core import cli_exports

    cli_exports.add_parsers(commands)
    return parser


def _metavar(spec: FieldSpec) -> str:
    if spec.choices:
        return "{" + ",".join(spec.choices) + "}"
    return {bool: "BOOL", int: "INT", float: "FLOAT", dict: "JSON"}.get(spec.kind, "TEXT")


# ---------------------------------------------------------------------------------------------- config
def config_from_args(args: argparse.Namespace) -> tuple[PPOConfig, list[str]]:
    """The validated config the train flags describe, plus notes for the user (e.g. an env alias)."""
    if args.preset is not None:
        from ppo_core.presets import get_preset

        base = get_preset(args.preset)
    else:
        base = PPOConfig()
    changes: dict[str, Any] = {}
    if args.config is not None:
        changes.update(read_config_file(args.config))
    for spec in field_specs():
        value = getattr(args, f"hp_{spec.name}")
        if value is not None:
            changes[spec.name] = value
    changes.update(parse_sets(args.sets))
    cfg = base.replace(**changes)
    canonical, note = resolve_env(cfg.env_id)
    notes = [note] if note else []
    if canonical != cfg.env_id:
        cfg = cfg.replace(env_id=canonical)
    from ppo_core.envs import check_config  # late: gymnasium; --help stays quick

    check_config(cfg)  # its values and its env
    return cfg, notes


def parse_sets(items: Sequence[str]) -> dict[str, str]:
    """``["lr=1", ...]`` -> ``{"lr": "1"}``; values stay text for config.coerce to judge."""
    out: dict[str, str] = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ConfigError("--set", item, "KEY=VALUE with KEY a hyperparameter name, e.g. learning_rate=3e-4")
        out[key.strip()] = value.strip()
    return out


def resolve_env(env_id: str) -> tuple[str, str | None]:
    """The canonical env id and a note when an old alias was given."""
    from ppo_core.envs import resolve_env_id

    return resolve_env_id(env_id)


# ---------------------------------------------------------------------------------------------- train
class ProgressSink(BaseSink):
    """A tqdm bar over env steps showing SPS and the 100-episode mean return; on stderr, so stdout's last
    line stays the checkpoint path."""

    def __init__(self, total_steps: int, enabled: bool = True) -> None:
        self.total_steps = total_steps
        self.enabled = enabled
        self.bar: Any = None
        self.last_mean: float | None = None
        self.last_eval: float | None = None

    def on_start(self, config: dict[str, Any], run_dir: Path, resumed_from_step: int) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        self.bar = tqdm(total=self.total_steps, initial=resumed_from_step, unit="step", unit_scale=True,
                        dynamic_ncols=True, mininterval=0.5, file=sys.stderr, desc=Path(run_dir).name)

    def on_episodes(self, episodes: list[EpisodeRecord]) -> None:
        pass

    def on_update(self, record: UpdateRecord) -> None:
        if self.bar is None:
            return
        self.bar.update(max(0, min(record.global_step, self.total_steps) - self.bar.n))
        if record.mean_return_100 is not None:
            self.last_mean = record.mean_return_100
        postfix = {"sps": f"{record.sps:.0f}"}
        if self.last_mean is not None:
            postfix["mean_return_100"] = f"{self.last_mean:.1f}"
        if self.last_eval is not None:
            postfix["eval_mean"] = f"{self.last_eval:.1f}"
        self.bar.set_postfix(postfix, refresh=False)

    def on_evaluation(self, record: EvaluationRecord) -> None:
        self.last_eval = record.mean

    def on_checkpoint(self, record: CheckpointRecord) -> None:
        pass

    def on_end(self, result: TrainResult) -> None:
        self.close()

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class HealthReport(BaseSink):
    """Health signals as they happen (a stderr line above the bar) and again next to the run's status line."""

    def __init__(self) -> None:
        self.lines: list[str] = []

    def on_event(self, kind: str, message: str, global_step: int, data: dict[str, Any]) -> None:
        if kind != "health":
            return
        line = f"health: {message} (step {global_step})"
        self.lines.append(line)
        from tqdm import tqdm

        tqdm.write(line, file=sys.stderr)  # clears and redraws the progress bar around the line


class SignalStopControl:
    """Ctrl-C (or SIGTERM) asks the trainer to stop at the next vector step; a second Ctrl-C aborts."""

    def __init__(self) -> None:
        self.stop = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> SignalStopControl:
        for sig in (signal.SIGINT, signal.SIGTERM):
            self._previous[sig] = signal.signal(sig, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for sig, handler in self._previous.items():
            signal.signal(sig, handler)

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        if self.stop:  # the user insists: give up on the clean stop
            raise KeyboardInterrupt
        self.stop = True
        print("\nstopping: saving a checkpoint (Ctrl-C again to abort without one)", file=sys.stderr)

    def stop_requested(self) -> bool:
        return self.stop

    def take_changes(self) -> dict[str, float | None]:
        return {}


def create_cli_run(cfg: PPOConfig, name: str | None) -> tuple[Path, int]:
    """Record the run in the store (source 'cli') so the dashboard lists it; return (home, run id).

    A bad or taken name is the user's to fix, so it raises BadInput here, before any training starts.
    """
    from ppo_core.paths import check_run_name, lab_home, run_dir
    from ppo_core.store import RunStore, StoreReadOnlyError

    home = lab_home()
    store = RunStore(home)
    try:
        if name is not None:
            check_run_name(name)
        name = name or auto_run_name(store, cfg)
        if store.read_only:
            raise StoreReadOnlyError(store.path)
        folder = run_dir(home, name)
        made = not folder.exists()
        try:  # before the row: a folder that cannot be made must not leave a "failed" run behind (issue 21)
            folder.mkdir(exist_ok=True)
        except OSError as exc:
            raise BadInput(f"cannot create the run folder {folder} ({exc.strerror or exc}): make {home} "
                           "writable or set PPO_LAB_HOME to another folder") from None
        try:
            return home, store.create_run(cfg, name, source="cli")
        except BaseException:  # e.g. the name is taken: leave no empty folder of ours behind
            if made:
                with contextlib.suppress(OSError):
                    folder.rmdir()
            raise
    except ValueError as exc:  # StoreError is a ValueError too
        raise BadInput(str(exc)) from None
    finally:
        store.close()


def execute_cli_run(home: Path, run_id: int, control: SignalStopControl, sinks: Sequence[BaseSink]) -> TrainResult:
    """Train the stored run in this process, exactly as a dashboard worker would (same bookkeeping)."""
    from ppo_core.runs import execute_run

    return execute_run(home, run_id, control=control, extra_sinks=tuple(sinks))


def auto_run_name(store: Any, cfg: PPOConfig) -> str:
    """``<env>-cli-<UTC time>``, with a counter if a run of that name exists (two CLI runs in one second)."""
    import re
    import time

    env = re.sub(r"[^A-Za-z0-9._-]+", "_", cfg.env_id).strip("._-") or "run"  # 'ALE/Pong-v5' has a '/'
    base = f"{env}-cli-{time.strftime('%Y%m%d-%H%M%S', time.gmtime())}"[:76]
    name, counter = base, 1
    while store.find_run(name) is not None:
        counter += 1
        name = f"{base}-{counter}"
    return name


def cmd_train(args: argparse.Namespace) -> int:
    try:
        cfg, notes = config_from_args(args)
    except (ConfigError, ValueError) as exc:
        raise BadInput(str(exc)) from None
    for note in notes:
        print(f"note: {note}", file=sys.stderr)
    import torch

    torch.set_num_threads(1)  # one core per run: the dashboard and other runs share the machine
    home, run_id = create_cli_run(cfg, args.name)
    return train_and_report(home, run_id, cfg.total_timesteps, progress=not args.no_progress)


def train_and_report(home: Path, run_id: int, total_steps: int, *, progress: bool = True) -> int:
    """Execute stored run ``run_id`` here (train, resume) and print how it ended; returns the exit code.

    A fault that leaves the run resumable (a full disk, a lost second worker) is its status line and one
    sentence saying how to resume, never a traceback (issue 21)."""
    from ppo_core.atomic import NoSpaceError
    from ppo_core.processes import ProcessLost

    bar = ProgressSink(total_steps, enabled=progress)
    health = HealthReport()
    with SignalStopControl() as control:
        try:
            result = execute_cli_run(home, run_id, control, [bar, health])
        except KeyboardInterrupt:  # the second Ctrl-C; execute_run has recorded the run as interrupted
            print("aborted without a final checkpoint", file=sys.stderr)
            return EXIT_ABORTED
        except (ProcessLost, NoSpaceError):  # recorded "interrupted" with its sentence by execute_run
            bar.close()
            print_resumable(home, run_id)
            return EXIT_RUN_FAILED
        finally:
            bar.close()  # a crash's traceback must not be interleaved with a half-drawn bar
    for line in health.lines:  # the last lines say what the watchdog saw; the status line names a fatal one
        print(line)
    print(f"run {result.run_dir.name}: {result.status} at step {result.global_step}"
          + (f" ({result.message})" if result.message else ""))
    if result.final_checkpoint is None:
        print(f"error: no checkpoint was written ({result.status})", file=sys.stderr)
        return EXIT_RUN_FAILED
    print(Path(result.final_checkpoint).resolve())
    return EXIT_OK if result.status in ("completed", "stopped") else EXIT_RUN_FAILED


def print_resumable(home: Path, run_id: int) -> None:
    """The status line of a run that ended resumable, and the command that resumes it."""
    from ppo_core.store import RunStore

    store = RunStore(home)
    try:
        run = store.get_run(run_id)
    finally:
        store.close()
    print(f"run {run['name']}: {run['status']} at step {run['global_step']} ({run['message']})")
    print(f"error: run {run['name']} is {run['status']}: {run['message']} (`python -m ppo_core resume {run['name']}` "
          "continues it)", file=sys.stderr)


# ---------------------------------------------------------------------------------------------- eval
def resolve_checkpoint(arg: str) -> Path:
    """A checkpoint file from a path, a run folder, or a run name under the lab home."""
    path = Path(arg).expanduser()
    if not path.exists():
        from ppo_core.paths import lab_home

        candidate = lab_home() / arg
        if candidate.is_dir() and not Path(arg).is_absolute():
            path = candidate
    if path.is_dir():
        for file_name in RUN_DIR_CHECKPOINTS:
            if (path / file_name).is_file():
                return (path / file_name).resolve()
        raise BadInput(f"checkpoint={quote(arg)} is not allowed: the folder holds none of "
                       f"{', '.join(RUN_DIR_CHECKPOINTS)}")
    if not path.is_file():
        raise BadInput(f"checkpoint={quote(arg)} is not allowed: no such file (give a .pt file, a run folder or a "
                       "run name)")
    return path.resolve()


def cmd_eval(args: argparse.Namespace) -> int:
    from ppo_core.evaluation import MAX_EPISODES

    if not 1 <= args.episodes <= MAX_EPISODES:
        raise BadInput(f"episodes={args.episodes} is not allowed: an integer in [1, {MAX_EPISODES}]")
    if not 0 <= args.seed <= 2**31 - 1:
        raise BadInput(f"seed={args.seed} is not allowed: an integer in [0, {2**31 - 1}]")
    path = resolve_checkpoint(args.checkpoint)
    import torch

    torch.set_num_threads(1)
    from ppo_core.policy import load_policy

    try:  # loaded here to turn a bad file into one line of bad input (evaluate_and_keep loads its own)
        policy = load_policy(path)
    except (ValueError, OSError, KeyError) as exc:  # CheckpointError is a ValueError
        raise BadInput(f"checkpoint={str(path)!r} is not allowed: {exc}") from None
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.episodes, unit="episode", file=sys.stderr, mininterval=0.5, desc="eval")
    from ppo_core.kept_evaluations import as_result, evaluate_and_keep
    from ppo_core.paths import lab_home
    from ppo_core.runs.liveness import mark_abandoned_runs
    from ppo_core.store import RunStore, StoreReadOnlyError

    store = RunStore(lab_home())  # kept: the dashboard shows this score without recomputing it
    if store.read_only:
        store.close()
        raise StoreReadOnlyError(store.path)
    mark_abandoned_runs(store)
    try:
        row = evaluate_and_keep(store, path, episodes=args.episodes, seed=args.seed,
                                deterministic=not args.stochastic, source="cli",
                                progress=(lambda done, total: bar.update(done - bar.n)) if bar else None)
    finally:
        if bar is not None:
            bar.close()
        store.close()
    from ppo_core.results import evaluation_label, evaluation_sentence, is_standard

    print(f"{policy.env_id} {path}")
    print(f"{evaluation_label(row)}: "
          f"{evaluation_sentence(row['mean'], int(row['global_step']), policy.env_id, standard=is_standard(row))}")
    print(as_result(row).summary())  # the last line, as scripts read it
    return EXIT_OK


# ---------------------------------------------------------------------------------------------- list
def cmd_list(args: argparse.Namespace) -> int:
    """One line per run in the store, newest first (CLI and dashboard runs alike)."""
    from ppo_core.paths import lab_home
    from ppo_core.runs.liveness import mark_abandoned_runs
    from ppo_core.store import RunStore

    home = lab_home()
    store = RunStore(home)
    try:
        if store.read_only:  # shown as it is, said once
            print(f"note: the run store {store.path} is read-only: listed as it is (a run whose process died "
                  "may still say running)", file=sys.stderr)
        else:
            mark_abandoned_runs(store)  # a run whose process was killed is interrupted, not "running" forever
        runs = store.list_runs()
        from ppo_core.results import run_results

        results = run_results(store, runs)
    finally:
        store.close()
    if not runs:
        print(f"no runs in {home}")
    for run in runs:
        print(f"{run_line(run)}  {results[run['id']].text}")
    return EXIT_OK


def run_line(run: dict[str, Any]) -> str:
    """``  3  my-run  completed  Pendulum-v1  step 4096/4096  mean_return_100 -1200.5  (cli)``."""
    mean = run.get("last_mean_return")
    parts = [f"{run['id']:>4}", run["name"], run["status"], run["env_id"],
             f"step {run.get('global_step') or 0}/{run.get('total_timesteps') or '?'}",
             f"mean_return_100 {mean:.1f}" if mean is not None else "", f"({run.get('source', '?')})"]
    return "  ".join(p for p in parts if p)


# ---------------------------------------------------------------------------------------------- export, bundle
def _exports(args: argparse.Namespace) -> int:
    """``export`` / ``bundle`` (ppo_core.cli_exports): a bad checkpoint, path or option is one line of bad input."""
    from ppo_core import cli_exports
    from ppo_core.checkpoint import load_checkpoint

    checkpoint = resolve_checkpoint(args.checkpoint)
    command = cli_exports.cmd_export if args.command == "export" else cli_exports.cmd_bundle
    try:
        load_checkpoint(checkpoint)  # a bad file is refused before any progress bar is drawn
        return command(args, checkpoint)
    except ValueError as exc:  # CheckpointError, ExportError, BundleError: one sentence each
        raise BadInput(str(exc)) from None


# ---------------------------------------------------------------------------------------------- main
def main(argv: Sequence[str] | None = None, prog: str = "python -m ppo_core") -> int:
    """Entry point of ``python -m ppo_core`` (and of ``ppo-lab``, whose name is ``prog``); returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["sweep"]:
        from ppo_core.search.cli import sweep_main

        return sweep_main(argv[1:])
    if argv[:1] == ["store"]:
        from ppo_core.store_backup import store_main

        return store_main(argv[1:])
    parser = build_parser(prog)
    args = parser.parse_args(argv)
    from ppo_core.cli_resume import cmd_resume

    handlers = {"train": cmd_train, "resume": cmd_resume, "eval": cmd_eval, "list": cmd_list, "export": _exports,
                "bundle": _exports}
    if args.command not in handlers:
        parser.error("choose a command: train, resume, eval, list, sweep, export, bundle or store")
    from ppo_core.atomic import NoSpaceError
    from ppo_core.paths import LabHomeError
    from ppo_core.store import StoreError

    try:
        return handlers[args.command](args)
    except (BadInput, ConfigError, StoreError, LabHomeError) as exc:  # damaged, read-only, odd paths
        message = " ".join(str(exc).split())  # one line, whatever the message held
        print(f"error: {message}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except NoSpaceError as exc:  # the run (if any) is recorded interrupted and resumes from its last checkpoint
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_RUN_FAILED
    except KeyboardInterrupt:  # Ctrl-C before training started (imports, setup) or during eval: nothing to save
        print("\naborted", file=sys.stderr)
        return EXIT_ABORTED

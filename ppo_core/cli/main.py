"""``python -m ppo_core train|resume|eval|list|sweep|export|bundle|store``: headless training and evaluation.

Every hyperparameter flag is generated from :func:`ppo_core.config.ppo_config.field_specs`, so the CLI accepts exactly
what the dashboard's form does, with the same ranges and messages. Runs land in the same store as the
dashboard's (``$PPO_LAB_HOME`` or ``./checkpoints``) and show up there live.

Bad input ends the process with exit code 2 and ONE line on stderr naming the field and what is allowed:
scripts and people both read that line, and a traceback would bury it.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ppo_core.cli import exports as cli_exports
from ppo_core.cli import resume as cli_resume
from ppo_core.cli.common import (
    EXIT_ABORTED,
    EXIT_BAD_INPUT,
    EXIT_OK,
    EXIT_RUN_FAILED,
    RUN_DIR_CHECKPOINTS,
    BadInput,
    OneLineParser,
    _metavar,
    flag_name,
)
from ppo_core.cli.resume import cmd_resume
from ppo_core.cli.train import (
    cmd_train,
)
from ppo_core.common.atomic import NoSpaceError
from ppo_core.common.paths import LabHomeError, lab_home
from ppo_core.common.untrusted import quote
from ppo_core.config.ppo_config import ConfigError, field_specs
from ppo_core.config.presets import preset_names
from ppo_core.search.cli import sweep_main
from ppo_core.sharing.evaluation import MAX_EPISODES
from ppo_core.sharing.kept_evaluations import as_result, evaluate_and_keep
from ppo_core.sharing.policy import load_policy
from ppo_core.sharing.results import evaluation_label, evaluation_sentence, is_standard, run_results
from ppo_core.store.backup import store_main
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.store.liveness import mark_abandoned_runs
from ppo_core.store.run_store import RunStore, StoreError, StoreReadOnlyError


def build_parser(prog: str = "python -m ppo_core") -> argparse.ArgumentParser:
    """The full command line; hyperparameter flags come from the config's field declarations."""
    parser = OneLineParser(prog=prog, description="PPO Lab: train and evaluate PPO agents.")
    commands = parser.add_subparsers(dest="command", metavar="{train,resume,eval,list,sweep,export,bundle,store}",
                                     parser_class=OneLineParser)

    train = commands.add_parser(
        "train", help="train a PPO agent headless; prints the final checkpoint's path as its last line",
        description="Train headless. Values are layered: --preset (or the defaults), then --config, then "
                    "the hyperparameter flags, then --set. Ctrl-C stops cleanly (checkpoint saved).")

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

    cli_exports.add_parsers(commands)
    return parser


# ---------------------------------------------------------------------------------------------- eval
def resolve_checkpoint(arg: str) -> Path:
    """A checkpoint file from a path, a run folder, or a run name under the lab home."""
    path = Path(arg).expanduser()
    if not path.exists():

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

    if not 1 <= args.episodes <= MAX_EPISODES:
        raise BadInput(f"episodes={args.episodes} is not allowed: an integer in [1, {MAX_EPISODES}]")
    if not 0 <= args.seed <= 2**31 - 1:
        raise BadInput(f"seed={args.seed} is not allowed: an integer in [0, {2**31 - 1}]")
    path = resolve_checkpoint(args.checkpoint)
    import torch

    torch.set_num_threads(1)

    try:  # loaded here to turn a bad file into one line of bad input (evaluate_and_keep loads its own)
        policy = load_policy(path)
    except (ValueError, OSError, KeyError) as exc:  # CheckpointError is a ValueError
        raise BadInput(f"checkpoint={str(path)!r} is not allowed: {exc}") from None
    bar = None
    if not args.no_progress:
        from tqdm import tqdm

        bar = tqdm(total=args.episodes, unit="episode", file=sys.stderr, mininterval=0.5, desc="eval")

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

    print(f"{policy.env_id} {path}")
    print(f"{evaluation_label(row)}: "
          f"{evaluation_sentence(row['mean'], int(row['global_step']), policy.env_id, standard=is_standard(row))}")
    print(as_result(row).summary())  # the last line, as scripts read it
    return EXIT_OK


# ---------------------------------------------------------------------------------------------- list
def cmd_list(args: argparse.Namespace) -> int:
    """One line per run in the store, newest first (CLI and dashboard runs alike)."""

    home = lab_home()
    store = RunStore(home)
    try:
        if store.read_only:  # shown as it is, said once
            print(f"note: the run store {store.path} is read-only: listed as it is (a run whose process died "
                  "may still say running)", file=sys.stderr)
        else:
            mark_abandoned_runs(store)  # a run whose process was killed is interrupted, not "running" forever
        runs = store.list_runs()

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
    """``export`` / ``bundle`` (ppo_core.cli.exports): a bad checkpoint, path or option is one line of bad input."""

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

        return sweep_main(argv[1:])
    if argv[:1] == ["store"]:

        return store_main(argv[1:])
    parser = build_parser(prog)
    args = parser.parse_args(argv)

    handlers = {"train": cmd_train, "resume": cmd_resume, "eval": cmd_eval, "list": cmd_list, "export": _exports,
                "bundle": _exports}
    if args.command not in handlers:
        parser.error("choose a command: train, resume, eval, list, sweep, export, bundle or store")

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

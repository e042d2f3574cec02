"""``ppo-lab``: the installed command. ``ppo-lab train|eval|list|sweep|export|bundle|store ...`` is exactly
``python -m ppo_core ...`` (:func:`ppo_core.cli.main`); ``ppo-lab dashboard [streamlit flags]`` serves the
dashboard the wheel carries.

The dashboard's files (``app.py``, ``pages/``, ``.streamlit/config.toml``) stay at the repository root, where
``streamlit run app.py`` finds them; the wheel installs them as the folder ``ppo_lab_app/`` (see
pyproject.toml). Streamlit runs as its own program (``python -m streamlit run <that app.py>``), so ppo_core
never imports Streamlit. It reads the ``.streamlit/config.toml`` beside the script (Streamlit's script-level
config), and keeps the caller's working directory, so the default lab home is ``./checkpoints`` of the
folder it was started in, as for ``ppo-lab train``, and ``PPO_LAB_HOME`` works the same for both.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

from ppo_core.cli.main import main as cli_main
from ppo_core.cli.parser import build_parser
from ppo_core.common.paths import lab_home

PROG = "ppo-lab"
#: The address the dashboard binds to unless the caller passes ``--server.address``: it can start processes
#: and delete runs, so it is local only by default (the same as the shipped config.toml says).
DEFAULT_ADDRESS = "127.0.0.1"
APP_PACKAGE = "ppo_lab_app"
DASHBOARD_HELP = "serve the dashboard (Streamlit) on http://127.0.0.1:8501; extra flags go to `streamlit run`"


def app_script() -> Path:
    """The dashboard's entry script: the installed ``ppo_lab_app/app.py``, or ``app.py`` of the checkout this
    ppo_core was imported from (``python -m ppo_core.cli.lab_command dashboard`` in a clone)."""
    spec = importlib.util.find_spec(APP_PACKAGE)  # a folder without __init__.py: a namespace package
    for folder in (spec.submodule_search_locations or []) if spec is not None else []:
        if (Path(folder) / "app.py").is_file():
            return Path(folder) / "app.py"
    checkout = Path(__file__).resolve().parents[2] / "app.py"
    if checkout.is_file():
        return checkout
    raise FileNotFoundError(f"the dashboard's app.py is not installed (no {APP_PACKAGE}/app.py): reinstall ppo-lab")


def dashboard_command(extra: Sequence[str]) -> list[str]:
    """``python -m streamlit run <app.py> --server.address 127.0.0.1 <extra>``; a later flag wins in
    Streamlit's command line, so ``--server.address 0.0.0.0`` in ``extra`` overrides the default."""
    return [sys.executable, "-m", "streamlit", "run", str(app_script()), "--server.address", DEFAULT_ADDRESS,
            *extra]


def dashboard_main(argv: Sequence[str]) -> int:
    """Start Streamlit on the installed app and hand it this process (POSIX) or wait for it (elsewhere)."""
    if argv[:1] in (["-h"], ["--help"]):
        print(f"usage: {PROG} dashboard [STREAMLIT FLAGS ...]\n\n{DASHBOARD_HELP}.\n"
              "The lab home is $PPO_LAB_HOME, else ./checkpoints. Examples:\n"
              f"  {PROG} dashboard --server.port 8600\n"
              f"  PPO_LAB_PASSWORD=... {PROG} dashboard --server.address 0.0.0.0   (serve a team: set a password)\n"
              "All flags: python -m streamlit run --help")
        return 0
    if importlib.util.find_spec("streamlit") is None:
        print(f"{PROG}: error: the dashboard needs Streamlit, which is not installed (pip install ppo-lab)",
              file=sys.stderr)
        return 2
    try:
        command = dashboard_command(argv)
    except FileNotFoundError as exc:
        print(f"{PROG}: error: {exc}", file=sys.stderr)
        return 2

    print(f"{PROG}: serving {command[4]} (lab home {lab_home()})", file=sys.stderr, flush=True)
    sys.stdout.flush()
    if os.name == "posix":
        # Replace this process: Ctrl-C, SIGTERM from a service manager and the exit code are Streamlit's own,
        # with no idle parent in between that would have to forward them.
        os.execv(sys.executable, command)
    return subprocess.call(command)


def build_help_parser() -> argparse.ArgumentParser:
    """The CLI's parser renamed ``ppo-lab`` with ``dashboard`` added: the top-level ``--help``."""

    parser = build_parser(PROG)
    parser.prog = PROG
    parser.description = "PPO Lab: train, evaluate, export and watch PPO agents."
    commands = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    commands.add_parser("dashboard", help=DASHBOARD_HELP, add_help=False)
    commands.metavar = "{" + ",".join(commands.choices) + "}"
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``ppo-lab`` console script; returns the exit code."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["dashboard"]:
        return dashboard_main(argv[1:])
    if not argv or argv[0] in ("-h", "--help"):
        parser = build_help_parser()
        if not argv:
            parser.print_usage(sys.stderr)
            print(f"{PROG}: error: choose a command (see {PROG} --help)", file=sys.stderr)
            return 2
        parser.print_help()
        return 0

    return cli_main(argv, prog=PROG)


if __name__ == "__main__":
    raise SystemExit(main())

"""What every command of the CLI shares: exit codes, the one-line bad-input error, the one-line parser.
"""

from __future__ import annotations

import argparse
from typing import NoReturn

from ppo_core.config.values import FieldSpec

EXIT_OK = 0


EXIT_RUN_FAILED = 1  # the run itself ended badly (diverged / failed)


EXIT_BAD_INPUT = 2  # argparse's convention for usage errors


EXIT_ABORTED = 130  # a second Ctrl-C: the shell convention for death by SIGINT


#: Checkpoint files tried, in order, when ``eval`` is given a run folder instead of a file.
RUN_DIR_CHECKPOINTS = ("final.pt", "best.pt", "latest.pt")


class BadInput(Exception):
    """Input the user can fix; reported as one line, never as a traceback."""


class OneLineParser(argparse.ArgumentParser):
    """argparse prints the whole usage block before its error; we print only the error line."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_BAD_INPUT, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


# ---------------------------------------------------------------------------------------------- parser
def flag_name(spec: FieldSpec) -> str:
    """The CLI flag of a hyperparameter: ``learning_rate`` -> ``--learning-rate``."""
    return "--" + spec.name.replace("_", "-")


def metavar(spec: FieldSpec) -> str:
    if spec.choices:
        return "{" + ",".join(spec.choices) + "}"
    return {bool: "BOOL", int: "INT", float: "FLOAT"}.get(spec.kind, "TEXT")

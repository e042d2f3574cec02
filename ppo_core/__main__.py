"""``python -m ppo_core``: see :mod:`ppo_core.cli.main`."""

from ppo_core.cli.main import main

# Guarded: a spawned child process (workers=2's second process, a run manager's worker) re-imports the main
# module, and must not start the command line over inside itself.
if __name__ == "__main__":
    raise SystemExit(main())

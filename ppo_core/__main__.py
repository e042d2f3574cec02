"""``python -m ppo_core``: see :mod:`ppo_core.cli`."""

from ppo_core.cli import main

raise SystemExit(main())

"""The demo agent shipped inside the package: a LunarLanderContinuous lander there is to watch from the first start.

Its files live in ``ppo_core/demo_agent/`` (package data, produced by ``scripts/make_demo_agent.py``) and are
found next to this module, so they work from a checkout and from an installed wheel alike. They are
read-only: pages list the demo apart from the user's runs and never delete it. Nothing heavy is imported here.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from ppo_core.sharing.bundle import keep_evaluation_document

DEMO_FOLDER = Path(__file__).resolve().parents[1] / "demo_agent"
CHECKPOINT_NAME = "lunar_lander_fast.pt"
CARD_NAME = "card.md"
EVALUATION_NAME = "evaluation.json"
#: How pages label it (never a run name: run names cannot contain spaces or ':').
DEMO_LABEL = "Demo: LunarLanderContinuous-v3 (fast preset)"
#: The checkpoint_kind its evaluation is kept under in a store.
DEMO_KIND = "demo"


def demo_folder() -> Path:
    """The folder holding the demo's checkpoint, card and evaluation."""
    return DEMO_FOLDER


def demo_checkpoint_path() -> Path:
    """The demo's checkpoint file (load it with ``load_policy``; never write to it)."""
    return DEMO_FOLDER / CHECKPOINT_NAME


def demo_card_path() -> Path:
    """The demo's model card (markdown: seed, command, training steps and time, evaluation)."""
    return DEMO_FOLDER / CARD_NAME


def demo_available() -> bool:
    """False only in a broken install that lost the package data (pages then simply do not list it)."""
    return demo_checkpoint_path().is_file()


def demo_evaluation() -> dict[str, Any]:
    """The recorded deterministic evaluation on env seeds 0-99 (``ppo_core.sharing.bundle`` evaluation format)."""
    return json.loads((DEMO_FOLDER / EVALUATION_NAME).read_text(encoding="utf-8"))


def is_demo(path: str | Path) -> bool:
    """True when ``path`` is the shipped demo checkpoint (pages: read-only, no Delete button)."""
    try:
        return Path(path).resolve() == demo_checkpoint_path().resolve()
    except OSError:
        return False


def keep_demo_evaluation(store: Any) -> int:
    """Keep the recorded evaluation in ``store`` (once; matched by the file's SHA-256), so every page that
    reads kept evaluations shows the demo's score without evaluating it again. Returns its id."""

    return keep_evaluation_document(store, demo_checkpoint_path(), demo_evaluation(), checkpoint_kind=DEMO_KIND)

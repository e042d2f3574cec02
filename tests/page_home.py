"""The lab home a dashboard page test (AppTest) runs against, and the cleanup after it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest


def page_lab_home(folder: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """$PPO_LAB_HOME at ``folder`` (headless rendering) for the test, then the run manager a page started there shut
    down, so no worker outlives the test. For a fixture to ``yield from``."""
    monkeypatch.setenv("PPO_LAB_HOME", str(folder))
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    yield folder
    from ppo_core.runs.manager import _managers

    manager = _managers.get(folder.resolve())
    if manager is not None:
        manager.shutdown(timeout=20)

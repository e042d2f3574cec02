"""Shared test setup: headless rendering, and runs under a temporary lab home."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

# Before pygame/gymnasium are imported by any test: render without a display.
os.environ.setdefault("SDL_VIDEODRIVER", "dummy")


@pytest.fixture
def lab_home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """$PPO_LAB_HOME pointed at a fresh folder, so nothing lands in ./checkpoints."""
    home = tmp_path / "lab"
    monkeypatch.setenv("PPO_LAB_HOME", str(home))
    yield home


@pytest.fixture
def home(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Path]:
    """The lab home of the dashboard's page tests (AppTest): $PPO_LAB_HOME at a fresh folder, and the run
    manager a page started there shut down afterwards. (Modules with a ``home`` fixture of their own use theirs.)"""
    monkeypatch.setenv("PPO_LAB_HOME", str(tmp_path))
    monkeypatch.setenv("SDL_VIDEODRIVER", "dummy")
    yield tmp_path
    from ppo_core.runs.manager import _managers

    manager = _managers.get(tmp_path.resolve())
    if manager is not None:
        manager.shutdown(timeout=20)

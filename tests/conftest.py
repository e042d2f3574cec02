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

"""Shared test setup: headless rendering, and runs under a temporary lab home."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.page_home import page_lab_home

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
    yield from page_lab_home(tmp_path, monkeypatch)


@pytest.hookimpl(tryfirst=True)  # before pytest-xdist's own hook turns the groups into its work units
def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Keep each test module on one pytest-xdist worker (scripts/test.sh runs ``--dist loadgroup``), so its
    module fixtures (a dashboard server, a trained run) are made once and its tests keep their order. A module
    of long tests that share nothing sets ``SPREAD_OVER_WORKERS = True`` so that its tests go to whichever
    worker is free. Modules with the most slow and browser tests are handed out first, so that the last minutes
    are the many short tests filling both workers rather than one long module holding one worker alone (the
    spread modules' long runs go first of all)."""
    weight: dict[str, int] = {}
    for item in items:
        heavy = item.get_closest_marker("slow") is not None or item.get_closest_marker("e2e") is not None
        spread = getattr(getattr(item, "module", None), "SPREAD_OVER_WORKERS", False)
        path = item.nodeid.split("::")[0]
        weight[path] = weight.get(path, 0) + heavy + 1000 * spread
    items.sort(key=lambda item: -weight[item.nodeid.split("::")[0]])  # stable: each module's own order stays
    for item in items:
        module = getattr(item, "module", None)
        if module is None or getattr(module, "SPREAD_OVER_WORKERS", False) or item.get_closest_marker("xdist_group"):
            continue
        item.add_marker(pytest.mark.xdist_group(module.__name__))

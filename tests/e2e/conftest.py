"""Fixtures of the browser tests: one real dashboard server and one real Chromium per test module.

The server gets a fresh PPO_LAB_HOME so the tests never see (or touch) anyone's real runs, and it leads
its own process group so that tearing it down also ends the training workers it started.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, BrowserContext, Page, sync_playwright

from ppo_core.store.run_store import RunStore

from .helpers import CHROMIUM, CHROMIUM_ARGS, CHROMIUM_MISSING, StreamlitServer, screenshot, start_streamlit


@pytest.fixture(scope="session", autouse=True)
def chromium_found() -> None:
    """Every browser test needs Chromium: skipped with the one sentence that says how to get it, except in CI
    (``CI`` set), where scripts/test.sh installs it and a missing browser must turn the run red, not skip."""
    if CHROMIUM is None:
        if os.environ.get("CI"):
            pytest.fail(CHROMIUM_MISSING)
        pytest.skip(CHROMIUM_MISSING)


@pytest.fixture(scope="module")
def e2e_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The server's PPO_LAB_HOME: a fresh folder, so the tests never see or touch real runs."""
    return tmp_path_factory.mktemp("ppo_lab_home")


@pytest.fixture(scope="module")
def server(e2e_home: Path) -> Iterator[StreamlitServer]:
    running = start_streamlit(e2e_home, e2e_home.with_name(f"{e2e_home.name}-streamlit.log"))
    try:
        yield running
    finally:
        running.stop()


@pytest.fixture(scope="module")
def run_store(server: StreamlitServer) -> Iterator[RunStore]:
    """The server's own store, opened by the test process to check what the UI claims."""
    store = RunStore(server.home)
    try:
        yield store
    finally:
        store.close()


@pytest.fixture(scope="module")
def browser() -> Iterator[Browser]:
    with sync_playwright() as playwright:
        chromium = playwright.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
        try:
            yield chromium
        finally:
            chromium.close()


@pytest.fixture(scope="module")
def context(browser: Browser) -> Iterator[BrowserContext]:
    ctx = browser.new_context(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
    # Generous but bounded: the 2 CPU cores are shared with training workers and other test runs.
    ctx.set_default_timeout(30_000)
    try:
        yield ctx
    finally:
        ctx.close()


@pytest.fixture(scope="module")
def page(context: BrowserContext) -> Page:
    """One tab for the whole flow, like a user clicking from page to page."""
    return context.new_page()


@pytest.hookimpl(wrapper=True, tryfirst=True)
def pytest_runtest_makereport(item: pytest.Item, call: pytest.CallInfo):
    report = yield
    if report.when == "call":
        item.stash[_FAILED_KEY] = report.failed
    return report


_FAILED_KEY = pytest.StashKey[bool]()


@pytest.fixture(autouse=True)
def _evidence_on_failure(request: pytest.FixtureRequest) -> Iterator[None]:
    """When a step fails, keep what it looked like and what the server said: the only clues in CI."""
    yield
    if not request.node.stash.get(_FAILED_KEY, False):
        return
    if "page" in request.fixturenames:
        page: Page = request.getfixturevalue("page")
        try:
            path = screenshot(page, f"FAILED-{request.node.name}")
            print(f"failure screenshot: {path} (url {page.url})")
        except Exception as exc:  # the page itself may be what broke
            print(f"no failure screenshot: {exc}")
    if "server" in request.fixturenames:
        running: StreamlitServer = request.getfixturevalue("server")
        print(f"--- streamlit log (tail) ---\n{running.log_tail()}")

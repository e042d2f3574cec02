"""The optional login in a real browser: with PPO_LAB_PASSWORD set, no page (typed straight into the address
bar, Checkpoints with its upload widget included) shows data or accepts an action before the password."""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import BrowserContext, Page

from ppo_core.config import PPOConfig
from ppo_core.records import CheckpointRecord
from ppo_core.store import RunStore

from .helpers import StreamlitServer, assert_no_exception, screenshot, start_streamlit, wait_until_script_done

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.timeout(240),
]

PASSWORD = "correct horse battery"
PAGES = ("/", "/Train", "/Live?run=1", "/Replay?run=1", "/Checkpoints?run=1", "/Sweeps", "/Compare?runs=1")


@pytest.fixture(scope="module")
def server(e2e_home: Path) -> Iterator[StreamlitServer]:
    """A server with a password, over a home holding one run with a checkpoint file."""
    store = RunStore(e2e_home)
    run_id = store.create_run(PPOConfig(env_id="CartPole-v1"), "secret-run", status="running")
    path = e2e_home / "secret-run" / "latest.pt"
    path.parent.mkdir(parents=True)
    path.write_bytes(b"only listed, never loaded")
    store.record_checkpoint(run_id, CheckpointRecord("latest", path, 128, 9.0))
    store.set_status(run_id, "stopped")
    store.close()
    previous = os.environ.get("PPO_LAB_PASSWORD")
    os.environ["PPO_LAB_PASSWORD"] = PASSWORD
    try:
        running = start_streamlit(e2e_home, e2e_home.with_name(f"{e2e_home.name}-login.log"))
    finally:
        if previous is None:
            os.environ.pop("PPO_LAB_PASSWORD")
        else:
            os.environ["PPO_LAB_PASSWORD"] = previous
    try:
        yield running
    finally:
        running.stop()


def visible_text(page: Page) -> str:
    return page.locator('[data-testid="stApp"]').inner_text()


@pytest.mark.parametrize("path", PAGES)
def test_no_page_shows_data_or_controls_before_the_password(server: StreamlitServer, context: BrowserContext,
                                                            path: str) -> None:
    page = context.new_page()  # a new tab: a new session, not logged in
    try:
        page.goto(f"{server.url}{path}", wait_until="domcontentloaded")
        wait_until_script_done(page, settle_ms=0)
        page.locator('input[type="password"]').wait_for(timeout=30_000)
        text = visible_text(page)
        assert "secret-run" not in text and "latest" not in text
        assert page.locator('[data-testid="stFileUploader"]').count() == 0  # no upload widget, so no upload URL
        assert page.locator('[data-testid="stDataFrame"]').count() == 0
        buttons = [b.strip() for b in page.locator("button").all_inner_texts() if b.strip()]
        assert [b for b in buttons if "Log in" not in b and b != "visibility"] == [], buttons  # (show password)
    finally:
        page.close()


def test_the_password_opens_the_pages_and_a_wrong_one_does_not(server: StreamlitServer,
                                                               context: BrowserContext) -> None:
    page = context.new_page()
    try:
        page.goto(f"{server.url}/Checkpoints?run=1", wait_until="domcontentloaded")
        page.locator('input[type="password"]').fill("not it")
        page.get_by_role("button", name="Log in").click()
        page.get_by_text("Wrong password.").wait_for(timeout=30_000)
        assert "secret-run" not in visible_text(page)
        screenshot(page, "login_wrong_password")

        page.locator('input[type="password"]').fill(PASSWORD)
        page.get_by_role("button", name="Log in").click()
        page.get_by_text("secret-run").first.wait_for(timeout=60_000)
        wait_until_script_done(page)
        assert_no_exception(page, "Checkpoints after login")
        assert page.locator('[data-testid="stFileUploader"]').count() == 1
        screenshot(page, "login_checkpoints")
        # The session stays logged in while the user moves between pages...
        page.get_by_role("link", name="Live").first.click()
        page.locator(".st-key-reward_chart").wait_for(timeout=60_000)  # the run's chart, no second login
        assert page.locator('input[type="password"]').count() == 0
        # ... until they log out.
        page.get_by_role("button", name="Log out").click()
        page.locator('input[type="password"]').wait_for(timeout=30_000)
        assert "secret-run" not in visible_text(page)
    finally:
        page.close()

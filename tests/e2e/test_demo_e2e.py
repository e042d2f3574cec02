"""A first visit to an empty lab: Home offers the shipped demo lander, Replay plays it, its score is known.

A real Streamlit server over a brand-new (empty) lab home and a real Chromium, as a new user would see it.
"""

from __future__ import annotations

import re

import pytest
from playwright.sync_api import Page, expect

from .helpers import StreamlitServer, assert_no_exception, open_page, screenshot, wait_until_script_done

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.timeout(240),
]


def test_a_fresh_lab_shows_the_demo_and_replay_plays_it(page: Page, server: StreamlitServer) -> None:
    open_page(page, server, "/", ready='a:has-text("watch a trained lander now")')
    assert_no_exception(page, "Home")
    page.get_by_role("link", name="watch a trained lander now").click()
    page.get_by_role("button", name="Render replay").wait_for(timeout=60_000)
    wait_until_script_done(page)
    assert_no_exception(page, "Replay of the demo")
    chosen = page.get_by_role("combobox", name="checkpoint")
    expect(chosen).to_have_value(re.compile(r"^Demo: LunarLanderContinuous-v3"))
    # Its recorded 100-seed evaluation is kept in the store on the first visit: shown, never recomputed here.
    expect(page.get_by_text("solved (mean ≥ 200)").first).to_be_visible(timeout=30_000)

    page.get_by_role("button", name="Render replay").click()
    video = page.locator(".st-key-replay_video video")
    expect(video).to_be_attached(timeout=120_000)
    state = page.evaluate("""async () => {
        const v = document.querySelector('.st-key-replay_video video');
        v.muted = true;
        if (v.readyState < 1) await new Promise(r => v.addEventListener('loadedmetadata', r, {once: true}));
        await v.play();
        const start = v.currentTime;
        await new Promise(r => setTimeout(r, 1000));
        return {start, t: v.currentTime, w: v.videoWidth, h: v.videoHeight, error: v.error && v.error.message};
    }""")
    assert state["error"] is None and (state["w"], state["h"]) == (600, 400), state
    assert state["t"] > state["start"], f"the demo's replay did not play: {state}"
    screenshot(page, "replay_demo")

    open_page(page, server, "/Checkpoints", ready=".st-key-demo_agent")
    demo = page.locator(".st-key-demo_agent")
    expect(demo.locator(".stMarkdownBadge").filter(has_text="read-only")).to_be_visible()
    assert demo.get_by_role("button", name="Delete permanently").count() == 0
    assert demo.get_by_text("Remove").count() == 0

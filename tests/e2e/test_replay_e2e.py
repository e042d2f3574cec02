"""Replay in a real browser: a kept evaluation survives a server restart; a run's learning video plays.

The run is a real tiny LunarLanderContinuous run with five history checkpoints and a newer final.pt,
recorded in the lab home's store as a finished run. Each test starts its own Streamlit server(s) on that
home, so "restart" is a real new server process with nothing in memory from the first.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Page, expect

from ppo_core.common.records import CheckpointRecord
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.store.checkpoint import load_checkpoint
from ppo_core.store.history import list_history
from ppo_core.store.run_store import RunStore
from tests.test_learning_video import TINY, train_with_history

from .helpers import StreamlitServer, assert_no_exception, open_page, screenshot, start_streamlit

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.timeout(300),
]

RUN = "lander-history"
HISTORY = 5
EVAL_BUTTON = 'button:has-text("Evaluate on 100 seeds")'
LEARN_BUTTON = 'button:has-text("Render learning video")'


@pytest.fixture(scope="module")
def replay_home(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A lab home holding one finished run with a checkpoint history."""
    home = tmp_path_factory.mktemp("replay_home")
    config = PPOConfig(**TINY, total_timesteps=128 * (HISTORY + 1))
    store = RunStore(home)
    run_id = store.create_run(config, RUN, status="running")
    train_with_history(home / RUN, config, HISTORY)
    final = home / RUN / "final.pt"
    store.record_checkpoint(run_id, CheckpointRecord("final", final, int(load_checkpoint(final)["global_step"]),
                                                     None))
    store.set_status(run_id, "completed", "trained")
    store.close()
    return home


@pytest.fixture()
def serve(replay_home: Path) -> Iterator[Callable[[], StreamlitServer]]:
    """Start servers on the home; every one started is stopped at the end."""
    servers: list[StreamlitServer] = []

    def start() -> StreamlitServer:
        servers.append(start_streamlit(replay_home, replay_home.with_name(f"replay-{len(servers)}.log")))
        return servers[-1]

    try:
        yield start
    finally:
        for server in servers:
            server.stop()


def _run_id(home: Path) -> int:
    store = RunStore(home)
    try:
        return store.find_run(RUN)["id"]
    finally:
        store.close()


def _evaluations(home: Path) -> list[dict]:
    """The kept evaluations of the run's checkpoints (every store also keeps the shipped demo agent's)."""
    store = RunStore(home)
    try:
        return [row for row in store.evaluations() if row["checkpoint_kind"] != "demo"]
    finally:
        store.close()


def _mean_card(page: Page):
    return page.locator('[data-testid="stMetric"]').filter(has_text="mean return over 100 seeds")


def test_a_kept_evaluation_survives_a_server_restart(page: Page, serve, replay_home: Path) -> None:
    run_id = _run_id(replay_home)
    server = serve()
    open_page(page, server, f"/Replay?run={run_id}", ready=EVAL_BUTTON)
    assert_no_exception(page, "Replay")
    expect(_mean_card(page)).to_have_count(0)
    page.get_by_role("button", name="Evaluate on 100 seeds").click()
    card = _mean_card(page)
    expect(card).to_have_count(1, timeout=120_000)
    shown = card.locator('[data-testid="stMetricValue"]').inner_text()
    rows = _evaluations(replay_home)
    assert len(rows) == 1 and rows[0]["source"] == "dashboard"
    assert shown == f"{rows[0]['mean']:.1f} ± {rows[0]['std']:.1f}"
    server.stop()

    restarted = serve()
    open_page(page, restarted, f"/Replay?run={run_id}", ready=EVAL_BUTTON)
    assert_no_exception(page, "Replay after a restart")
    card = _mean_card(page)
    expect(card).to_have_count(1)
    assert card.locator('[data-testid="stMetricValue"]').inner_text() == shown
    expect(page.get_by_text("kept evaluation, made")).to_have_count(1)
    assert len(_evaluations(replay_home)) == 1, "the restarted server evaluated again instead of reading the row"
    screenshot(page, "replay_kept_evaluation")


def test_the_learning_video_plays_in_the_browser(page: Page, serve, replay_home: Path) -> None:
    run_id = _run_id(replay_home)
    server = serve()
    open_page(page, server, f"/Replay?run={run_id}", ready=LEARN_BUTTON)
    assert_no_exception(page, "Replay")
    section = page.locator(".st-key-learning_video")
    steps = ", ".join(str(e.global_step) for e in list_history(replay_home / RUN))
    expect(section.get_by_text(f"{HISTORY} checkpoints kept, at steps {steps}")).to_have_count(1)
    page.get_by_role("button", name="Render learning video").click()
    video = section.locator("video")
    expect(video).to_be_attached(timeout=120_000)
    assert_no_exception(page, "Replay after rendering the learning video")
    expect(section.get_by_role("button", name="Download learning video")).to_have_count(1)

    state = page.evaluate("""async () => {
        const v = document.querySelector('.st-key-learning_video video');
        v.muted = true;
        if (v.readyState < 1) await new Promise(r => v.addEventListener('loadedmetadata', r, {once: true}));
        await v.play();
        const start = v.currentTime;
        await new Promise(r => setTimeout(r, 1000));
        return {duration: v.duration, start, t: v.currentTime, w: v.videoWidth, h: v.videoHeight,
                error: v.error && v.error.message};
    }""")
    assert state["error"] is None, state
    assert (state["w"], state["h"]) == (600, 400), state
    assert state["t"] > state["start"], f"the learning video did not advance: {state}"
    # six segments of at least ~50 steps plus a 0.8 s title card each, at 50 fps
    assert math.isfinite(state["duration"]) and state["duration"] > (HISTORY + 1) * 1.8, state
    page.evaluate("() => { const v = document.querySelector('.st-key-learning_video video'); v.pause(); "
                  "v.currentTime = 1.2; }")  # inside the first segment: the caption banner shows
    page.wait_for_timeout(500)
    section.scroll_into_view_if_needed()
    screenshot(page, "replay_learning_video")

"""The Compare page in a real browser, on two seed groups that really trained.

Two groups of 3 short CartPole runs (8192 steps, ~1.5 s each) differ only in learning_rate. They are
trained in this test process against the server's lab home (as the CLI does: create_run + execute_run), so
the page reads what a worker would have written. Group A is evaluated here; group B through the page's
"Evaluate missing" button. The tests run in file order as one user's session.
"""

from __future__ import annotations

import csv
import io
import re
import time
from pathlib import Path

import pytest
from playwright.sync_api import Page, expect

from ppo_core.config.presets import get_preset
from ppo_core.runs.worker import execute_run
from ppo_core.sharing.kept_evaluations import evaluate_and_keep
from ppo_core.sharing.results import STANDARD_EPISODES
from ppo_core.store.run_store import RunStore

from .helpers import (
    StreamlitServer,
    assert_no_exception,
    open_page,
    screenshot,
    table_cells,
    wait_for_chart_points,
    wait_for_table_cells,
    wait_until_script_done,
)

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.timeout(240),
]

STEPS = 8192  # enough for learning_rate 1e-3 to pull clearly ahead of 1e-5 on CartPole, in ~1.5 s a run
LEARNING_RATES = {"fast-lr": 1e-3, "slow-lr": 1e-5}
SEEDS = (0, 1, 2)
CSV_BUTTON = 'button:has-text("Download table (CSV)")'
# "A (group 1) beats B (group 2): P(A > B) = 1.00 [1.00, 1.00] over 3 seeds each ..." or "No clear ..."
VERDICT = re.compile(r"(beats|No clear difference between).*P\(A > B\) = (\d\.\d\d) \[(\d\.\d\d), (\d\.\d\d)\] "
                     r"over 3 seeds each")


@pytest.fixture(scope="module")
def groups(server: StreamlitServer, run_store: RunStore) -> dict[str, int]:
    """Train both groups for real (one after the other, in this process) and evaluate group A's runs."""
    started = time.monotonic()
    out = {}
    for name, lr in LEARNING_RATES.items():
        group_id = run_store.next_group_id()
        out[name] = group_id
        for seed in SEEDS:
            config = get_preset("cartpole").replace(total_timesteps=STEPS, seed=seed, learning_rate=lr)
            run_id = run_store.create_run(config, f"{name}-seed{seed}", source="cli", group_id=group_id)
            assert execute_run(server.home, run_id).status == "completed"
            if name == "fast-lr":
                final = next(c["path"] for c in run_store.checkpoints(run_id) if c["kind"] == "final")
                evaluate_and_keep(run_store, final, source="cli")
    print(f"trained 6 runs and evaluated 3 in {time.monotonic() - started:.1f} s")
    return out


def _compare_url(groups: dict[str, int]) -> str:
    return f"/Compare?groups={groups['fast-lr']},{groups['slow-lr']}"


def _wait_for_charts(page: Page, *keys: str) -> None:
    for key in keys:
        wait_for_chart_points(page, key, more_than=0, timeout_ms=30_000)


def test_compare_two_groups_from_the_url(page: Page, server: StreamlitServer, groups: dict[str, int],
                                         run_store: RunStore) -> None:
    open_page(page, server, _compare_url(groups), ready=CSV_BUTTON)
    assert_no_exception(page, "Compare")
    diff = wait_for_table_cells(page, "compare_diff", ["learning_rate", "0.001", "1e-05"])
    assert "seed" not in diff, "a seed group's seeds are not a difference"
    verdict = page.locator(".st-key-compare_verdict")
    expect(verdict).to_contain_text(VERDICT)
    expect(verdict).to_contain_text("final 100-episode training mean")  # group B has no evaluation yet
    _wait_for_charts(page, "compare_curves", "compare_evals", "compare_stats")
    screenshot(page, "compare_before_evaluation")

    # Group B's runs are evaluated by the page itself, then the statistics switch to evaluation scores.
    button = page.get_by_role("button", name="Evaluate missing (3 runs)")
    clicked = time.monotonic()
    button.click()
    expect(verdict).to_contain_text("mean return of each run's kept evaluation", timeout=90_000)
    wait_until_script_done(page)
    print(f"Compare: 3 runs evaluated in {time.monotonic() - clicked:.1f} s")
    expect(page.get_by_role("button", name=re.compile(r"Evaluate missing"))).to_have_count(0)
    assert_no_exception(page, "Compare after evaluating")
    kept = [e for e in run_store.evaluations(source="dashboard") if e["episodes"] == STANDARD_EPISODES]
    assert len(kept) == 3, f"expected the page to keep 3 evaluations, found {len(kept)}"

    text = verdict.inner_text()
    point, low, high = (float(v) for v in VERDICT.search(text).groups()[1:])
    assert low <= point <= high
    assert ("beats" in text) == (not low <= 0.5 <= high), f"the verdict does not follow its interval: {text}"
    # Both groups' intervals are in the table, one box (100 dots) per run in the evaluations chart.
    cells = wait_for_table_cells(page, "compare_stats", ["3 of 3"])
    intervals = [c for c in cells if re.fullmatch(r"-?\d+\.\d \[-?\d+\.\d, -?\d+\.\d\]", c)]
    assert len(intervals) == 4, f"mean and IQM intervals of both groups expected; cells: {cells}"
    assert wait_for_chart_points(page, "compare_evals", more_than=6 * STANDARD_EPISODES - 1, timeout_ms=30_000)
    _wait_for_charts(page, "compare_curves", "compare_stats")
    screenshot(page, "compare")


def test_csv_download_holds_the_table(page: Page, groups: dict[str, int], tmp_path: Path) -> None:
    with page.expect_download(timeout=30_000) as info:
        page.locator(CSV_BUTTON).click()
    saved = tmp_path / info.value.suggested_filename
    info.value.save_as(saved)
    assert saved.name == f"compare-groups{groups['fast-lr']}_{groups['slow-lr']}.csv"
    rows = list(csv.DictReader(io.StringIO(saved.read_text())))
    assert [r["label"] for r in rows] == [f"A · group {groups['fast-lr']} (seeds 0–2)",
                                          f"B · group {groups['slow-lr']} (seeds 0–2)"]
    assert all(r["n"] == "3" and r["score"] == "evaluation" for r in rows)
    for row in rows:
        assert float(row["mean_ci_low"]) <= float(row["mean"]) <= float(row["mean_ci_high"])
        assert float(row["iqm_ci_low"]) <= float(row["iqm"]) <= float(row["iqm_ci_high"])
    p = [float(rows[1][k]) for k in ("p_first_beats", "p_first_beats_ci_low", "p_first_beats_ci_high")]
    shown = VERDICT.search(page.locator(".st-key-compare_verdict").inner_text()).groups()[1:]
    assert [f"{v:.2f}" for v in p] == list(shown), "the CSV and the verdict disagree"


def test_the_url_follows_the_picker(page: Page, groups: dict[str, int]) -> None:
    slow = f"group {groups['slow-lr']} (seeds 0–2) · slow-lr"
    page.get_by_role("button", name=f"Remove {slow}").click()
    wait_until_script_done(page)
    page.wait_for_url(re.compile(rf"/Compare\?groups={groups['fast-lr']}$"))
    expect(page.get_by_text("Pick two or more runs or seed groups above.")).to_be_visible()
    # Add a single run: it goes into ?runs=
    page.get_by_role("combobox").first.click()
    page.get_by_role("option", name=re.compile(r"· slow-lr-seed1$")).click()
    page.keyboard.press("Escape")
    wait_until_script_done(page)
    page.wait_for_url(re.compile(rf"groups={groups['fast-lr']}&runs=\d+$"))
    expect(page.locator(".st-key-compare_verdict")).to_contain_text(
        "not enough runs to tell (need at least 3 seeds per group, have 3 and 1)")
    assert_no_exception(page, "Compare with a group and a run")


def test_home_selection_leads_to_compare(page: Page, server: StreamlitServer, groups: dict[str, int]) -> None:
    open_page(page, server, "/", ready=".st-key-runs_table")
    wait_for_table_cells(page, "runs_table", ["fast-lr-seed0", "slow-lr-seed2"])
    canvas = page.locator('.st-key-runs_table [data-testid="data-grid-canvas"]').first
    box = canvas.bounding_box()
    assert box is not None
    rows = len([c for c in table_cells(page, "runs_table") if re.fullmatch(r"(fast|slow)-lr-seed\d", c)])
    for i in range(rows):  # tick each row's checkbox (the grid's first column; rows are 35 px under a header)
        page.mouse.click(box["x"] + 16, box["y"] + 35 * (i + 1) + 17)
        wait_until_script_done(page)
    link = page.get_by_role("link", name=f"Compare selected ({rows})")
    expect(link).to_be_visible()
    screenshot(page, "home_selected")
    link.click()
    # st.page_link percent-encodes the comma
    page.wait_for_url(re.compile(rf"/Compare\?groups={groups['fast-lr']}(,|%2C){groups['slow-lr']}$"), timeout=30_000)
    page.locator(CSV_BUTTON).wait_for(timeout=60_000)
    expect(page.locator(".st-key-compare_verdict")).to_contain_text(VERDICT)
    assert_no_exception(page, "Compare from Home")

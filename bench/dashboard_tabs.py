"""What one more browser tab on a Live page costs the dashboard's server (not the browser).

A CLI run trains (so the Live page refreshes every second with new rows); a real `streamlit run app.py`
serves its lab home; a real headless Chromium opens 1 tab, then 6 tabs, on that run's Live page. For each,
the server process's own CPU time (psutil, the Streamlit process only: Chromium and the trainer are other
processes) is measured over a window once the tabs have loaded. The figure is the server's CPU per extra
tab: (cores with 6 tabs - cores with 1 tab) / 5, and the health check's worst answer time meanwhile.

``--app-dir`` takes one or more checkouts (e.g. a `git worktree` of an older commit beside this one) and
rounds alternate between them A B A B, so old and new code are compared in one run on the same machine.

    python -m bench.dashboard_tabs                                     # this checkout, 2 rounds
    python -m bench.dashboard_tabs --app-dir /tmp/old --app-dir . --repeats 2
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
import urllib.request
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

import psutil

from bench.common import log, machine_info, save_results
from bench.dashboard_sps import run_id_of
from ppo_core.store.run_store import RunStore
from tests.e2e.helpers import CHROMIUM, CHROMIUM_ARGS, start_streamlit

REPO = Path(__file__).resolve().parent.parent
TABS = (1, 6)


def train_cli(app_dir: Path, home: Path, name: str) -> subprocess.Popen:
    """A long CLI run of the fast preset, by the checkout under test (its config must be the server's)."""
    env = dict(os.environ, PPO_LAB_HOME=str(home), OMP_NUM_THREADS="1", PYTHONPATH=str(app_dir))
    command = [sys.executable, "-m", "ppo_core", "train", "--preset", "fast", "--total-timesteps", "50000000",
               "--name", name, "--no-progress"]
    return subprocess.Popen(command, cwd=app_dir, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)


def server_cores(pid: int, seconds: float, health_url: str) -> tuple[float, float]:
    """(cores the process used over ``seconds``, the slowest /_stcore/health answer meanwhile, in s)."""
    process = psutil.Process(pid)
    before = sum(process.cpu_times()[:2])
    started = time.monotonic()
    worst = 0.0
    while time.monotonic() - started < seconds:
        asked = time.monotonic()
        with urllib.request.urlopen(health_url, timeout=30) as response:
            response.read()
        worst = max(worst, time.monotonic() - asked)
        time.sleep(0.5)
    return (sum(process.cpu_times()[:2]) - before) / (time.monotonic() - started), worst


def one_round(app_dir: Path, window: float, settle: float) -> dict[int, tuple[float, float]]:
    """Server cores and worst health answer with each number of tabs open, for the checkout ``app_dir``."""
    from playwright.sync_api import sync_playwright

    out: dict[int, tuple[float, float]] = {}
    with tempfile.TemporaryDirectory(prefix="ppo-lab-tabs-bench-") as tmp:
        home = Path(tmp)
        trainer = train_cli(app_dir, home, "watched")
        server = start_streamlit(home, home / "streamlit.log", app_dir=app_dir)
        try:
            run_id = run_id_of(RunStore(home), "watched")
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
                context = browser.new_context(viewport={"width": 1400, "height": 1000})
                pages = []
                for tabs in TABS:
                    while len(pages) < tabs:
                        page = context.new_page()
                        page.goto(f"{server.url}/Live?run={run_id}")
                        pages.append(page)
                    time.sleep(settle)  # page loads and first full draws are over
                    errors = sum(p.locator('[data-testid="stException"]').count() for p in pages)
                    if errors:
                        raise RuntimeError(f"{app_dir}: the Live page shows an exception: not a fair round")
                    out[tabs] = server_cores(server.process.pid, window, f"{server.url}/_stcore/health")
                browser.close()
        finally:
            server.stop()
            trainer.kill()
            trainer.wait()
    return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--app-dir", action="append", type=Path, help="checkout(s) to compare (default: this one)")
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--window", type=float, default=20.0, help="seconds measured per tab count")
    parser.add_argument("--settle", type=float, default=12.0, help="seconds after opening tabs before measuring")
    args = parser.parse_args()
    apps = [p.resolve() for p in (args.app_dir or [REPO])]
    results: dict[str, list[dict[int, tuple[float, float]]]] = {str(a): [] for a in apps}
    os.environ.setdefault("SDL_VIDEODRIVER", "dummy")
    for k in range(args.repeats):
        for app in apps:
            measured = one_round(app, args.window, args.settle)
            results[str(app)].append(measured)
            per_tab = (measured[TABS[-1]][0] - measured[TABS[0]][0]) / (TABS[-1] - TABS[0])
            log(f"round {k + 1} {app}: " + ", ".join(f"{t} tab(s) {c:.3f} cores (health <= {h:.2f} s)"
                                                    for t, (c, h) in measured.items())
                + f"; per extra tab {per_tab:.3f} cores")
    print("\n| checkout | server cores, 1 tab | server cores, 6 tabs | per extra tab | worst health answer |")
    print("|---|---|---|---|---|")
    for app, rounds in results.items():
        one = statistics.median(r[TABS[0]][0] for r in rounds)
        six = statistics.median(r[TABS[-1]][0] for r in rounds)
        worst = max(r[t][1] for r in rounds for t in TABS)
        print(f"| {app} | {one:.3f} | {six:.3f} | {(six - one) / (TABS[-1] - TABS[0]):.3f} | {worst:.2f} s |")
    save_results("dashboard_tabs", {"machine": machine_info(), "results": {
        app: [{str(t): v for t, v in r.items()} for r in rounds] for app, rounds in results.items()}})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Does watching a run in the dashboard slow its training? CLI alone vs CLI + a browser on its Live page.

A: `python -m ppo_core train` alone. B: the same command while a real dashboard (`streamlit run app.py`)
serves the same lab home and a real headless Chromium shows that run's Live page, whose charts refresh
every second. The training process is the same in both (a run launched from the dashboard executes the
same ``execute_run`` in its own worker process), so the difference is what the server and the browser
cost the trainer. Rounds alternate A B A B; throughput is each run's steady-state steps per second from
the store (first update excluded); the verdict is median(B) / median(A), target >= 0.9.

    python -m bench.dashboard_sps                      # seed preset, 10 updates per run, 2 rounds
    python -m bench.dashboard_sps --steps 81920 --repeats 3
"""

from __future__ import annotations

import argparse
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

if __package__ in (None, ""):  # run as a file: make the repo importable
    sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from bench.common import log, machine_info, save_results
from bench.two_runs import cpu_seconds, steady_sps
from ppo_core.store.run_store import RunStore
from tests.e2e.helpers import CHROMIUM, CHROMIUM_ARGS, start_streamlit

TARGET_RATIO = 0.9
REPO = Path(__file__).resolve().parent.parent


def train_cli(home: Path, name: str, preset: str, steps: int, sets: tuple[str, ...] = ()) -> subprocess.Popen:
    """Start ``python -m ppo_core train`` on lab ``home`` (run ``name``, no solved stop, extra ``--set`` values)."""
    env = dict(os.environ, PPO_LAB_HOME=str(home), OMP_NUM_THREADS="1", SDL_VIDEODRIVER="dummy",
               PYTHONPATH=str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    command = [sys.executable, "-m", "ppo_core", "train", "--preset", preset, "--total-timesteps", str(steps),
               "--name", name, "--no-progress", "--set", "target_return=none"]
    for value in sets:
        command += ["--set", value]
    return subprocess.Popen(command, cwd=REPO, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            text=True)


def run_id_of(store: RunStore, name: str, timeout: float = 60.0) -> int:
    """The id the CLI run got in the store (it registers itself before training starts)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        for run in store.list_runs():
            if run["name"] == name:
                return int(run["id"])
        time.sleep(0.2)
    raise TimeoutError(f"run {name} did not appear in the store")


def finish(proc: subprocess.Popen, name: str) -> None:
    _, err = proc.communicate()
    if proc.returncode != 0:
        raise RuntimeError(f"{name} exited with {proc.returncode}: {err[-2000:]}")


def _descendants(root: int) -> set[int]:
    """Every live process below ``root`` (Linux /proc)."""
    children: dict[int, list[int]] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                ppid = int((entry / "stat").read_text().rsplit(")", 1)[1].split()[1])
            except (OSError, IndexError, ValueError):
                continue
            children.setdefault(ppid, []).append(int(entry.name))
    found: set[int] = set()
    todo = [root]
    while todo:
        for child in children.get(todo.pop(), []):
            if child not in found:
                found.add(child)
                todo.append(child)
    return found


def dashboard_cpu(trainer: subprocess.Popen) -> float:
    """CPU seconds used so far by this benchmark's other children: the Streamlit server, Playwright, Chromium.

    The wall-clock ratio moves by +-0.1 from round to round on a shared machine; what the dashboard burns
    meanwhile is steadier, and it is what it takes from the trainer.
    """
    return sum(cpu_seconds(pid) or 0.0 for pid in _descendants(os.getpid()) - {trainer.pid})


def round_alone(home: Path, name: str, preset: str, steps: int) -> tuple[float, float]:
    """Train with the browser on about:blank; returns (steps/s, cores the dashboard side used meanwhile)."""
    store = RunStore(home)
    proc = train_cli(home, name, preset, steps)
    run_id = run_id_of(store, name)
    used, started = dashboard_cpu(proc), time.monotonic()
    finish(proc, name)
    return steady_sps(store, run_id), (dashboard_cpu(proc) - used) / (time.monotonic() - started)


def round_watched(home: Path, name: str, preset: str, steps: int, page) -> tuple[float, int, float]:
    """Train while the browser shows the run's Live page; returns (steps/s, chart points seen at the end,
    cores the server and the browser used from opening the page to the end of training)."""
    store = RunStore(home)
    proc = train_cli(home, name, preset, steps)
    run_id = run_id_of(store, name)
    used, started = dashboard_cpu(proc), time.monotonic()
    page.goto(f"{page.context.server_url}/Live?run={run_id}")
    points = 0
    while proc.poll() is None:
        time.sleep(1.0)
        points = page.evaluate("""() => { const el = document.querySelector('.st-key-reward_chart .js-plotly-plot');
            return el && el._fullData ? el._fullData.reduce((n, t) => n + (t._length || 0), 0) : 0; }""")
    cores = (dashboard_cpu(proc) - used) / (time.monotonic() - started)
    finish(proc, name)
    return steady_sps(store, run_id), int(points), cores


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--preset", default="seed")
    parser.add_argument("--steps", type=int, default=40_960, help="env steps per run (default 10 updates)")
    parser.add_argument("--repeats", type=int, default=2, help="A B rounds")
    args = parser.parse_args()
    from playwright.sync_api import sync_playwright

    alone: list[float] = []
    watched: list[float] = []
    idle_cores: list[float] = []
    watched_cores: list[float] = []
    with tempfile.TemporaryDirectory(prefix="ppo-lab-dash-bench-") as tmp:
        home = Path(tmp)
        server = start_streamlit(home, home / "streamlit.log")
        try:
            with sync_playwright() as pw:
                browser = pw.chromium.launch(executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS)
                context = browser.new_context(viewport={"width": 1400, "height": 1000})
                context.server_url = server.url  # type: ignore[attr-defined]
                page = context.new_page()
                page.goto(server.url)  # warm the server (imports) before the first timed round
                for k in range(args.repeats):
                    sps, cores = round_alone(home, f"alone-{k}", args.preset, args.steps)
                    alone.append(sps)
                    idle_cores.append(cores)
                    log(f"round {k + 1}: CLI alone            {sps:,.0f} steps/s (dashboard side {cores:.2f} cores)")
                    page.goto("about:blank")
                    sps, points, cores = round_watched(home, f"watched-{k}", args.preset, args.steps, page)
                    watched.append(sps)
                    watched_cores.append(cores)
                    log(f"round {k + 1}: CLI + dashboard open {sps:,.0f} steps/s (chart had {points} points; "
                        f"server + browser {cores:.2f} cores)")
                    if points == 0:
                        raise RuntimeError("the Live page never drew the run's reward chart: not a fair B round")
                    page.goto("about:blank")
                browser.close()
        finally:
            server.stop()
    ratio = statistics.median(watched) / statistics.median(alone)
    verdict = "meets" if ratio >= TARGET_RATIO else "MISSES"
    print(f"\n| mode | steps/s per round | median |\n|---|---|---|\n"
          f"| CLI alone | {', '.join(f'{v:,.0f}' for v in alone)} | {statistics.median(alone):,.0f} |\n"
          f"| CLI + dashboard Live page open | {', '.join(f'{v:,.0f}' for v in watched)} | "
          f"{statistics.median(watched):,.0f} |\n\n"
          f"Ratio with dashboard / alone: **{ratio:.2f}** ({verdict} the {TARGET_RATIO} target)\n"
          f"Server + browser CPU while watched (page load included): "
          f"{', '.join(f'{c:.2f}' for c in watched_cores)} cores (median {statistics.median(watched_cores):.2f}; "
          f"{statistics.median(idle_cores):.2f} with the browser on about:blank)")
    save_results("dashboard_sps", {"machine": machine_info(), "preset": args.preset, "steps": args.steps,
                                   "alone": alone, "watched": watched, "ratio": ratio,
                                   "watched_dashboard_cores": watched_cores, "alone_dashboard_cores": idle_cores})
    return 0


if __name__ == "__main__":
    raise SystemExit(main())

"""Small tools for the browser tests: a Streamlit server in its own process group, and page probes.

Kept apart from the tests so that every wait has one place where its timeout and its failure message
are decided; a failed wait must say what it was waiting for, not just "Timeout 30000ms exceeded".
"""

from __future__ import annotations

import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.error
import urllib.request
from dataclasses import dataclass
from pathlib import Path

from playwright.sync_api import Error as PlaywrightError
from playwright.sync_api import Locator, Page

REPO_ROOT = Path(__file__).resolve().parents[2]
SCREENSHOTS = REPO_ROOT / "screenshots"
#: Set it to use a Chromium that is not on PATH under either of its usual names.
CHROMIUM_VARIABLE = "PPO_LAB_CHROMIUM"


def find_chromium() -> Path | None:
    """The Chromium the browser tests drive: ``$PPO_LAB_CHROMIUM``, else the first of ``chromium`` (Debian) and
    ``chromium-browser`` (Ubuntu, Fedora) on PATH. Playwright's own browser download cannot reach the network here,
    so the system's Chromium is the one there is."""
    chosen = os.environ.get(CHROMIUM_VARIABLE)
    if chosen:
        return Path(chosen) if Path(chosen).is_file() else None
    found = next((shutil.which(name) for name in ("chromium", "chromium-browser") if shutil.which(name)), None)
    return Path(found) if found else None


CHROMIUM = find_chromium()
CHROMIUM_MISSING = (f"no Chromium for the browser tests: none named chromium or chromium-browser on PATH, nor at "
                    f"${CHROMIUM_VARIABLE}; install it (apt-get install -y chromium; bash scripts/test.sh does) or "
                    f"set {CHROMIUM_VARIABLE} to its path")
# Flags that keep a headless Chromium quiet and self-contained (no network, no sandbox in containers).
CHROMIUM_ARGS = ["--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--no-first-run"]


def free_port() -> int:
    """A TCP port that was free a moment ago (the OS picks it, so parallel runs do not collide)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


@dataclass
class StreamlitServer:
    """A `streamlit run app.py` subprocess; it leads its own process group so its workers die with it."""

    process: subprocess.Popen
    url: str
    home: Path
    log_path: Path

    def log_tail(self, chars: int = 4000) -> str:
        """The end of the server's output, without Streamlit's repeated bare-mode warnings."""
        try:
            lines = self.log_path.read_text(errors="replace").splitlines()
        except OSError:
            return "(no server log)"
        kept = [line for line in lines if "missing ScriptRunContext" not in line]
        return "\n".join(kept)[-chars:]

    def stop(self, grace: float = 10.0) -> None:
        """SIGTERM the whole group (server + training workers), SIGKILL whatever is left after `grace`."""
        if self.process.poll() is None:
            _signal_group(self.process.pid, signal.SIGTERM)
            try:
                self.process.wait(timeout=grace)
            except subprocess.TimeoutExpired:
                pass
        # Training workers may outlive the server's main process; the group id still reaches them.
        _signal_group(self.process.pid, signal.SIGKILL)
        if self.process.poll() is None:
            self.process.wait(timeout=grace)


def _signal_group(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except ProcessLookupError:
        pass


def start_streamlit(home: Path, log_path: Path, startup_timeout: float = 90.0,
                    app_dir: Path = REPO_ROOT) -> StreamlitServer:
    """Start the dashboard on a free port with `home` as PPO_LAB_HOME and wait until it is healthy."""
    port = free_port()
    env = dict(os.environ)
    env.update({
        "PPO_LAB_HOME": str(home),
        "SDL_VIDEODRIVER": "dummy",  # replay renders through pygame; there is no display
        "PYTHONUNBUFFERED": "1",  # so the log is complete when a test fails
        "OMP_NUM_THREADS": "1",  # 2 shared cores: one thread per process is the fair share
    })
    command = [sys.executable, "-m", "streamlit", "run", "app.py",
               "--server.port", str(port), "--server.headless", "true", "--server.address", "127.0.0.1",
               "--browser.gatherUsageStats", "false", "--server.fileWatcherType", "none"]
    log = log_path.open("wb")
    process = subprocess.Popen(command, cwd=app_dir, env=env, stdout=log, stderr=subprocess.STDOUT,
                               start_new_session=True)
    log.close()  # the child holds its own copy of the descriptor
    server = StreamlitServer(process, f"http://127.0.0.1:{port}", home, log_path)
    try:
        wait_for_health(server, startup_timeout)
    except BaseException:
        server.stop()
        raise
    return server


def wait_for_health(server: StreamlitServer, timeout: float) -> None:
    """Poll /_stcore/health until it answers "ok"; fail early (with the log) if the server died."""
    deadline = time.monotonic() + timeout
    health = f"{server.url}/_stcore/health"
    while time.monotonic() < deadline:
        if server.process.poll() is not None:
            raise RuntimeError(f"streamlit exited with code {server.process.returncode} before it was "
                               f"healthy; log:\n{server.log_tail()}")
        try:
            with urllib.request.urlopen(health, timeout=2) as response:
                if response.status == 200:
                    return
        except (urllib.error.URLError, ConnectionError, TimeoutError):
            pass
        time.sleep(0.25)
    raise TimeoutError(f"{health} did not answer within {timeout:.0f} s; log:\n{server.log_tail()}")


# ---------------------------------------------------------------------------------------------- page probes
def open_page(page: Page, server: StreamlitServer, path: str, ready: str, timeout_ms: float = 60_000) -> None:
    """Navigate, wait for the page's first script run to finish and for `ready` (a selector) to show.

    The script state turns "notRunning" a little before the browser has drawn everything the run sent,
    so each page names an element drawn late in its script (`ready`) as the sign that it is complete.
    """
    page.goto(f"{server.url}{path}", wait_until="domcontentloaded")
    wait_until_script_done(page, timeout_ms, settle_ms=0)
    page.locator(ready).first.wait_for(state="attached", timeout=timeout_ms)


def wait_until_script_done(page: Page, timeout_ms: float = 60_000, settle_ms: float = 250) -> None:
    """Wait until the app is connected, its script run has finished and no element is stale.

    `stApp` carries the run state in `data-test-script-state` ("initial", "running", "notRunning", ...);
    stale elements (`data-stale="true"`) are ones the finished run has not redrawn yet. After a click the
    rerun has not reached the server yet, so `settle_ms` gives it a moment to start before we look.
    """
    if settle_ms:
        page.wait_for_timeout(settle_ms)
    page.wait_for_function(
        """() => {
            const app = document.querySelector('[data-testid="stApp"]');
            return app && app.dataset.testConnectionState === 'CONNECTED'
                && app.dataset.testScriptState === 'notRunning'
                && !document.querySelector('[data-stale="true"]');
        }""", timeout=timeout_ms)


def exception_texts(page: Page) -> list[str]:
    """The text of every exception box Streamlit shows (st.exception or an uncaught error)."""
    return page.locator('[data-testid="stException"]').all_inner_texts()


def assert_no_exception(page: Page, where: str) -> None:
    errors = exception_texts(page)
    assert not errors, f"{where} shows {len(errors)} exception box(es):\n" + "\n---\n".join(errors)


def status_badge(page: Page, status: str) -> Locator:
    """The st.badge showing `status` in the page's main area.

    A badge's text is its Material icon's ligature name followed by the label ("stop_circle stopped"),
    so the label is matched as the badge's last word.
    """
    return page.locator('[data-testid="stMainBlockContainer"] .stMarkdownBadge').filter(
        has_text=re.compile(rf"(^|\s){re.escape(status)}\s*$")).first


def screenshot(page: Page, name: str) -> Path:
    """A full-page screenshot at screenshots/<name>.png (the folder is git-ignored).

    Streamlit scrolls inside its main container, not the document, so Playwright's `full_page` alone
    would only capture the viewport: the viewport is stretched to the content's height for the shot.
    """
    SCREENSHOTS.mkdir(exist_ok=True)
    path = SCREENSHOTS / f"{name}.png"
    page.mouse.move(0, 0)  # a hovered button would show its tooltip in the picture
    viewport = page.viewport_size or {"width": 1400, "height": 1000}
    height = page.evaluate("""() => {
        const main = document.querySelector('[data-testid="stMain"]');
        if (main) main.scrollTop = 0;
        return Math.max(document.documentElement.scrollHeight, main ? main.scrollHeight : 0);
    }""")
    page.set_viewport_size({"width": viewport["width"], "height": min(max(height, viewport["height"]), 12_000)})
    try:
        page.wait_for_timeout(300)  # let charts and the layout settle into the new size
        # Live charts draw once in view (dashboard/live_plot.js): wait until none is left half done.
        page.wait_for_function("() => !document.querySelector('[data-live-plot=\"pending\"]')", timeout=10_000)
        page.screenshot(path=str(path), full_page=True)
    finally:
        page.set_viewport_size(viewport)
    return path


#: Points over all traces of every plotly chart inside a keyed container; -1 when there is no chart yet.
#: `_fullData[i]._length` is what plotly actually drew; x/y lengths are the fallback for traces without it.
_POINTS_JS = """(key) => {
    const plots = document.querySelectorAll('.st-key-' + key + ' .js-plotly-plot');
    if (!plots.length) return -1;
    let total = 0;
    for (const plot of plots) {
        for (const trace of (plot._fullData || [])) {
            const n = trace._length ?? (trace.y ? trace.y.length : (trace.x ? trace.x.length : 0));
            total += n || 0;
        }
    }
    return total;
}"""


def chart_points(page: Page, key: str) -> int:
    return int(page.evaluate(_POINTS_JS, key))


def wait_for_chart_points(page: Page, key: str, more_than: int, timeout_ms: float) -> int:
    """Wait until the chart in `.st-key-<key>` shows more than `more_than` points; return the count."""
    try:
        page.wait_for_function(f"([key, n]) => ({_POINTS_JS})(key) > n", arg=[key, more_than],
                               timeout=timeout_ms, polling=500)
    except PlaywrightError as exc:
        raise AssertionError(f"chart .st-key-{key} still shows {chart_points(page, key)} points "
                             f"(waited {timeout_ms / 1000:.0f} s for more than {more_than})") from exc
    return chart_points(page, key)


def chart_x_range(page: Page, key: str) -> list[float]:
    """The x range the first plotly chart in `.st-key-<key>` shows now."""
    return page.evaluate("""(key) => Array.from(
        document.querySelector('.st-key-' + key + ' .js-plotly-plot')._fullLayout.xaxis.range)""", key)


def drag_zoom(page: Page, key: str) -> list[float]:
    """Box-zoom the first plotly chart in `.st-key-<key>` as a user does (drag across the middle of its plot
    area); return the x range it shows afterwards."""
    area = page.locator(f".st-key-{key} .js-plotly-plot .nsewdrag").first
    area.scroll_into_view_if_needed()
    box = area.bounding_box()
    assert box is not None, f"chart .st-key-{key} has no plot area on screen"
    x0, y0 = box["x"] + box["width"] * 0.3, box["y"] + box["height"] * 0.3
    page.mouse.move(x0, y0)
    page.mouse.down()
    page.mouse.move(x0 + box["width"] * 0.3, y0 + box["height"] * 0.4, steps=5)
    page.mouse.up()
    return chart_x_range(page, key)


def table_cells(page: Page, key: str) -> list[str]:
    """The cell texts of the st.dataframe inside `.st-key-<key>`.

    st.dataframe paints on a canvas; its text only exists in the accessible <table> inside the canvas,
    which innerText (and so Playwright's text assertions) skips.
    """
    return page.evaluate("""(key) => Array.from(
        document.querySelectorAll('.st-key-' + key + ' canvas td, .st-key-' + key + ' canvas th'))
        .map(c => c.textContent.trim())""", key)


def wait_for_table_cells(page: Page, key: str, wanted: list[str], timeout_ms: float = 30_000) -> list[str]:
    """Wait until every text in `wanted` is one of the table's cells; return the cells."""
    try:
        page.wait_for_function("""([key, wanted]) => {
            const cells = Array.from(document.querySelectorAll('.st-key-' + key + ' canvas td'))
                .map(c => c.textContent.trim());
            return wanted.every(w => cells.includes(w));
        }""", arg=[key, wanted], timeout=timeout_ms, polling=250)
    except PlaywrightError as exc:
        raise AssertionError(f"table .st-key-{key} lacks some of {wanted}; cells: {table_cells(page, key)}") from exc
    return table_cells(page, key)

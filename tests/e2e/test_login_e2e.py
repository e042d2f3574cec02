"""The password gate on a real server with a real browser: with PPO_LAB_PASSWORD set, no page (typed straight
into the address bar) shows anything but the login; a login survives a reload and a new tab, logout ends it in
every tab; and every URL a logged-in browser loaded (pages, the replay video, downloads, an upload,
/_stcore/*, the websocket) serves no lab data to a client without the cookie, nor with it after logout."""

from __future__ import annotations

import http.client
import os
import urllib.parse
from collections.abc import Iterator
from pathlib import Path

import pytest
from playwright.sync_api import Browser, BrowserContext, Page, Request, expect

from ppo_core.common.records import CheckpointRecord
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.store.run_store import RunStore

from .helpers import StreamlitServer, assert_no_exception, screenshot, start_streamlit, wait_until_script_done

pytestmark = [
    pytest.mark.e2e,
    pytest.mark.timeout(300),
]

PASSWORD = "correct horse battery"
PAGES = ("/", "/Train", "/Live?run=1", "/Replay?run=1", "/Checkpoints?run=1", "/Sweeps", "/Compare?runs=1")
CHECKPOINT_BYTES = b"only listed, never loaded"


@pytest.fixture(scope="module")
def server(e2e_home: Path) -> Iterator[StreamlitServer]:
    """A server with a password, over a home holding one run with a checkpoint file."""
    store = RunStore(e2e_home)
    run_id = store.create_run(PPOConfig(env_id="CartPole-v1"), "secret-run", status="running")
    path = e2e_home / "secret-run" / "latest.pt"
    path.parent.mkdir(parents=True)
    path.write_bytes(CHECKPOINT_BYTES)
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


def fetch(server: StreamlitServer, method: str, url: str, *, cookie: str | None = None,
          body: bytes | None = None, headers: dict[str, str] | None = None) -> tuple[int, str, bytes]:
    """One request without following redirects: (status, Location, body)."""
    parts = urllib.parse.urlsplit(url)
    connection = http.client.HTTPConnection(parts.hostname, parts.port, timeout=30)
    headers = {**(headers or {}), **({"Cookie": f"ppo_lab_login={cookie}"} if cookie else {})}
    try:
        connection.request(method, parts.path + (f"?{parts.query}" if parts.query else ""), body=body,
                           headers=headers)
        response = connection.getresponse()
        return response.status, response.getheader("Location") or "", response.read()
    finally:
        connection.close()


def log_in(page: Page, server: StreamlitServer, path: str, password: str = PASSWORD) -> None:
    page.goto(f"{server.url}{path}", wait_until="domcontentloaded")
    page.locator('input[type="password"]').fill(password)
    page.get_by_role("button", name="Log in").click()


def on_login_page(page: Page) -> bool:
    return "/_ppo_lab/login" in page.url and page.locator('input[type="password"]').count() == 1


@pytest.mark.parametrize("path", PAGES)
def test_no_page_shows_anything_but_the_login_before_the_password(server: StreamlitServer, context: BrowserContext,
                                                                  path: str) -> None:
    page = context.new_page()
    try:
        page.goto(f"{server.url}{path}", wait_until="domcontentloaded")
        assert on_login_page(page)
        text = page.locator("body").inner_text()
        assert "secret-run" not in text and "latest" not in text
        assert page.locator('[data-testid="stApp"]').count() == 0  # the app itself never loaded
        assert [b.strip() for b in page.locator("button").all_inner_texts()] == ["Log in"]
    finally:
        page.close()


def test_a_login_survives_reload_and_new_tabs_and_logout_ends_it_in_every_tab(server: StreamlitServer,
                                                                             browser: Browser) -> None:
    context = browser.new_context(viewport={"width": 1400, "height": 1000})
    context.set_default_timeout(30_000)
    try:
        page = context.new_page()
        log_in(page, server, "/Checkpoints?run=1", "not it")
        page.get_by_text("Wrong password.").wait_for()
        assert "secret-run" not in page.locator("body").inner_text()
        screenshot(page, "login_wrong_password")
        page.locator('input[type="password"]').fill(PASSWORD)
        page.get_by_role("button", name="Log in").click()
        page.get_by_text("secret-run").first.wait_for(timeout=60_000)  # back where the bookmark pointed
        assert page.url.endswith("/Checkpoints?run=1")
        wait_until_script_done(page)
        assert_no_exception(page, "Checkpoints after login")
        screenshot(page, "login_checkpoints")
        page.reload(wait_until="domcontentloaded")  # a reload keeps the login...
        page.get_by_text("secret-run").first.wait_for(timeout=60_000)
        other = context.new_page()  # ... and so does a new tab (a bookmark, typed in)
        other.goto(f"{server.url}/Live?run=1", wait_until="domcontentloaded")
        other.locator(".st-key-reward_chart").wait_for(timeout=60_000)
        assert other.locator('input[type="password"]').count() == 0
        cookie = next(c for c in context.cookies() if c["name"] == "ppo_lab_login")
        assert cookie["httpOnly"] and cookie["sameSite"] == "Lax"

        page.get_by_role("button", name="Log out").click()
        page.wait_for_url("**/_ppo_lab/login?logged_out=1", timeout=30_000)
        assert page.get_by_text("You have logged out.").is_visible()
        # The other tab's session was closed by the logout: it receives nothing more, and a reload asks again.
        expect(other.locator('[data-testid="stApp"]')).not_to_have_attribute("data-test-connection-state",
                                                                              "CONNECTED", timeout=30_000)
        other.reload(wait_until="domcontentloaded")
        assert on_login_page(other)
        assert fetch(server, "GET", f"{server.url}/_stcore/metrics", cookie=cookie["value"])[0] == 401
    finally:
        context.close()


def test_no_url_a_logged_in_browser_loaded_serves_lab_data_without_the_login(server: StreamlitServer,
                                                                            browser: Browser) -> None:
    context = browser.new_context(viewport={"width": 1400, "height": 1000}, accept_downloads=True)
    context.set_default_timeout(30_000)
    loaded: list[tuple[str, str]] = []
    sockets: list[str] = []

    def keep(request: Request) -> None:
        if request.url.startswith(server.url):
            loaded.append((request.method, request.url))

    context.on("request", keep)
    try:
        page = context.new_page()
        page.on("websocket", lambda socket: sockets.append(socket.url))
        log_in(page, server, "/Checkpoints?run=1")
        page.get_by_text("secret-run").first.wait_for(timeout=60_000)
        wait_until_script_done(page)
        with page.expect_download() as download:  # the run's checkpoint, served from /media
            page.get_by_role("button", name="Download checkpoint").first.click()
        assert Path(download.value.path()).read_bytes() == CHECKPOINT_BYTES
        page.locator('[data-testid="stFileUploaderDropzoneInput"]').first.set_input_files(
            files=[{"name": "notes.pt", "mimeType": "application/octet-stream", "buffer": b"not a checkpoint"}])
        page.get_by_text("Upload refused").first.wait_for(timeout=60_000)  # the upload PUT reached the app

        page.goto(f"{server.url}/Replay?demo=1", wait_until="domcontentloaded")
        page.get_by_role("button", name="Render replay").click(timeout=90_000)
        video = page.locator(".st-key-replay_video video")
        expect(video).to_be_attached(timeout=180_000)
        page.wait_for_function("() => document.querySelector('.st-key-replay_video video').readyState >= 1",
                               timeout=60_000)
        cookie = next(c["value"] for c in context.cookies() if c["name"] == "ppo_lab_login")
    finally:
        context.close()  # the browser session ends; what it loaded is tried again without it

    kinds = {"media": [u for _, u in loaded if "/media/" in u], "upload": [u for m, u in loaded if m == "PUT"],
             "stcore": [u for _, u in loaded if "/_stcore/" in u and "/health" not in u]}
    assert all(kinds.values()), {k: len(v) for k, v in kinds.items()}  # a video / downloads, an upload, _stcore
    assert any(u.endswith(".mp4") for u in kinds["media"]), kinds["media"]
    assert sockets and all("/_stcore/stream" in u for u in sockets)
    checked = 0
    for method, url in sorted(set(loaded)):
        if "/_ppo_lab/" in url or url.endswith("/_stcore/health"):
            continue  # the login page itself, and the health check's "ok"
        for cookie_value in (None, "forged.0.x"):
            status, location, body = fetch(server, method, url, cookie=cookie_value,
                                           body=b"x" * 1000 if method in ("PUT", "POST") else None)
            assert status in (303, 401), (method, url, status)
            assert status == 401 or "/_ppo_lab/login" in location, (url, location)
            assert b"secret-run" not in body and CHECKPOINT_BYTES not in body and b"ftyp" not in body
            checked += 1
    assert checked >= 10
    # The websocket handshake without the cookie is refused (a 403 before any message).
    import websockets.sync.client as ws_client
    from websockets.exceptions import InvalidStatus

    with pytest.raises(InvalidStatus) as refused:
        ws_client.connect(sockets[0], open_timeout=30).close()
    assert refused.value.response.status_code == 403
    assert fetch(server, "GET", f"{server.url}/_stcore/metrics", cookie=cookie)[0] == 200  # not logged out here


def test_guessing_from_one_address_is_locked_out(server: StreamlitServer) -> None:
    """A guesser behind a proxy on this machine: the server (uvicorn) takes the client's address from
    X-Forwarded-For when the connection comes from 127.0.0.1, so this locks out that address only."""
    from dashboard.logins import ADDRESS_LIMIT

    guesser = {"X-Forwarded-For": "203.0.113.7"}
    statuses = []
    for _ in range(ADDRESS_LIMIT + 1):
        statuses.append(fetch(server, "POST", f"{server.url}/_ppo_lab/login", body=b"password=guess",
                              headers=guesser)[0])
    assert statuses == [401] * ADDRESS_LIMIT + [429], statuses
    status, _, body = fetch(server, "POST", f"{server.url}/_ppo_lab/login",
                            body=urllib.parse.urlencode({"password": PASSWORD}).encode(), headers=guesser)
    assert status == 429 and b"Too many failed logins from this address" in body  # even the right one, for now
    status, location, _ = fetch(server, "POST", f"{server.url}/_ppo_lab/login",
                                body=urllib.parse.urlencode({"password": PASSWORD}).encode(),
                                headers={"X-Forwarded-For": "203.0.113.8"})
    assert status == 303 and location == "/"  # another address still logs in

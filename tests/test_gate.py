"""The password gate as ASGI middleware in front of a stand-in app: what a client without a login gets on every
kind of route, the signed cookie, logout ending a login (and its open websocket), and the throttle's lockouts
per address and over all addresses. The real server with a real browser: tests/e2e/test_login_e2e.py."""

from __future__ import annotations

import asyncio
from pathlib import Path
from typing import Any

import pytest

from dashboard.gate import COOKIE, LOGIN_PATH, LOGOUT_PATH, LoginGate
from dashboard.logins import ADDRESS_LIMIT, GLOBAL_LIMIT, LOCKOUT_S, Logins, Throttle

PASSWORD = "correct horse battery"


class FakeClock:
    def __init__(self) -> None:
        self.now = 1_000_000.0

    def __call__(self) -> float:
        return self.now


async def lab(scope: dict, receive: Any, send: Any) -> None:
    """The stand-in for Streamlit: every HTTP route answers lab data."""
    if scope["type"] == "websocket":
        await send({"type": "websocket.accept"})
        while (await receive())["type"] != "websocket.disconnect":
            await send({"type": "websocket.send", "text": "lab data"})
        return
    await send({"type": "http.response.start", "status": 200, "headers": []})
    await send({"type": "http.response.body", "body": b"LAB DATA"})


def make_gate(clock: FakeClock | None = None) -> LoginGate:
    clock = clock or FakeClock()
    return LoginGate(lab, password=lambda: PASSWORD, logins=Logins(clock=clock), throttle=Throttle(clock=clock),
                     wrong_password_delay_s=0.0)


def request(gate: LoginGate, method: str, path: str, *, body: bytes = b"", cookie: str | None = None,
            client: str = "10.0.0.1", headers: dict[str, str] | None = None) -> tuple[int, dict[str, str], bytes]:
    path, _, query = path.partition("?")
    raw = [(b"host", b"lab:8501"), *((k.lower().encode(), v.encode()) for k, v in (headers or {}).items())]
    if cookie:
        raw.append((b"cookie", f"{COOKIE}={cookie}".encode()))
    scope = {"type": "http", "method": method, "path": path, "raw_path": path.encode(), "query_string": query.encode(),
             "headers": raw, "client": (client, 5000), "scheme": "http"}
    sent: list[dict] = []
    chunks = [{"type": "http.request", "body": body, "more_body": False}]

    async def receive() -> dict:
        return chunks.pop(0) if chunks else {"type": "http.disconnect"}

    async def send(message: dict) -> None:
        sent.append(message)

    asyncio.run(gate(scope, receive, send))
    start = next(m for m in sent if m["type"] == "http.response.start")
    answer = {k.decode(): v.decode() for k, v in start["headers"]}
    return start["status"], answer, b"".join(m.get("body", b"") for m in sent if m["type"] == "http.response.body")


def log_in(gate: LoginGate, password: str = PASSWORD, client: str = "10.0.0.1") -> tuple[int, dict[str, str]]:
    status, headers, _ = request(gate, "POST", LOGIN_PATH, body=f"password={password}&next=/Live?run=3".encode(),
                                 client=client)
    return status, headers


def cookie_of(headers: dict[str, str]) -> str:
    return headers["set-cookie"].split(";")[0].split("=", 1)[1]


ROUTES = [("GET", "/media/0123456789abcdef.mp4"), ("GET", "/media/abc.bin"), ("GET", "/_stcore/metrics"),
          ("GET", "/_stcore/host-config"), ("PUT", "/_stcore/upload_file/s/f"), ("GET", "/static/js/index.js"),
          ("POST", "/_stcore/agent/interact"), ("GET", "//media/x.mp4"), ("GET", "/./_stcore/metrics")]


@pytest.mark.parametrize(("method", "path"), ROUTES)
def test_every_route_refuses_a_client_without_a_login(method: str, path: str) -> None:
    status, _, body = request(make_gate(), method, path, body=b"x" * 100_000)
    assert status == 401 and b"LAB DATA" not in body


def test_pages_lead_to_the_login_page_and_back_and_health_stays_open() -> None:
    gate = make_gate()
    status, headers, _ = request(gate, "GET", "/Live?run=3")
    assert status == 303 and headers["location"] == "/_ppo_lab/login?next=%2FLive%3Frun%3D3"
    status, _, page = request(gate, "GET", "/_ppo_lab/login?next=%2FLive%3Frun%3D3")
    assert status == 200 and b'type="password"' in page and b"LAB DATA" not in page and b"<script" not in page
    assert request(gate, "GET", "/_stcore/health")[2] == b"LAB DATA"  # (the stand-in's; Streamlit's says "ok")
    status, headers = log_in(gate)
    assert status == 303 and headers["location"] == "/Live?run=3"
    assert "HttpOnly" in headers["set-cookie"] and "SameSite=Lax" in headers["set-cookie"]
    assert "Max-Age=43200" in headers["set-cookie"]
    # Never anywhere else after the login: another site, or a scheme-relative "//elsewhere".
    for target in ("https://evil.example/", "//evil.example/x", "/\\evil.example"):
        status, headers, _ = request(gate, "POST", LOGIN_PATH, body=f"password={PASSWORD}&next={target}".encode())
        assert status == 303 and headers["location"] == "/"


def test_a_login_cookie_opens_every_route_until_it_is_forged_expired_or_logged_out() -> None:
    clock = FakeClock()
    gate = make_gate(clock)
    cookie = cookie_of(log_in(gate)[1])
    for method, path in ROUTES:
        assert request(gate, method, path, cookie=cookie)[2] == b"LAB DATA"
    login_id, expires, signature = cookie.split(".")
    for forged in (f"{login_id}.{int(expires) + 9999}.{signature}", f"x{login_id[1:]}.{expires}.{signature}",
                   "garbage", "a.b.c", "." * 5000):
        assert request(gate, "GET", "/media/a.mp4", cookie=forged)[0] == 401
    # A bare logout link (from another site) does not log out; the one the page gives (with its key) does.
    assert request(gate, "GET", LOGOUT_PATH, cookie=cookie)[0] == 303
    assert request(gate, "GET", "/media/a.mp4", cookie=cookie)[0] == 200
    key = gate.logins.logout_key(gate.logins.login_id(cookie))
    status, headers, _ = request(gate, "GET", f"{LOGOUT_PATH}?k={key}", cookie=cookie)
    assert status == 303 and "Max-Age=0" in headers["set-cookie"]
    assert request(gate, "GET", "/media/a.mp4", cookie=cookie)[0] == 401  # in every tab: it is the same cookie
    second = cookie_of(log_in(gate)[1])
    clock.now += 12 * 3600 + 1
    assert request(gate, "GET", "/media/a.mp4", cookie=second)[0] == 401  # expired


def test_logout_closes_the_open_websockets_of_that_login() -> None:
    gate = make_gate()
    cookie = cookie_of(log_in(gate)[1])

    async def scenario() -> tuple[list[dict], int]:
        inbox: asyncio.Queue[dict] = asyncio.Queue()
        await inbox.put({"type": "websocket.connect"})
        sent: list[dict] = []

        async def send(message: dict) -> None:
            sent.append(message)

        scope = {"type": "websocket", "path": "/_stcore/stream", "query_string": b"", "client": ("10.0.0.1", 1),
                 "headers": [(b"cookie", f"{COOKIE}={cookie}".encode())]}
        session = asyncio.create_task(gate(scope, inbox.get, send))
        await inbox.put({"type": "websocket.receive", "text": "rerun"})
        for _ in range(100):
            if any(m.get("text") == "lab data" for m in sent):
                break
            await asyncio.sleep(0.01)
        login_id = gate.logins.login_id(cookie)
        logout = {"type": "http", "method": "GET", "path": LOGOUT_PATH, "query_string":
                  f"k={gate.logins.logout_key(login_id)}".encode(), "headers": scope["headers"],
                  "client": ("10.0.0.1", 2)}

        async def ignore(message: dict) -> None:
            pass

        async def nothing() -> dict:
            return {"type": "http.request", "body": b""}

        await gate(logout, nothing, ignore)
        await asyncio.wait_for(session, timeout=10)  # the session ended: its receive said "disconnect"
        refused: list[dict] = []

        async def record(message: dict) -> None:
            refused.append(message)

        await gate(scope, inbox.get, record)  # and a new handshake with that cookie is refused
        return sent, refused[0]["type"] == "websocket.close"

    sent, refused = asyncio.run(scenario())
    assert sent[0]["type"] == "websocket.accept" and refused


def test_guessing_locks_out_the_address_then_the_whole_login() -> None:
    clock = FakeClock()
    gate = make_gate(clock)
    for _ in range(ADDRESS_LIMIT):
        assert log_in(gate, "wrong")[0] == 401
    status, headers = log_in(gate, PASSWORD)  # locked: not even the right password is checked now
    assert status == 429 and int(headers["retry-after"]) == LOCKOUT_S
    assert log_in(gate, PASSWORD, client="10.0.0.2")[0] == 303  # another address may still log in
    # Many addresses guessing together (each below its own limit) lock the login for everyone.
    for n in range(GLOBAL_LIMIT):
        log_in(gate, "wrong", client=f"10.1.{n // 4}.{n % 4}")
    assert log_in(gate, PASSWORD, client="10.9.9.9")[0] == 429
    clock.now += LOCKOUT_S + 1
    assert log_in(gate, PASSWORD, client="10.9.9.9")[0] == 303  # the lockout ends


def test_parallel_guesses_count_each_one() -> None:
    """Ten guesses at once from one address are ten attempts, not one (the count comes before the check)."""
    throttle = Throttle(clock=FakeClock())
    verdicts = [throttle.attempt("10.0.0.1") for _ in range(10)]
    assert sum(v.allowed for v in verdicts) == ADDRESS_LIMIT


def test_a_login_post_from_another_site_is_refused_and_large_bodies_are_not_read() -> None:
    gate = make_gate()
    status, _, _ = request(gate, "POST", LOGIN_PATH, body=f"password={PASSWORD}".encode(),
                           headers={"Origin": "https://evil.example"})
    assert status == 403
    assert request(gate, "POST", LOGIN_PATH, body=b"password=" + b"x" * 10_000)[0] == 413


def test_without_a_password_the_gate_lets_everything_through() -> None:
    gate = LoginGate(lab, password=lambda: None)
    assert request(gate, "GET", "/media/a.mp4")[2] == b"LAB DATA"


@pytest.mark.slow
def test_media_ids_are_keyed_by_a_secret_of_this_server_process(monkeypatch: pytest.MonkeyPatch) -> None:
    import subprocess
    import sys

    from streamlit.runtime import memory_media_file_storage as storage

    from dashboard.media_ids import salt_media_ids

    plain = storage._calculate_file_id(b"a replay video", "video/mp4")
    code = ("from dashboard.media_ids import salt_media_ids; salt_media_ids(); "
            "from streamlit.runtime import memory_media_file_storage as s; "
            "print(s._calculate_file_id(b'a replay video', 'video/mp4'))")
    ids = [subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[1]).stdout.strip() for _ in range(2)]
    assert ids[0] != ids[1] and plain not in ids and all(len(i) >= 32 for i in ids)  # a new server, new ids
    monkeypatch.setattr(storage, "_calculate_file_id", storage._calculate_file_id)  # restored after the test
    assert salt_media_ids() and salt_media_ids()  # wrapping twice is a no-op
    first = storage._calculate_file_id(b"a replay video", "video/mp4")
    assert first == storage._calculate_file_id(b"a replay video", "video/mp4") != plain  # stable within it


def test_under_a_base_path_the_gate_guards_and_serves_its_pages_there(monkeypatch: pytest.MonkeyPatch) -> None:
    """`--server.baseUrlPath lab` (a proxy's sub-path): the same rules under /lab/."""
    monkeypatch.setattr("dashboard.gate._base_path", lambda: "/lab")
    gate = make_gate()
    status, headers, _ = request(gate, "GET", "/lab/Live?run=3")
    assert status == 303 and headers["location"] == "/lab/_ppo_lab/login?next=%2Flab%2FLive%3Frun%3D3"
    assert b'action="/lab/_ppo_lab/login"' in request(gate, "GET", "/lab/_ppo_lab/login")[2]
    assert request(gate, "GET", "/lab/media/a.mp4")[0] == 401
    assert request(gate, "GET", "/lab/_stcore/health")[0] == 200
    status, headers, _ = request(gate, "POST", "/lab/_ppo_lab/login", body=f"password={PASSWORD}&next=/lab/".encode())
    assert status == 303 and headers["location"] == "/lab/" and "Path=/lab/" in headers["set-cookie"]
    assert request(gate, "GET", "/lab/media/a.mp4", cookie=cookie_of(headers))[2] == b"LAB DATA"


def test_only_the_exact_health_path_is_open() -> None:
    gate = make_gate()
    assert request(gate, "GET", "/_stcore/health")[0] == 200
    for path in ("//_stcore/health", "/./_stcore/health", "/_stcore/health/", "/_stcore/health/../metrics"):
        assert request(gate, "GET", path)[0] == 401, path


def test_a_websocket_ends_at_its_next_message_once_its_login_has_expired() -> None:
    clock = FakeClock()
    gate = make_gate(clock)
    cookie = cookie_of(log_in(gate)[1])

    async def scenario() -> list[dict]:
        inbox: asyncio.Queue[dict] = asyncio.Queue()
        sent: list[dict] = []

        async def send(message: dict) -> None:
            sent.append(message)

        scope = {"type": "websocket", "path": "/_stcore/stream", "query_string": b"", "client": ("10.0.0.1", 1),
                 "headers": [(b"cookie", f"{COOKIE}={cookie}".encode())]}
        for message in ({"type": "websocket.connect"}, {"type": "websocket.receive", "text": "rerun"}):
            await inbox.put(message)
        session = asyncio.create_task(gate(scope, inbox.get, send))
        for _ in range(100):  # the accept, then an answer to the connect and to the rerun
            if len(sent) == 3:
                break
            await asyncio.sleep(0.01)
        clock.now += 12 * 3600 + 1
        await inbox.put({"type": "websocket.receive", "text": "rerun"})
        await asyncio.wait_for(session, timeout=10)
        return sent

    sent = asyncio.run(scenario())
    assert [m.get("text") for m in sent] == [None, "lab data", "lab data"]  # nothing after the expiry

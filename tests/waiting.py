"""Polling with a hang guard, for tests that watch real processes change a real store."""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any

#: Only there so that a broken run fails the test instead of hanging CI; never a speed assertion.
HANG_GUARD_S = 90.0


def wait_until(condition: Callable[[], Any], what: str, timeout: float = HANG_GUARD_S) -> Any:
    """Poll ``condition`` every 50 ms until it returns something truthy, and return that."""
    deadline = time.monotonic() + timeout
    while True:
        value = condition()
        if value:
            return value
        if time.monotonic() > deadline:
            raise AssertionError(f"gave up waiting for {what} after {timeout} s")
        time.sleep(0.05)

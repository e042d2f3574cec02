"""Media ids that this server process alone can compute.

Streamlit names every file it serves under ``/media/`` (a replay video, each download button's bytes) by a
hash of its content, the same on every server and after every restart: whoever once saw a URL, or holds the
same file, knows it for good. The gate (dashboard/gate.py) already refuses ``/media/*`` without a login; on
top of that, :func:`salt_media_ids` keys those ids with a secret made when the server starts, so an id
learnt yesterday or computed from a file answers nothing today. Streamlit offers no setting for this, so it
wraps the storage's id function (a private one: if a Streamlit release renames it, nothing is wrapped, a
warning says so, and the gate still guards every media URL).
"""

from __future__ import annotations

import hashlib
import hmac
import logging
import secrets
from typing import Any

_LOG = logging.getLogger(__name__)
_SALT = secrets.token_bytes(32)


def salted(file_id: str) -> str:
    """This process's id for a file Streamlit would have called ``file_id`` (as long, still stable within
    the process, so Streamlit's own de-duplication of identical files keeps working)."""
    return hmac.new(_SALT, file_id.encode(), hashlib.sha256).hexdigest()[:max(32, len(file_id))]


def salt_media_ids() -> bool:
    """Wrap Streamlit's media id function once; False (with a warning) when it is not where expected."""
    from streamlit.runtime import memory_media_file_storage as storage

    original = getattr(storage, "_calculate_file_id", None)
    if original is None:
        _LOG.warning("streamlit.runtime.memory_media_file_storage._calculate_file_id is gone: media ids stay "
                     "Streamlit's own (the login gate still guards /media)")
        return False
    if getattr(original, "_ppo_lab_salted", False):
        return True

    def calculate_file_id(*args: Any, **kwargs: Any) -> str:
        return salted(original(*args, **kwargs))

    calculate_file_id._ppo_lab_salted = True  # type: ignore[attr-defined]
    storage._calculate_file_id = calculate_file_id
    return True

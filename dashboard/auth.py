"""An optional password in front of every page, and a warning when the dashboard is open to a network.

The dashboard can start processes and delete runs, so serving it beyond this machine without a login lets
anyone on the network do that. Opt in with the environment variable ``PPO_LAB_PASSWORD`` or, in
``.streamlit/secrets.toml``, ``[ppo_lab] password = "..."``. The password is compared in constant time
(``hmac.compare_digest`` of SHA-256 digests, so neither its length nor its bytes leak through timing) and a
wrong one costs a second. It is one shared secret for a small team; Streamlit's own OIDC login
(``st.login`` with an identity provider, configured in secrets.toml) is the stronger choice where one is
available (README, "Serving the dashboard to a team").
"""

from __future__ import annotations

import hashlib
import hmac
import os
import time

import streamlit as st

PASSWORD_ENV = "PPO_LAB_PASSWORD"
_SESSION_KEY = "_ppo_lab_logged_in"
LOOPBACK = ("127.0.0.1", "localhost", "::1")
WRONG_PASSWORD_DELAY_S = 1.0


def configured_password() -> str | None:
    """The dashboard's password, from the environment first, then Streamlit secrets; None: no login."""
    password = os.environ.get(PASSWORD_ENV)
    if password:
        return password
    try:
        section = st.secrets.get("ppo_lab", {})
        password = section.get("password") if hasattr(section, "get") else None
    except Exception:  # noqa: BLE001 - no secrets.toml (or an unreadable one) simply means no login
        return None
    return str(password) if password else None


def password_matches(entered: str, password: str) -> bool:
    """Constant-time comparison (of equal-length digests, so the password's length does not leak either)."""
    return hmac.compare_digest(hashlib.sha256(entered.encode()).digest(), hashlib.sha256(password.encode()).digest())


def listens_beyond_loopback() -> bool:
    """Whether the server accepts connections from other machines (``--server.address 0.0.0.0`` and the like)."""
    address = str(st.get_option("server.address") or "")
    return address not in LOOPBACK


def require_login() -> None:
    """Stop the page at a login form until this browser session has given the password (when one is set).

    Without a password: nothing to do, but a server that listens beyond loopback shows a warning on every page.
    """
    password = configured_password()
    if password is None:
        if listens_beyond_loopback():
            st.warning(f"This dashboard is open to the network ({st.get_option('server.address')}) without a "
                       f"login: anyone who can reach it can start processes and delete runs. Set {PASSWORD_ENV} "
                       "(or [ppo_lab] password in .streamlit/secrets.toml), or serve it on 127.0.0.1.",
                       icon=":material/lock_open:")
        return
    if st.session_state.get(_SESSION_KEY):
        with st.sidebar:
            if st.button("Log out", icon=":material/logout:", key="logout"):
                st.session_state.pop(_SESSION_KEY, None)
                st.rerun()
        return
    _login_form(password)
    st.stop()


def _login_form(password: str) -> None:
    st.title("PPO Lab", anchor=False)
    st.caption("This dashboard asks for its password before it shows anything.")
    with st.form("login", border=True, width=420):
        entered = st.text_input("password", type="password", key="login_password")
        submitted = st.form_submit_button("Log in", type="primary", icon=":material/login:")
    if submitted:
        if password_matches(entered, password):
            st.session_state[_SESSION_KEY] = True
            st.rerun()
        time.sleep(WRONG_PASSWORD_DELAY_S)  # makes guessing slow
        st.error("Wrong password.", icon=":material/lock:")

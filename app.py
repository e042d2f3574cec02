"""PPO Lab's dashboard: `streamlit run app.py`.

This entry point sets up the page chrome and the navigation, and is itself the Home page (the runs table).
The other pages live in ``pages/``; everything they share lives in ``dashboard/``.
"""

from __future__ import annotations

import streamlit as st

from dashboard import home

st.set_page_config(page_title="PPO Lab", page_icon=":material/rocket_launch:", layout="wide",
                   initial_sidebar_state="expanded")

navigation = st.navigation([
    st.Page(home.render, title="Home", icon=":material/home:", default=True),
    st.Page("pages/1_Train.py", title="Train", icon=":material/model_training:", url_path="Train"),
    st.Page("pages/2_Live.py", title="Live", icon=":material/monitoring:", url_path="Live"),
    st.Page("pages/3_Replay.py", title="Replay", icon=":material/movie:", url_path="Replay"),
    st.Page("pages/4_Checkpoints.py", title="Checkpoints", icon=":material/inventory_2:", url_path="Checkpoints"),
])
with st.sidebar:
    st.caption("**PPO Lab** — train, watch and replay PPO agents on Gymnasium environments.")
navigation.run()

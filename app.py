"""PPO Lab's dashboard: `streamlit run app.py`. This entry point is the Home page (the runs table).

The other pages live in ``pages/`` (Streamlit's multipage folder, so /Train, /Live, /Replay and
/Checkpoints are real URLs that work on their own, e.g. a bookmarked /Live?run=3); everything they
share lives in ``dashboard/``.
"""

from __future__ import annotations

from dashboard import home
from dashboard.widgets import page_setup

page_setup("Home")
home.render()

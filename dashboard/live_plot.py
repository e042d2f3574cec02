"""A plotly chart that stays mounted while its data changes: the Live page's reward and diagnostics charts.

Why not ``st.plotly_chart``: it hashes the figure into the element's id, so a chart whose data changes every
second is unmounted and drawn from scratch every second, and the user's zoom goes with the old plot. In a
browser on the same two cores as the trainer those redraws are most of what watching a run costs the run
(bench/dashboard_sps.py). Here one plot stays in the page and takes new data through ``Plotly.react``
(``dashboard/live_plot.js``, a ``st.components.v2`` component drawn straight into the page).

The figure goes to the browser only when it changed: the page memoises the encoded string, and Streamlit
calls the JavaScript again only when that string differs from the last one.
"""

from __future__ import annotations

import base64
import json
from pathlib import Path
from typing import Any

import numpy as np
import plotly
import streamlit as st
from streamlit.components import v1 as components_v1

CONFIG = {"displaylogo": False, "modeBarButtonsToRemove": ["lasso2d", "select2d"]}

# A v1 component is how Streamlit serves the files of a folder; this one serves the installed plotly
# package's own plotly.min.js (no CDN at run time, no 4.8 MB copy in the repo). It is never rendered.
_plotly_files = components_v1.declare_component("plotly_js", path=str(Path(plotly.__file__).parent / "package_data"))
_mount = st.components.v2.component("ppo_lab_live_plot", js=Path(__file__).with_name("live_plot.js").read_text(),
                                    isolate_styles=False)  # in the page itself: plotly.js styles the document


def plotly_url() -> str:
    """Where this server serves plotly.min.js (honours ``server.baseUrlPath``)."""
    base = str(st.get_option("server.baseUrlPath") or "").strip("/")
    return f"{'/' + base if base else ''}/component/{_plotly_files.name}/plotly.min.js"


def _typed_array(value: Any) -> dict[str, str]:
    """A numpy array as plotly.js's typed-array spec: base64 float64, exact, NaN kept (a gap in the line).

    Also far cheaper to encode and to parse than a JSON list of thousands of floats.
    """
    if not isinstance(value, np.ndarray):
        raise TypeError(f"{type(value).__name__} is not JSON serializable")
    data = np.ascontiguousarray(value, dtype="<f8")
    return {"dtype": "f8", "bdata": base64.b64encode(data.tobytes()).decode("ascii")}


def encode(figure: dict[str, Any], *, follow_video: str | None = None) -> str:
    """The component's data: the figure (from ``charts.*_spec``), the plot config, plotly.js's address.

    ``follow_video``: a CSS selector of the element holding a ``<video>`` whose x axis this chart shares
    in seconds (the Replay page); a vertical cursor then follows the video's playback position.
    """
    return json.dumps({"figure": figure, "config": CONFIG, "plotly_url": plotly_url(), "follow_video": follow_video},
                      default=_typed_array, separators=(",", ":"), allow_nan=False)


def live_plot(encoded: str, *, key: str) -> None:
    """Show the figure encoded by :func:`encode`; the same ``key`` keeps the same plot (and its zoom)."""
    _mount(key=key, data=encoded)

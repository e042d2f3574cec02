"""Plotly figures of the dashboard and the numerics behind them (smoothing, bands, downsampling).

Every trace is cut to at most a few thousand points with :func:`minmax_indices` before it reaches the
browser: a run of millions of steps has tens of thousands of episodes, and a browser redrawing that every
second stalls. Min/max per bucket keeps the spikes (a crash, a divergence) that plain striding would hide.
Figures carry a constant ``layout.uirevision`` so the user's zoom survives the once-a-second refresh.
"""

from __future__ import annotations

import copy
import functools
import itertools
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
import plotly.graph_objects as go
from plotly.subplots import make_subplots

from dashboard.series import RunSeries, XAxis, axis_title
from dashboard.theme import EVENT_COLOUR, PLOTLY_TEMPLATE, SOLVED_COLOUR
from ppo_core.common.records import DIAGNOSTIC_NAMES

DASHES = ("solid", "dot", "dash", "longdash", "dashdot")
MAX_POINTS = 3000  # per trace; min/max buckets keep the visual envelope at this size
# Schedules, not noisy measurements: smoothing would only blur where they change.
UNSMOOTHED = ("learning_rate",)

_TITLES = {"approx_kl": "approx KL", "sps": "steps / second"}  # the rest read as their names with spaces
DIAGNOSTIC_TITLES = {name: _TITLES.get(name, name.replace("_", " ")) for name in DIAGNOSTIC_NAMES}


# ---------------------------------------------------------------------- numerics
def minmax_indices(y: np.ndarray, max_points: int = MAX_POINTS) -> np.ndarray:
    """Indices of a subset of ``y`` of at most ``max_points`` that keeps each bucket's min and max.

    The first and last points are always kept (so a line starts and ends where the data does); indices
    come back sorted so x stays monotonic. NaNs never win a bucket unless the bucket is all NaN.
    """
    y = np.asarray(y, dtype=float)
    n = len(y)
    if max_points < 4:
        raise ValueError(f"max_points={max_points} is not allowed: at least 4")
    if n <= max_points:
        return np.arange(n)
    buckets = (max_points - 2) // 2
    size = -(-n // buckets)  # ceil
    padded = np.full(buckets * size, np.nan)
    padded[:n] = y
    grid = padded.reshape(buckets, size)
    all_nan = np.isnan(grid).all(axis=1)
    low = np.where(np.isnan(grid), np.inf, grid).argmin(axis=1)
    high = np.where(np.isnan(grid), -np.inf, grid).argmax(axis=1)
    low[all_nan] = 0
    high[all_nan] = 0
    offsets = np.arange(buckets) * size
    picked = np.concatenate([[0, n - 1], offsets + low, offsets + high])
    picked = picked[picked < n]
    return np.unique(picked)


def downsample(x: np.ndarray, y: np.ndarray, max_points: int = MAX_POINTS) -> tuple[np.ndarray, np.ndarray]:
    """(x, y) cut to at most ``max_points`` by :func:`minmax_indices` of y."""
    idx = minmax_indices(y, max_points)
    return np.asarray(x)[idx], np.asarray(y)[idx]


def moving_average(y: np.ndarray, window: int) -> np.ndarray:
    """Trailing mean over the last ``window`` values (fewer at the start), like 'mean of the last 100'."""
    if window < 1:
        raise ValueError(f"window={window} is not allowed: an integer >= 1")
    y = np.asarray(y, dtype=float)
    if not len(y):
        return y
    sums = np.cumsum(np.insert(y, 0, 0.0))
    idx = np.arange(1, len(y) + 1)
    start = np.maximum(idx - window, 0)
    return (sums[idx] - sums[start]) / (idx - start)


def ema(y: np.ndarray, weight: float) -> np.ndarray:
    """TensorBoard's smoothing: a debiased exponential moving average; weight 0 returns y unchanged."""
    if not 0.0 <= weight < 1.0:
        raise ValueError(f"smoothing={weight} is not allowed: [0, 1)")
    y = np.asarray(y, dtype=float)
    if weight == 0.0 or not len(y):
        return y
    finite = np.where(np.isfinite(y), y, 0.0)
    raw = np.fromiter(itertools.accumulate(finite, lambda acc, v: acc * weight + (1 - weight) * v, initial=0.0),
                      dtype=float, count=len(y) + 1)[1:]
    debias = 1.0 - weight ** np.arange(1, len(y) + 1)
    out = raw / debias
    out[~np.isfinite(y)] = np.nan
    return out


def band(curves: Sequence[tuple[np.ndarray, np.ndarray]], points: int = 400
         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Mean and std across runs of a group on a shared x grid (each curve linearly interpolated).

    The grid stops where the shortest run stops, so the band never averages a seed that has not got there.
    """
    usable = [(np.asarray(x, float), np.asarray(y, float)) for x, y in curves if len(x) >= 1]
    if not usable:
        empty = np.empty(0)
        return empty, empty, empty
    start = max(x[0] for x, _ in usable)
    stop = min(x[-1] for x, _ in usable)
    if stop < start:
        stop = start
    grid = np.linspace(start, stop, points if stop > start else 1)
    stacked = np.vstack([np.interp(grid, x, y) for x, y in usable])
    return grid, stacked.mean(axis=0), stacked.std(axis=0)


# ---------------------------------------------------------------------- figures
@dataclass(frozen=True)
class ShownRun:
    """One run as drawn: its data, legend label and colour."""

    series: RunSeries
    label: str
    colour: str
    dash: str = "solid"  # seeds of one group share a colour; the dash tells them apart in the diagnostics


@dataclass(frozen=True)
class ShownGroup:
    """Runs launched together (seeds of one config), drawn as mean ± std."""

    label: str
    colour: str
    members: tuple[RunSeries, ...]


@dataclass(frozen=True)
class EventMark:
    """A vertical marker, e.g. where hyperparameters were changed live (grey) or a health check fired."""

    x: float
    text: str
    colour: str = EVENT_COLOUR


@dataclass(frozen=True)
class EvalCurve:
    """A run's periodic deterministic evaluations: mean ± std of the episodes at each evaluated point."""

    label: str
    colour: str
    x: np.ndarray  # on the chart's x axis (RunSeries.steps_to_x of the evaluated steps)
    mean: np.ndarray
    std: np.ndarray
    episodes: int  # episodes per evaluation (the legend says it)


def _rgba(hex_colour: str, alpha: float) -> str:
    h = hex_colour.lstrip("#")
    r, g, b = (int(h[i:i + 2], 16) for i in (0, 2, 4))
    return f"rgba({r},{g},{b},{alpha})"


def _layout(revision: str, height: int) -> dict[str, Any]:
    """What every dashboard figure shares: the theme, the user's zoom kept across refreshes, the legend."""
    return {
        "template": PLOTLY_TEMPLATE,
        "uirevision": revision,  # constant across refreshes: plotly keeps the user's zoom and legend toggles
        "height": height,
        "margin": {"l": 10, "r": 10, "t": 36, "b": 10},
        "legend": {"orientation": "h", "yanchor": "bottom", "y": 1.02, "xanchor": "left", "x": 0},
        "hovermode": "x unified",
    }


def _line(x: np.ndarray, y: np.ndarray, **props: Any) -> dict[str, Any]:
    return {"type": "scatter", "mode": "lines", "x": np.asarray(x, dtype=float), "y": np.asarray(y, dtype=float),
            **props}


def reward_spec(runs: Sequence[ShownRun], *, x_axis: XAxis = "steps", window: int = 100,
                groups: Sequence[ShownGroup] = (), events: Sequence[EventMark] = (),
                evaluations: Sequence[EvalCurve] = (), show_raw: bool = True, solved: float | None = None,
                max_points: int = MAX_POINTS, height: int = 440) -> dict[str, Any]:
    """The notebook's plot, live: each episode's return (faint) and its trailing ``window`` mean (bold).

    ``solved``: the env's threshold (``ppo_core.envs.solved.solved_threshold``), drawn as a dashed line; None: none.
    ``evaluations``: periodic deterministic evaluations, a second line (markers with ± std bars) beside the
    training curve: the training mean is of sampled actions and a moving target, this is the policy's score.

    A plain figure dict (numpy arrays for the data), not a ``go.Figure``: the Live page rebuilds it every
    second while a run trains, and plotly's validating objects took most of the server's time doing so.
    """
    data: list[dict[str, Any]] = []
    for run in runs:
        s = run.series
        if not s.num_episodes:
            continue
        x, returns = s.episode_x(x_axis), s.episodes["ret"]
        if show_raw:
            data.append(_line(*downsample(x, returns, max_points), name=f"{run.label} episode return",
                              legendgroup=run.label, showlegend=False, hoverinfo="skip",
                              line={"color": _rgba(run.colour, 0.28), "width": 1}))
        data.append(_line(*downsample(x, moving_average(returns, window), max_points),
                          name=f"{run.label} ({window}-episode mean)", legendgroup=run.label,
                          line={"color": run.colour, "width": 2.4}))
    for group in groups:
        curves = [(m.episode_x(x_axis), moving_average(m.episodes["ret"], window))
                  for m in group.members if m.num_episodes]
        grid, mean, std = band(curves)
        if not len(grid):
            continue
        data.append(_line(np.concatenate([grid, grid[::-1]]), np.concatenate([mean + std, (mean - std)[::-1]]),
                          fill="toself", fillcolor=_rgba(group.colour, 0.18), line={"width": 0},
                          hoverinfo="skip", legendgroup=group.label, showlegend=False,
                          name=f"{group.label} ± std"))
        data.append(_line(grid, mean, legendgroup=group.label, name=f"{group.label} mean ± std ({len(curves)} seeds)",
                          line={"color": group.colour, "width": 2.4}))
    for curve in evaluations:
        if not len(curve.x):
            continue
        data.append(_line(curve.x, curve.mean, mode="lines+markers", name=f"{curve.label} evaluation "
                          f"({curve.episodes} episodes, deterministic)",
                          error_y={"type": "data", "array": np.asarray(curve.std, dtype=float), "visible": True,
                                   "color": _rgba(curve.colour, 0.5), "thickness": 1},
                          marker={"symbol": "diamond", "size": 7, "color": curve.colour},
                          line={"color": curve.colour, "width": 1.6, "dash": "dash"}))
    shapes: list[dict[str, Any]] = []
    annotations: list[dict[str, Any]] = []
    if solved is not None:
        shapes.append({"type": "line", "xref": "x domain", "x0": 0, "x1": 1, "yref": "y", "y0": solved, "y1": solved,
                       "line": {"color": SOLVED_COLOUR, "dash": "dash", "width": 1.5}})
        annotations.append({"text": f"solved ({solved:g})", "xref": "x domain", "x": 0, "xanchor": "left",
                            "yref": "y", "y": solved, "yanchor": "bottom", "showarrow": False,
                            "font": {"color": SOLVED_COLOUR}})
    for mark in events:
        shapes.append({"type": "line", "xref": "x", "x0": mark.x, "x1": mark.x, "yref": "y domain", "y0": 0, "y1": 1,
                       "line": {"color": mark.colour, "dash": "dot", "width": 1}})
        annotations.append({"x": mark.x, "y": 1, "yref": "paper", "text": mark.text, "showarrow": False,
                            "textangle": -90, "xanchor": "right", "yanchor": "top",
                            "font": {"size": 10, "color": mark.colour}})
    layout = _layout(f"reward-{x_axis}", height)
    layout.update(shapes=shapes, annotations=annotations, xaxis={"title": {"text": axis_title(x_axis)}},
                  yaxis={"title": {"text": "episode return"}})
    return {"data": data, "layout": layout}


def reward_figure(runs: Sequence[ShownRun], **options: Any) -> go.Figure:
    """:func:`reward_spec` as a ``go.Figure`` (for ``st.plotly_chart``, e.g. the Sweeps page)."""
    return go.Figure(reward_spec(runs, **options))


@functools.lru_cache(maxsize=8)
def _grid_layout(titles: tuple[str, ...], cols: int) -> dict[str, Any]:
    """make_subplots' axes domains and panel titles for ``titles`` (built once: make_subplots is slow)."""
    rows = -(-len(titles) // cols)
    grid = make_subplots(rows=rows, cols=cols, subplot_titles=titles, horizontal_spacing=0.06,
                         vertical_spacing=0.12)
    layout = grid.layout.to_plotly_json()
    layout.pop("template", None)  # plotly's default look, not the dashboard's
    for annotation in layout["annotations"]:
        annotation["font"] = {"size": 13}
    return layout


def diagnostics_spec(runs: Sequence[ShownRun], *, x_axis: XAxis = "steps", smoothing: float = 0.0,
                     columns: Sequence[str] = DIAGNOSTIC_NAMES, max_points: int = MAX_POINTS // 2,
                     cols: int = 3) -> dict[str, Any]:
    """Small multiples of the PPO diagnostics, one panel per quantity, every run in each panel."""
    rows = -(-len(columns) // cols)
    layout = _layout(f"diagnostics-{x_axis}", 250 * rows)
    layout.update(copy.deepcopy(_grid_layout(tuple(DIAGNOSTIC_TITLES.get(c, c) for c in columns), cols)))
    data: list[dict[str, Any]] = []
    for i, run in enumerate(runs):
        s = run.series
        if not len(s.metrics["global_step"]):
            continue
        x = s.metric_x(x_axis)
        for j, column in enumerate(columns):
            y = s.metrics[column] if column in UNSMOOTHED else ema(s.metrics[column], smoothing)
            if np.isnan(y).all():  # e.g. action std of a Discrete policy
                continue
            axis = "" if j == 0 else str(j + 1)
            data.append(_line(*downsample(x, y, max_points), name=run.label, legendgroup=run.label,
                              showlegend=(j == 0 and i < 50), xaxis=f"x{axis}", yaxis=f"y{axis}",
                              line={"color": run.colour, "width": 1.6, "dash": run.dash}))
            flat = _flat_range(y)
            if flat is not None and len(runs) == 1:
                # A constant (the learning rate without annealing) would get plotly's ±1 range around it
                # and read as 0; frame it around its own value instead.
                layout[f"yaxis{axis}"]["range"] = flat
    layout.update(hovermode="closest", showlegend=len(runs) > 1,
                  margin={**layout["margin"], "t": 56 if len(runs) > 1 else 30})
    return {"data": data, "layout": layout}


def diagnostics_figure(runs: Sequence[ShownRun], **options: Any) -> go.Figure:
    """:func:`diagnostics_spec` as a ``go.Figure``."""
    return go.Figure(diagnostics_spec(runs, **options))


@dataclass(frozen=True)
class ReplayEpisode:
    """The per-step arrays of one replayed episode, as the charts need them."""

    actions: np.ndarray  # (length, dims) or (length,)
    values: np.ndarray
    rewards: np.ndarray
    seed: int


def episode_offsets(lengths: Sequence[int], gap_frames: int) -> list[int]:
    """Frame index at which each episode starts in a video that joins them with ``gap_frames`` between."""
    offsets, position = [], 0
    for length in lengths:
        offsets.append(position)
        position += int(length) + gap_frames
    return offsets


def _flat_range(y: np.ndarray) -> list[float] | None:
    """[low, high] framing a series that does not vary, or None when it does (or is empty)."""
    finite = y[np.isfinite(y)]
    if not len(finite):
        return None
    low, high = float(finite.min()), float(finite.max())
    scale = max(abs(low), abs(high))
    if high - low > 1e-9 * max(scale, 1e-30):
        return None
    pad = 0.5 * scale if scale else 1.0
    return [low - pad, high + pad]


def replay_figure(episodes: Sequence[ReplayEpisode], *, fps: int = 50, gap_frames: int = 0,
                  action_labels: Sequence[str] = (), colour: str = "#4C78A8", height: int = 560,
                  revision: str = "replay") -> go.Figure:
    """Actions, the critic's value estimate and each step's reward against video time in seconds.

    Episodes sit where they play in the joined video (``gap_frames`` of pause between them), so the
    x axis reads in step with the player's clock.
    """
    fig = make_subplots(rows=3, cols=1, shared_xaxes=True, vertical_spacing=0.08,
                        subplot_titles=("actions", "critic value estimate", "reward per step"))
    palette = ("#F58518", "#54A24B", "#B279A2", "#E45756", "#72B7B2", "#EECA3B")  # not the value's blue
    offsets = episode_offsets([len(e.rewards) for e in episodes], gap_frames)
    for k, (episode, offset) in enumerate(zip(episodes, offsets, strict=True)):
        actions = np.asarray(episode.actions, dtype=float)
        if actions.ndim == 1:
            actions = actions[:, None]
        t = (offset + np.arange(len(episode.rewards))) / float(fps)
        for d in range(actions.shape[1]):
            name = action_labels[d] if d < len(action_labels) else f"action[{d}]"
            fig.add_trace(go.Scatter(x=t, y=actions[:, d], mode="lines", name=name, legendgroup=name,
                                     showlegend=(k == 0), line={"color": palette[d % len(palette)], "width": 1.4}),
                          row=1, col=1)
        fig.add_trace(go.Scatter(x=t, y=np.asarray(episode.values, dtype=float), mode="lines", name="value",
                                 legendgroup="value", showlegend=(k == 0), line={"color": colour, "width": 1.6}),
                      row=2, col=1)
        fig.add_trace(go.Scatter(x=t, y=np.asarray(episode.rewards, dtype=float), mode="lines", name="reward",
                                 legendgroup="reward", showlegend=(k == 0),
                                 line={"color": "#9D755D", "width": 1.2}), row=3, col=1)
        if k:  # where the next episode starts in the video
            fig.add_vline(x=offset / float(fps), line={"color": EVENT_COLOUR, "dash": "dot", "width": 1})
    fig.update_layout(**_layout(revision, height))
    fig.update_layout(hovermode="x unified", margin={"l": 10, "r": 10, "t": 64, "b": 10},
                      legend={"y": 1.08})
    fig.update_xaxes(title_text=f"seconds of video ({fps} steps per second)", row=3, col=1)
    return fig

"""Render a checkpoint's episodes as one MP4 (plus per-step arrays) and evaluate it, with server-wide caches.

Rendering a LunarLander episode and encoding it takes seconds; a page rerun (any widget touched) must not
repeat it. Results are cached per (checkpoint path, mtime, seeds, mode): a checkpoint that was overwritten
(latest.pt during training) has a new mtime, so it is rendered again rather than served stale.
No Streamlit here; the page passes progress callbacks.
"""

from __future__ import annotations

import threading
from collections import OrderedDict
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from dashboard.charts import ReplayEpisode

ProgressFn = Callable[[float, str], None]
GAP_SECONDS = 0.5  # the pause between joined episodes (the previous episode's dimmed last frame)
MAX_CACHED_REPLAYS = 12  # ~1 MB of video each
MAX_CACHED_EVALS = 64


@dataclass(frozen=True)
class ReplayResult:
    """What the Replay page shows for one checkpoint on some seeds."""

    video: bytes
    episodes: tuple[ReplayEpisode, ...]
    returns: tuple[float, ...]
    lengths: tuple[int, ...]
    ended: tuple[str, ...]  # "terminated" or "time limit" per episode
    action_labels: tuple[str, ...]
    fps: int
    gap_frames: int
    env_id: str
    global_step: int


class LruCache:
    """A small thread-safe LRU (several browser sessions share one server process)."""

    def __init__(self, size: int) -> None:
        self.size = size
        self._items: OrderedDict[Any, Any] = OrderedDict()
        self._lock = threading.Lock()

    def get(self, key: Any) -> Any:
        with self._lock:
            if key not in self._items:
                return None
            self._items.move_to_end(key)
            return self._items[key]

    def put(self, key: Any, value: Any) -> None:
        with self._lock:
            self._items[key] = value
            self._items.move_to_end(key)
            while len(self._items) > self.size:
                self._items.popitem(last=False)

    def __len__(self) -> int:
        return len(self._items)


_replays = LruCache(MAX_CACHED_REPLAYS)
_evals = LruCache(MAX_CACHED_EVALS)


def file_key(path: str | Path) -> tuple[str, float]:
    """(resolved path, mtime): the identity of one version of a checkpoint file."""
    resolved = Path(path).resolve()
    return str(resolved), resolved.stat().st_mtime


def replay_key(path: str | Path, seeds: Sequence[int], deterministic: bool) -> tuple[Any, ...]:
    return (*file_key(path), tuple(int(s) for s in seeds), bool(deterministic))


def cached_replay(path: str | Path, seeds: Sequence[int], deterministic: bool = True) -> ReplayResult | None:
    try:
        return _replays.get(replay_key(path, seeds, deterministic))
    except OSError:
        return None


def _quiet_torch() -> None:
    import torch

    torch.set_num_threads(1)  # 2 shared cores: the server must not take both from the training workers


def render_replay(path: str | Path, seeds: Sequence[int], deterministic: bool = True,
                  progress: ProgressFn | None = None) -> ReplayResult:
    """Play one episode per seed with the checkpoint's policy and encode them as one MP4 (cached).

    Raises CheckpointError (a ValueError) for an unreadable file and ConfigError for bad seeds.
    """
    key = replay_key(path, seeds, deterministic)
    hit = _replays.get(key)
    if hit is not None:
        return hit
    _quiet_torch()
    from ppo_core.policy import load_policy
    from ppo_core.replay import play_and_encode

    policy = load_policy(path)
    # Streaming: each frame goes to ffmpeg as it is rendered, so memory stays at a few frames (keeping
    # them all costs 720 kB a step: ~7 GB for ten 1000-step episodes) and encoding overlaps rendering.
    traces, video = play_and_encode(policy, list(seeds), deterministic=deterministic, gap_seconds=GAP_SECONDS,
                                    progress=progress)
    fps = traces[0].fps
    result = ReplayResult(
        video=video.data,
        episodes=tuple(ReplayEpisode(t.actions, t.values, t.rewards, t.seed) for t in traces),
        returns=tuple(t.total_return for t in traces),
        lengths=tuple(t.length for t in traces),
        ended=tuple("time limit" if t.truncated else "terminated" for t in traces),
        action_labels=tuple(traces[0].action_labels),
        fps=fps,
        gap_frames=round(GAP_SECONDS * fps),
        env_id=policy.env_id,
        global_step=policy.global_step,
    )
    _replays.put(key, result)
    return result


def cached_evaluation(path: str | Path, episodes: int, seed: int) -> Any:
    try:
        return _evals.get((*file_key(path), episodes, seed))
    except OSError:
        return None


def evaluate_checkpoint(path: str | Path, episodes: int = 100, seed: int = 0,
                        progress: Callable[[int, int], None] | None = None) -> Any:
    """``ppo_core.evaluation.evaluate`` of the checkpoint on fixed seeds seed..seed+episodes-1 (cached)."""
    key = (*file_key(path), episodes, seed)
    hit = _evals.get(key)
    if hit is not None:
        return hit
    _quiet_torch()
    from ppo_core.evaluation import evaluate
    from ppo_core.policy import load_policy

    result = evaluate(load_policy(path), episodes=episodes, seed=seed, deterministic=True, progress=progress)
    _evals.put(key, result)
    return result

"""A task only memory solves: a cue (+1 or -1) is shown at the first step, then hidden; at the last step the
agent must answer which it was (action 1 for +1, 0 for -1): +1 if right, -1 if wrong, nothing before.

The last observation is the same whatever the cue was, so a feed-forward policy answers at chance (mean return
about 0); a recurrent one can carry the cue in its state (mean return near 1).
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

ENV_ID = "PPOLabCueRecall-v0"
EPISODE_STEPS = 3


class CueRecall(gym.Env):
    """obs = [cue shown now, is this the question]; Discrete(2) answers. Renders a tiny frame (for replays)."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 4}

    def __init__(self, render_mode: str | None = None) -> None:
        self.render_mode = render_mode
        self.observation_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.action_space = gym.spaces.Discrete(2)
        self._cue, self._t = 1.0, 0

    def reset(self, *, seed: int | None = None, options: Any = None) -> tuple[np.ndarray, dict]:
        super().reset(seed=seed)
        self._cue = 1.0 if self.np_random.random() < 0.5 else -1.0
        self._t = 0
        return np.array([self._cue, 0.0], np.float32), {}

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict]:
        self._t += 1
        if self._t < EPISODE_STEPS:
            question = float(self._t == EPISODE_STEPS - 1)
            return np.array([0.0, question], np.float32), 0.0, False, False, {}
        right = (int(action) == 1) == (self._cue > 0)
        return np.zeros(2, np.float32), 1.0 if right else -1.0, True, False, {}


    def render(self) -> np.ndarray:
        frame = np.zeros((16, 16, 3), np.uint8)
        frame[..., 0 if self._cue > 0 else 2] = 40 * (self._t + 1)
        return frame


def register() -> str:
    """Register the env with Gymnasium once; returns its id."""
    if ENV_ID not in gym.registry:
        gym.register(ENV_ID, entry_point=CueRecall)
    return ENV_ID

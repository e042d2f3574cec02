"""MinAtar (Young & Tian 2019, the ``minatar`` package): five Atari-like games on a 10x10 grid, through the lab as any
image env.

Its ids are the package's own (``MinAtar/Breakout-v1``, ``-v0`` with the full 6-action set), registered with
Gymnasium when such an id is first looked up (:func:`register_envs`; the games are code, nothing is downloaded).
Its observations are booleans (10, 10, C), one channel per kind of object; :class:`GridFrames` turns them into the
lab's frame layout, uint8 (C, H, W) with 0 / 255, so the buffer, ONNX export (uint8 input), the network's view and
the CNN's 1/255 scaling work as for Atari. Its rgb_array render is a 10x10 float picture; :class:`GridPicture`
draws it enlarged as uint8 RGB, big enough to watch in Replay.

The games have no time limit of their own (Freeway ends after 2500 frames; Breakout refills its bricks forever),
so :data:`MAX_EPISODE_STEPS` caps an episode (a truncation): a deterministic policy that never misses would
otherwise keep an evaluation running for ever. ``env_kwargs={"max_episode_steps": N}`` sets another cap.

No torch and no ``minatar`` import at module level: config validation and the CLI's --help import this.
"""

from __future__ import annotations

from typing import Any

import gymnasium as gym
import numpy as np

from ppo_core.config.values import ConfigError

#: The namespace of MinAtar's Gymnasium ids.
NAMESPACE = "MinAtar/"
#: Episode cap (agent steps; one MinAtar step is one frame): far above what the presets' budgets reach in score.
MAX_EPISODE_STEPS = 10_000
#: Pixels per grid cell in the rendered picture: 10 cells -> 160 pixels a side (a multiple of 16, as video wants).
CELL_PIXELS = 16
#: Frames per second of a replay: MinAtar's own display holds each frame 50 ms.
RENDER_FPS = 20


def is_minatar(env_id: str) -> bool:
    return env_id.startswith(NAMESPACE)


def register_envs(env_id: str) -> None:
    """Register MinAtar's envs before a ``MinAtar/`` id is looked up (late: its import pulls matplotlib and
    seaborn, which no other env should pay for)."""
    if is_minatar(env_id) and env_id not in gym.registry:
        from minatar.gym import register_envs as register_minatar  # late: see above

        register_minatar()


def make_kwargs(env_id: str, kwargs: dict[str, Any]) -> dict[str, Any]:
    """``kwargs`` for ``gym.make`` with the episode cap added unless the run set its own."""
    if is_minatar(env_id):
        kwargs.setdefault("max_episode_steps", MAX_EPISODE_STEPS)
    return kwargs


class GridFrames(gym.ObservationWrapper):
    """Boolean (H, W, C) grids as uint8 (C, H, W) frames of 0 and 255 (the lab's image layout).

    Also forgets the previous episode's action at reset: MinAtar's sticky actions repeat the last action with
    probability 0.1 and keep it across resets, so an episode on a seed would depend on the episode played
    before it; cleared, a replay of seed ``s`` plays what evaluation's episode on ``s`` played."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        height, width, channels = env.observation_space.shape
        self.observation_space = gym.spaces.Box(0, 255, (channels, height, width), np.uint8)

    def reset(self, **kwargs: Any) -> tuple[np.ndarray, dict[str, Any]]:
        game = getattr(self.env.unwrapped, "game", None)
        if game is not None:
            game.last_action = 0
        return super().reset(**kwargs)

    def observation(self, observation: np.ndarray) -> np.ndarray:
        # transpose + a C-order astype: np.moveaxis's axis checks cost more than the copy itself at this size, and
        # this runs every step (BENCHMARKS.md, "MinAtar vs SB3 at 1M steps")
        return observation.transpose(2, 0, 1).astype(np.uint8, order="C") * np.uint8(255)


class GridPicture(gym.Wrapper):
    """``render()`` as uint8 RGB, each grid cell CELL_PIXELS wide (MinAtar draws 10x10 floats in [0, 1])."""

    def __init__(self, env: gym.Env) -> None:
        super().__init__(env)
        self.metadata = {**env.metadata, "render_fps": RENDER_FPS}

    def render(self) -> Any:
        picture = self.env.render()
        if picture is None or self.render_mode != "rgb_array":
            return picture
        rgb = np.clip(np.rint(np.asarray(picture, dtype=np.float64) * 255.0), 0, 255).astype(np.uint8)
        return np.ascontiguousarray(rgb.repeat(CELL_PIXELS, axis=0).repeat(CELL_PIXELS, axis=1))


def preprocess(env: gym.Env, pipeline: Any, env_id: str) -> gym.Env:
    """A MinAtar env as the lab's uint8 (C, H, W) frames; of the pixel fields only frame_stack applies (the grids
    are already small and per-object, and their trail channels show motion): the others are a ConfigError."""
    for name, value in pipeline.changed():
        if name != "frame_stack":
            raise ConfigError(name, value, f"applies to pixel frames; {env_id}'s observations are a 10x10 grid of "
                                           "object channels: leave it at its default (frame_stack applies)")
    env = GridPicture(GridFrames(env))
    if pipeline.frame_stack > 1:
        channels, height, width = env.observation_space.shape
        stacked = gym.wrappers.FrameStackObservation(env, pipeline.frame_stack)
        shape = (pipeline.frame_stack * channels, height, width)
        env = gym.wrappers.TransformObservation(stacked, lambda obs: np.asarray(obs).reshape(shape),
                                                gym.spaces.Box(0, 255, shape, np.uint8))
    return env


__all__ = ["CELL_PIXELS", "MAX_EPISODE_STEPS", "NAMESPACE", "GridFrames", "GridPicture", "is_minatar", "make_kwargs",
           "preprocess", "register_envs"]

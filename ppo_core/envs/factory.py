"""Environment ids, the spaces PPO Lab supports, and vector envs built the way the trainer needs them.

The trainer only ever sees flat float observations and either a 1-D Box or a Discrete action space;
everything else is refused here, up front, with a ConfigError naming ``env_id``.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np
from gymnasium.vector import AsyncVectorEnv, AutoresetMode, VectorEnv

from ppo_core.common.untrusted import cut
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.config.values import ConfigError
from ppo_core.envs import pixels
from ppo_core.envs.names import resolve_env_id
from ppo_core.envs.pixels import Pipeline
from ppo_core.envs.solved import solved_threshold

_EXAMPLES = "e.g. LunarLanderContinuous-v3, Pendulum-v1, BipedalWalker-v3, LunarLander-v3, CartPole-v1"


@dataclass(frozen=True)
class SpaceSpec:
    """What the networks and the action conversion need to know about an env's spaces.

    ``action_dim`` is the number of action components for a Box and the number of choices for a Discrete.
    ``low``/``high`` are the Box bounds (None for Discrete); ``start`` is Discrete's first action.
    ``obs_shape`` is (C, H, W) for image observations (uint8 frames after the run's preprocessing, ppo_core/
    pixels.py; ``obs_dim`` is then their size), None for flat ones.
    """

    obs_dim: int
    discrete: bool
    action_dim: int
    low: tuple[float, ...] | None = None
    high: tuple[float, ...] | None = None
    start: int = 0
    obs_shape: tuple[int, ...] | None = None

    @property
    def rescales(self) -> bool:
        """True when the policy's [-1, 1] output has to be mapped onto other finite bounds (Pendulum)."""
        if self.discrete or self.low is None or self.high is None:
            return False
        finite = all(np.isfinite(self.low)) and all(np.isfinite(self.high))
        return finite and (any(x != -1.0 for x in self.low) or any(x != 1.0 for x in self.high))

    @functools.cached_property
    def _box_arrays(self) -> tuple[np.ndarray, np.ndarray, bool]:
        # Built once: to_env_actions runs at every vector step.
        return np.asarray(self.low, dtype=np.float32), np.asarray(self.high, dtype=np.float32), self.rescales

    def to_dict(self) -> dict[str, Any]:
        data = {"obs_dim": self.obs_dim, "discrete": self.discrete, "action_dim": self.action_dim,
                "low": list(self.low) if self.low is not None else None,
                "high": list(self.high) if self.high is not None else None, "start": self.start}
        if self.obs_shape is not None:  # absent for flat observations, as in files written before images
            data["obs_shape"] = list(self.obs_shape)
        return data

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> SpaceSpec:
        low, high, shape = data.get("low"), data.get("high"), data.get("obs_shape")
        return cls(int(data["obs_dim"]), bool(data["discrete"]), int(data["action_dim"]),
                   tuple(float(x) for x in low) if low is not None else None,
                   tuple(float(x) for x in high) if high is not None else None, int(data.get("start", 0)),
                   tuple(int(n) for n in shape) if shape is not None else None)


def check_env_supported(env_id: str) -> SpaceSpec:
    """Raise ConfigError("env_id", ...) unless the env exists and has spaces we can train on; return them."""
    if not isinstance(env_id, str) or not env_id.strip():
        raise ConfigError("env_id", env_id, f"a registered Gymnasium environment id ({_EXAMPLES})")
    return _space_spec(resolve_env_id(env_id)[0], env_id, Pipeline())


def env_spec(cfg: PPOConfig) -> SpaceSpec:
    """The spaces the run's networks see: the env's, after the config's image preprocessing (pixels.py)."""
    if not isinstance(cfg.env_id, str) or not cfg.env_id.strip():
        return check_env_supported(cfg.env_id)
    return _space_spec(resolve_env_id(cfg.env_id)[0], cfg.env_id, Pipeline.of(cfg))


def check_config(cfg: PPOConfig) -> SpaceSpec:
    """Validate ``cfg`` completely: its values (``cfg.validate``) and what needs the env: that it exists with
    spaces we can train on, and a solved threshold when ``stop_when_solved``. Returns the env's spaces."""
    cfg.validate()
    return check_config_env(cfg)


def check_config_env(cfg: PPOConfig) -> SpaceSpec:
    """The env half of :func:`check_config` (its values already checked)."""
    spec = env_spec(cfg)
    pixels.check_networks(cfg, spec.obs_shape is not None, cfg.env_id)
    if cfg.stop_when_solved:
        if solved_threshold(cfg.env_id) is None:
            raise ConfigError("stop_when_solved", True, f"{cfg.env_id} has no solved threshold (no "
                              "reward_threshold in its spec, no preset target): use target_return")
    return spec


@functools.lru_cache(maxsize=64)
def _space_spec(canonical: str, given: str, pipeline: Pipeline) -> SpaceSpec:
    # Cached: making an env to look at its spaces costs milliseconds, and validation runs often.
    try:
        pixels.register_envs(canonical)
        gym.spec(canonical)
    except gym.error.Error as exc:
        raise ConfigError("env_id", given, f"a registered Gymnasium environment id ({_EXAMPLES}); "
                                           f"Gymnasium says: {cut(str(exc), 200)}") from None
    try:
        env = pixels.make_env(canonical, pipeline, given=given)
    except ConfigError:
        raise
    except Exception as exc:  # a missing optional dependency (mujoco, ale-py...) surfaces here
        raise ConfigError("env_id", given, f"an environment that can be created here; creating it failed: "
                                           f"{type(exc).__name__}: {cut(str(exc), 200)}") from None
    try:
        return space_spec(env.observation_space, env.action_space, given)
    finally:
        env.close()


def space_spec(observation_space: gym.Space, action_space: gym.Space, env_id: str = "?") -> SpaceSpec:
    """Describe supported spaces, or raise ConfigError("env_id", ...) saying which space is the problem.
    Image observations are those ``pixels.preprocess`` returns: uint8 (C, H, W)."""
    image = pixels.image_shape(observation_space)
    if image is None:
        return _flat_space_spec(observation_space, action_space, env_id)
    flat = gym.spaces.Box(0, 255, (int(np.prod(image)),), np.uint8)
    return dataclasses.replace(_flat_space_spec(flat, action_space, env_id), obs_shape=image)


def _flat_space_spec(observation_space: gym.Space, action_space: gym.Space, env_id: str) -> SpaceSpec:
    obs = observation_space
    if not isinstance(obs, gym.spaces.Box) or len(obs.shape) != 1:
        raise ConfigError("env_id", env_id, f"an environment with flat (1-D Box) observations; it has {obs}")
    act = action_space
    if isinstance(act, gym.spaces.Discrete):
        return SpaceSpec(obs.shape[0], True, int(act.n), start=int(act.start))
    if isinstance(act, gym.spaces.Box) and len(act.shape) == 1:
        return SpaceSpec(obs.shape[0], False, act.shape[0],
                         tuple(float(x) for x in act.low), tuple(float(x) for x in act.high))
    raise ConfigError("env_id", env_id, f"an environment with a 1-D Box or a Discrete action space; it has {act}")


def to_env_actions(actions: np.ndarray, spec: SpaceSpec) -> np.ndarray:
    """Turn the policy's raw (unclipped) actions into actions the env accepts.

    Box: the Gaussian lives in [-1, 1] (tanh mean), so it is rescaled onto finite bounds that differ from
    [-1, 1] and then clipped to the bounds. Discrete: integer indices shifted by the space's start.
    """
    if spec.discrete:
        return actions.astype(np.int64) + spec.start
    if spec.low is None or spec.high is None:
        return actions
    low, high, rescales = spec._box_arrays
    if rescales:
        actions = low + (actions + 1.0) * 0.5 * (high - low)
    return np.clip(actions, low, high).astype(np.float32, copy=False)


def _make_one(env_id: str, pipeline: Pipeline = Pipeline()) -> gym.Env:
    # Module-level (not a lambda) so AsyncVectorEnv can pickle it. The passive env checker only
    # re-validates spaces we already checked and costs time on every step (pixels.make_env turns it off).
    return pixels.make_env(env_id, pipeline)


def make_env(env_id: str, config: PPOConfig | None = None, render_mode: str | None = None) -> gym.Env:
    """One env of ``env_id`` with the image preprocessing of ``config`` (a run's or a policy's), as evaluation
    and replay play it; old ids are mapped like in training."""
    check_env_supported(env_id)
    return pixels.make_env(resolve_env_id(env_id)[0], Pipeline.of(config), render_mode=render_mode, given=env_id)


class SameStepVectorEnv:
    """Gymnasium's ``SyncVectorEnv(autoreset_mode=SAME_STEP)`` for what the trainer uses of it, leaner.

    Why: SyncVectorEnv's step is written for every autoreset mode and space (per-env mode checks,
    ``iterate`` over the action space, ``_add_info`` merging per env, ``concatenate``), a visible share of a
    rollout with envs this cheap (docs/benchmarks-archive.md §1). This loop does the same for
    flat Box observations: step each env (its wrappers from gym.make, TimeLimit included, untouched); where
    one ended, keep its last observation in ``info["final_obs"]`` (mask ``info["_final_obs"]``) and reset
    it at once. tests/test_envs.py checks it against SyncVectorEnv step by step (observations, rewards,
    terminations, truncations, final observations) on LunarLander, Pendulum and CartPole.
    The arrays it returns are reused by the next step (like SyncVectorEnv(copy=False)).
    """

    def __init__(self, env_fns: list[Any]) -> None:
        self.envs = [fn() for fn in env_fns]
        self.num_envs = len(self.envs)
        first = self.envs[0]
        self.single_observation_space, self.single_action_space = first.observation_space, first.action_space
        self._obs = np.zeros((self.num_envs, *first.observation_space.shape), dtype=first.observation_space.dtype)
        self._rewards = np.zeros(self.num_envs, dtype=np.float64)
        self._terminated = np.zeros(self.num_envs, dtype=np.bool_)
        self._truncated = np.zeros(self.num_envs, dtype=np.bool_)

    def reset(self, *, seed: int | None = None) -> tuple[np.ndarray, dict[str, Any]]:
        """Reset every env; env i gets ``seed + i`` (as SyncVectorEnv)."""
        for i, env in enumerate(self.envs):
            self._obs[i], _ = env.reset(seed=None if seed is None else seed + i)
        return self._obs, {}

    def step(self, actions: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, dict[str, Any]]:
        info: dict[str, Any] = {}
        obs, rewards, terminated, truncated = self._obs, self._rewards, self._terminated, self._truncated
        for i, env in enumerate(self.envs):
            ob, rewards[i], terminated[i], truncated[i], env_info = env.step(actions[i])
            if env_info.get(pixels.LIFE_LOSS):  # an Atari life lost mid-game (pixels.LifeLossInfo)
                info.setdefault(pixels.LIFE_LOSS, np.zeros(self.num_envs, dtype=np.bool_))[i] = True
            if terminated[i] or truncated[i]:
                if "final_obs" not in info:
                    info = {"final_obs": np.full(self.num_envs, None, dtype=object),
                            "_final_obs": np.zeros(self.num_envs, dtype=np.bool_)}
                info["final_obs"][i], info["_final_obs"][i] = ob, True
                ob, _ = env.reset()
            obs[i] = ob
        return obs, rewards, terminated, truncated, info

    def close(self) -> None:
        for env in self.envs:
            env.close()


def make_vec_env(cfg: PPOConfig, seed: int, num_envs: int | None = None) -> VectorEnv | SameStepVectorEnv:
    """The vector env of a training run: cfg.num_envs copies (or ``num_envs``: one shard's share of them)
    with SAME_STEP autoreset: SameStepVectorEnv for 'sync', Gymnasium's AsyncVectorEnv (spaces seeded with
    ``seed``) for 'async'.

    SAME_STEP puts a finished episode's last observation in ``info["final_obs"]`` and returns the reset
    observation at once, so every stored transition is real (no "ghost" reset steps). The caller seeds
    the episodes with ``envs.reset(seed=seed)`` (env i gets seed + i). Sync and async give identical
    numbers for the same seed.
    """
    canonical, _ = resolve_env_id(cfg.env_id)
    env_spec(cfg)
    fns = [functools.partial(_make_one, canonical, Pipeline.of(cfg)) for _ in range(num_envs or cfg.num_envs)]
    if cfg.vector_mode == "async":
        envs = AsyncVectorEnv(fns, shared_memory=True, copy=True, autoreset_mode=AutoresetMode.SAME_STEP)
        envs.action_space.seed(seed)
        envs.observation_space.seed(seed)
        return envs
    return SameStepVectorEnv(fns)


def make_render_env(env_id: str, config: PPOConfig | None = None) -> gym.Env:
    """One env rendering rgb_array frames, for replays (old ids are mapped like in training), with the image
    preprocessing of ``config``."""
    return make_env(env_id, config, render_mode="rgb_array")

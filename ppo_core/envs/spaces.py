"""Which Gymnasium spaces the lab trains on, and how a structured observation becomes the MLP's flat input.

Observations: Box of any shape, Discrete, MultiDiscrete, MultiBinary and Dict / Tuple of those (nested too).
Training flattens them with Gymnasium's own ``FlattenObservation`` (``gymnasium.spaces.utils.flatten``: a Box
reshaped, a Discrete one-hot, each part encoded and the parts concatenated in the space's order, as SB3's
MultiInputPolicy does). The layout of that flat vector is kept as :class:`ObsPart` leaves (in a checkpoint's
``spaces``), so a policy can encode raw observations and batches of them without the env
(:func:`encode_batch`, tested against ``flatten``), and the ONNX graph can take each part as a named input.
Image parts (uint8 Box of 2+ dimensions) of a Dict or Tuple are refused: a whole image observation goes to the
CNN encoder (envs/pixels.py, algorithm/cnn.py), a part of one does not yet.

Actions: Box of any shape (flattened for the Gaussian, reshaped back), Discrete, MultiDiscrete, MultiBinary
(factorised distributions, ``ppo_core.algorithm.distributions``). :func:`action_layout` describes them.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

#: The action kinds and what the actor's distribution is.
ACTION_KINDS = {"box": "diagonal Gaussian", "discrete": "categorical",
                "multi_discrete": "one categorical per component", "multi_binary": "one Bernoulli per bit"}


class UnsupportedSpace(ValueError):
    """A space the lab cannot train on; the message says which part and why (one sentence's clause)."""


@dataclass(frozen=True)
class ObsPart:
    """One leaf of an observation space, in the order ``flatten`` concatenates them.

    ``name``: the path of keys / indices ("obs" for a plain space, "position", "sensors.0"); ``kind``: box,
    discrete, multi_discrete or multi_binary; ``shape``: the leaf's own shape; ``sizes``: the one-hot widths
    (Discrete: (n,), MultiDiscrete: nvec flattened); ``starts``: their first values.
    """

    name: str
    kind: str
    shape: tuple[int, ...]
    sizes: tuple[int, ...] = ()
    starts: tuple[int, ...] = ()

    @property
    def width(self) -> int:
        """Columns of the flat vector this part fills."""
        return sum(self.sizes) if self.kind in ("discrete", "multi_discrete") else int(np.prod(self.shape, dtype=int))

    @property
    def integer(self) -> bool:
        """Whether its raw values are integers (Discrete, MultiDiscrete, MultiBinary)."""
        return self.kind != "box"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "kind": self.kind, "shape": list(self.shape), "sizes": list(self.sizes),
                "starts": list(self.starts)}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> ObsPart:
        return cls(str(data["name"]), str(data["kind"]), tuple(int(x) for x in data["shape"]),
                   tuple(int(x) for x in data.get("sizes", ())), tuple(int(x) for x in data.get("starts", ())))


def obs_parts(space: gym.Space, name: str = "obs") -> tuple[ObsPart, ...]:
    """The leaves of an observation space in ``flatten``'s order; UnsupportedSpace for anything else."""
    if isinstance(space, gym.spaces.Dict):
        return tuple(p for key, sub in space.spaces.items() for p in obs_parts(sub, _join(name, str(key))))
    if isinstance(space, gym.spaces.Tuple):
        return tuple(p for i, sub in enumerate(space.spaces) for p in obs_parts(sub, _join(name, str(i))))
    if isinstance(space, gym.spaces.Box):
        if space.dtype == np.uint8 and len(space.shape) >= 2:
            raise UnsupportedSpace(f"its observation part {name!r} is an image ({space}); the CNN encoder reads "
                                   "whole image observations, not image parts of a Dict or Tuple (not supported yet)")
        return (ObsPart(name, "box", tuple(int(x) for x in space.shape)),)
    if isinstance(space, gym.spaces.Discrete):
        return (ObsPart(name, "discrete", (), (int(space.n),), (int(space.start),)),)
    if isinstance(space, gym.spaces.MultiDiscrete):
        return (ObsPart(name, "multi_discrete", tuple(int(x) for x in space.shape),
                        tuple(int(x) for x in space.nvec.reshape(-1)), tuple(int(x) for x in space.start.reshape(-1))),)
    if isinstance(space, gym.spaces.MultiBinary):
        return (ObsPart(name, "multi_binary", tuple(int(x) for x in np.atleast_1d(space.shape))),)
    raise UnsupportedSpace(f"its observation part {name!r} is a {type(space).__name__} ({space}); supported: Box, "
                           "Discrete, MultiDiscrete, MultiBinary, and Dict / Tuple of them")


def _join(prefix: str, key: str) -> str:
    return key if prefix == "obs" else f"{prefix}.{key}"


def needs_flattening(space: gym.Space) -> bool:
    """False for the flat float Box the trainer takes as it is (the lander path stays untouched)."""
    return not (isinstance(space, gym.spaces.Box) and len(space.shape) == 1 and space.dtype != np.uint8)


def leaves(parts: tuple[ObsPart, ...], obs: Any) -> list[np.ndarray]:
    """The raw values of each part from an observation (a dict / tuple tree, or an array for one part)."""
    if len(parts) == 1 and parts[0].name == "obs":
        return [np.asarray(obs)]
    out = []
    for part in parts:
        node = obs
        for key in part.name.split("."):
            node = node[int(key)] if isinstance(node, (tuple, list)) else node[key]
        out.append(np.asarray(node))
    return out


def encode_batch(parts: tuple[ObsPart, ...], obs: Any) -> tuple[np.ndarray, bool]:
    """Raw observation(s) -> (float64 [batch, width], whether one observation was given).

    What ``gymnasium.spaces.utils.flatten`` gives per observation (tests check it), for a batch at once:
    each part's values carry a leading batch dimension, or none for a single observation."""
    values = leaves(parts, obs)
    single = values[0].ndim == len(parts[0].shape)
    columns = []
    for part, value in zip(parts, values, strict=True):
        rows = value.reshape(1 if single else value.shape[0], -1)
        if part.kind in ("discrete", "multi_discrete"):
            offsets = np.concatenate([[0], np.cumsum(part.sizes)[:-1]])
            hot = np.zeros((rows.shape[0], sum(part.sizes)))
            index = rows.astype(np.int64) - np.asarray(part.starts) + offsets
            np.put_along_axis(hot, index, 1.0, axis=1)
            columns.append(hot)
        else:
            columns.append(rows.astype(np.float64))
    return np.concatenate(columns, axis=1), single


@dataclass(frozen=True)
class ActionLayout:
    """An action space as the actor sees it: its kind, the env's shape, per-component choices and starts."""

    kind: str
    shape: tuple[int, ...]
    sizes: tuple[int, ...] = ()  # MultiDiscrete: nvec flattened
    starts: tuple[int, ...] = ()


def action_layout(space: gym.Space) -> ActionLayout:
    """Describe a supported action space; UnsupportedSpace otherwise."""
    if isinstance(space, gym.spaces.Box):
        return ActionLayout("box", tuple(int(x) for x in space.shape))
    if isinstance(space, gym.spaces.Discrete):
        return ActionLayout("discrete", (), (int(space.n),), (int(space.start),))
    if isinstance(space, gym.spaces.MultiDiscrete):
        return ActionLayout("multi_discrete", tuple(int(x) for x in space.shape),
                            tuple(int(x) for x in space.nvec.reshape(-1)),
                            tuple(int(x) for x in space.start.reshape(-1)))
    if isinstance(space, gym.spaces.MultiBinary):
        return ActionLayout("multi_binary", tuple(int(x) for x in np.atleast_1d(space.shape)))
    raise UnsupportedSpace(f"its action space is a {type(space).__name__} ({space}); supported: Box, Discrete, "
                           "MultiDiscrete, MultiBinary")


def describe(space: gym.Space) -> str:
    """A short human description of a space (the Train page shows it before launch): a Box's shape and
    dtype (its bounds when they are the same everywhere), a Dict's / Tuple's parts; at most 300 characters."""
    text = _describe(space)
    return text if len(text) <= 300 else text[:297] + "..."


def _describe(space: gym.Space) -> str:
    if isinstance(space, gym.spaces.Dict):
        return "Dict(" + ", ".join(f"{k}: {_describe(v)}" for k, v in space.spaces.items()) + ")"
    if isinstance(space, gym.spaces.Tuple):
        return "Tuple(" + ", ".join(_describe(v) for v in space.spaces) + ")"
    if isinstance(space, gym.spaces.Box):
        low, high = np.unique(space.low), np.unique(space.high)
        bounds = f" in [{low[0]:g}, {high[0]:g}]" if len(low) == 1 and len(high) == 1 else ""
        return f"Box({tuple(space.shape)}, {space.dtype}{bounds})"
    return str(space)

"""Recurrent policies (``recurrent = lstm | gru``): a recurrent layer between the observation and the MLP heads.

As sb3-contrib's RecurrentPPO and CleanRL's ppo_atari_lstm place it: observation -> LSTM/GRU -> the usual
actor MLP and head (networks.GaussianActor / CategoricalActor, built with the recurrent layer's width as their
input); the critic has a recurrent layer of its own (``critic_rnn``) or is the usual feed-forward Critic.

The recurrent state of one row (one env, one episode) is a flat float vector, ``[actor state | critic state]``
(an LSTM's h and c of every layer, a GRU's h). Flat per row, because everything that carries it indexes rows:
the rollout's per-env state, evaluation's fixed policy rows, replay, the ONNX graph's ``state`` input. A row's
state is zeroed where an episode starts: acting takes the state after the previous step and a ``starts`` flag.

Sequence passes (training and the rollout's batched log-probs/values) run the modules over [T, N] inputs with
the state reset at episode starts: each env column is cut into segments at its episode starts and the
segments go through the torch RNN as one packed batch (one C++ loop over time, not a Python step loop).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING

import numpy as np
import torch
from torch import nn
from torch.nn.utils.rnn import pack_padded_sequence, pad_packed_sequence

from ppo_core.algorithm.networks import Actor, Critic, build_networks

if TYPE_CHECKING:
    from ppo_core.config.ppo_config import PPOConfig
    from ppo_core.envs.factory import SpaceSpec


class RecurrentCore(nn.Module):
    """One nn.LSTM / nn.GRU (``layers`` stacked) over flat per-row states [B, state_size]."""

    def __init__(self, kind: str, input_dim: int, hidden: int, layers: int) -> None:
        super().__init__()
        if kind not in ("lstm", "gru"):
            raise ValueError(f"unknown recurrent layer {kind!r}")
        self.kind, self.hidden, self.layers = kind, hidden, layers
        self.rnn = (nn.LSTM if kind == "lstm" else nn.GRU)(input_dim, hidden, layers)
        self.parts = 2 if kind == "lstm" else 1  # h and c, or h
        self.state_size = self.parts * layers * hidden

    def _unflat(self, state: torch.Tensor) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        rows = state.shape[0]
        hx = state.reshape(rows, self.parts, self.layers, self.hidden).permute(1, 2, 0, 3).contiguous()
        return (hx[0], hx[1]) if self.kind == "lstm" else hx[0]

    def _flat(self, hx: torch.Tensor | tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
        stacked = torch.stack(hx) if isinstance(hx, tuple) else hx.unsqueeze(0)  # [parts, layers, B, H]
        return stacked.permute(2, 0, 1, 3).reshape(stacked.shape[2], self.state_size)

    def step(self, x: torch.Tensor, state: torch.Tensor, starts: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """One step of a batch of rows: x [B, in], the state after their previous step [B, S], starts [B]
        (1 where this observation begins an episode: the state is zeroed first). -> (features [B, H], state)."""
        state = state * (1.0 - starts).unsqueeze(-1)
        out, hx = self.rnn(x.unsqueeze(0), self._unflat(state))
        return out[0], self._flat(hx)

    def sequence(self, x: torch.Tensor, starts: torch.Tensor, state0: torch.Tensor) -> torch.Tensor:
        """Features [T, N, H] of N sequences of T steps (x [T, N, in]) that start from state0 [N, S], with the
        state zeroed wherever starts [T, N] is 1 (the same numbers as T calls of :meth:`step`)."""
        steps, columns = starts.shape
        begins = starts.detach().cpu().numpy() > 0.5
        begins[0] = True  # every column's first step opens a segment
        seg_t, seg_n = np.nonzero(begins.T)[1], np.nonzero(begins.T)[0]  # segment starts, column-major
        count = len(seg_t)
        next_start = np.append(seg_t[1:], steps)
        same_col = np.append(seg_n[1:] == seg_n[:-1], False)
        ends = np.where(same_col, next_start, steps)
        lengths = ends - seg_t
        # where every (t, n) lands in the padded [Lmax, segments] layout
        seg_id = np.cumsum(begins.T.reshape(-1)).reshape(columns, steps).T - 1  # [T, N]
        offset = np.arange(steps)[:, None] - seg_t[seg_id]
        seg_index, off_index = torch.from_numpy(seg_id), torch.from_numpy(offset)
        padded = x.new_zeros(int(lengths.max()), count, x.shape[-1])
        padded = padded.index_put((off_index.reshape(-1), seg_index.reshape(-1)), x.reshape(steps * columns, -1))
        # the first segment of a column starts from its stored state (zeroed if it begins an episode)
        first = torch.from_numpy(seg_t == 0)
        keep = (first & (starts[0, torch.from_numpy(seg_n)] < 0.5)).to(state0.dtype).unsqueeze(-1)
        h0 = state0[torch.from_numpy(seg_n)] * keep
        packed = pack_padded_sequence(padded, torch.from_numpy(lengths), enforce_sorted=False)
        out, _ = self.rnn(packed, self._unflat(h0))
        out, _ = pad_packed_sequence(out)
        return out[off_index, seg_index]


def _init_core(core: RecurrentCore, ortho: bool) -> None:
    """CleanRL's LSTM init with ortho_init (orthogonal weights, zero biases); torch's default otherwise."""
    if not ortho:
        return
    for name, param in core.rnn.named_parameters():
        if name.startswith("weight"):
            nn.init.orthogonal_(param, 1.0)
        else:
            nn.init.zeros_(param)


class RecurrentActor(nn.Module):
    """A recurrent layer, then the usual actor (MLP + head) on its features."""

    recurrent = True

    def __init__(self, core: RecurrentCore, head: Actor) -> None:
        super().__init__()
        self.core, self.head = core, head
        self.discrete = head.discrete

    def action_std(self) -> float:
        return self.head.action_std()


class RecurrentCritic(nn.Module):
    """A recurrent layer of the critic's own, then the usual Critic MLP on its features."""

    recurrent = True

    def __init__(self, core: RecurrentCore, head: Critic) -> None:
        super().__init__()
        self.core, self.head = core, head


def is_recurrent(module: nn.Module | None) -> bool:
    return bool(getattr(module, "recurrent", False))


def build_recurrent_networks(spec: SpaceSpec, cfg: PPOConfig) -> tuple[RecurrentActor, nn.Module]:
    """The networks of a recurrent config: actor (and, with critic_rnn, critic) = core + the usual MLP built
    for the core's width. Called with torch seeded (networks.build_networks says why): cores first."""
    actor_core = RecurrentCore(cfg.recurrent, spec.obs_dim, cfg.rnn_hidden_size, cfg.rnn_layers)
    critic_core = (RecurrentCore(cfg.recurrent, spec.obs_dim, cfg.rnn_hidden_size, cfg.rnn_layers)
                   if cfg.critic_rnn else None)
    for core in (actor_core, critic_core):
        if core is not None:
            _init_core(core, cfg.ortho_init)
    head, _ = build_networks(dataclasses.replace(spec, obs_dim=cfg.rnn_hidden_size), cfg)
    width = cfg.rnn_hidden_size if critic_core is not None else spec.obs_dim
    _, critic_head = build_networks(dataclasses.replace(spec, obs_dim=width), cfg)
    critic: nn.Module = critic_head if critic_core is None else RecurrentCritic(critic_core, critic_head)
    return RecurrentActor(actor_core, head), critic


def build_any_networks(spec: SpaceSpec, cfg: PPOConfig) -> tuple[nn.Module, nn.Module]:
    """networks.build_networks, or the recurrent ones when ``cfg.recurrent`` names a layer."""
    if cfg.recurrent == "none":
        return build_networks(spec, cfg)
    return build_recurrent_networks(spec, cfg)


# ---------------------------------------------------------------------- the combined state
def state_sizes(actor: nn.Module, critic: nn.Module) -> tuple[int, int]:
    """(actor part, critic part) of a row's flat state; 0 for a feed-forward network."""
    return (actor.core.state_size if is_recurrent(actor) else 0,
            critic.core.state_size if is_recurrent(critic) else 0)


def act_step(actor: nn.Module, critic: nn.Module, obs: torch.Tensor, state: torch.Tensor, starts: torch.Tensor
             ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """One step of both networks: (actor features [B, H], critic features or obs, the new state [B, S])."""
    split = state_sizes(actor, critic)[0]
    features, actor_state = actor.core.step(obs, state[:, :split], starts)
    if is_recurrent(critic):
        critic_in, critic_state = critic.core.step(obs, state[:, split:], starts)
        return features, critic_in, torch.cat([actor_state, critic_state], dim=1)
    return features, obs, actor_state


def critic_head(critic: nn.Module) -> nn.Module:
    return critic.head if is_recurrent(critic) else critic


def sequence_features(module: nn.Module, obs: torch.Tensor, starts: torch.Tensor, state0: torch.Tensor
                      ) -> torch.Tensor:
    """The head's input for [T, N] observations: the core's features (state0 [N, own part]), or the obs
    themselves for a feed-forward network; flattened time-major to [T*N, width]."""
    steps, columns = starts.shape
    if not is_recurrent(module):
        return obs.reshape(steps * columns, -1)
    return module.core.sequence(obs, starts, state0).reshape(steps * columns, -1)


__all__ = ["RecurrentActor", "RecurrentCore", "RecurrentCritic", "act_step", "build_any_networks",
           "build_recurrent_networks", "critic_head", "is_recurrent", "sequence_features", "state_sizes"]

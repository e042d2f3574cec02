"""How a PPO update gets each minibatch's gradients: two engines behind one interface.

- ``autograd`` (engines/autograd.py), the reference: the loss of algorithm/loss.py on the modules' own
  forward, ``loss.backward()``, ``torch.nn.utils.clip_grad_norm_``. Runs every network the config can describe.
- ``fused`` (engines/fused.py): the same gradients derived by hand, for the networks it can read: it inspects
  the built modules (module types, not config names) and refuses anything it has no derivative for, then
  compares its whole loss and gradients with autograd's on a probe minibatch of those very modules
  (engines/guard.py), so an edited head falls back to autograd with the reason. Faster: no autograd graph
  per minibatch, fewer and bigger ops.

Both write the gradients into the parameters' ``.grad`` (views of ``networks.FlatAdam``'s flat gradient) and
step the same FlatAdam, so a checkpoint, a resume or a fork does not depend on the engine that ran.
``config.engine = "auto"`` resolves to fused wherever :func:`fused_problem` finds nothing it cannot run
(:func:`choose_engine`); asking for fused on such a network is refused with that reason.

This package imports torch and the networks, which sit below it.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import TYPE_CHECKING

import torch
from torch import nn

from ppo_core.algorithm.engines.autograd import AutogradEngine
from ppo_core.algorithm.engines.base import Engine, MinibatchLosses
from ppo_core.algorithm.engines.fused import FusedEngine, fused_problem
from ppo_core.algorithm.engines.sequence import SequenceEngine
from ppo_core.algorithm.loss import Minibatch
from ppo_core.algorithm.networks import CategoricalActor, Critic, GaussianActor, factored_actor
from ppo_core.algorithm.recurrent import is_recurrent
from ppo_core.common import choices
from ppo_core.config.engine_fit import CNN_REFUSAL

if TYPE_CHECKING:
    from ppo_core.algorithm.networks import FlatAdam

ENGINES: dict[str, type[Engine]] = {"autograd": AutogradEngine, "fused": FusedEngine}


@dataclass(frozen=True)
class EngineChoice:
    """The engine a run uses and why: what it reports at its start and saves in its checkpoints."""

    name: str  # "fused" or "autograd"
    requested: str  # the config's engine: "auto", "fused" or "autograd"
    reason: str | None = None  # why auto did not take fused (None otherwise)

    def describe(self) -> str:
        """One line for the run's event and end message, e.g. 'autograd (engine=auto: the fused engine ...)'."""
        return f"{self.name} (engine={self.requested}{': ' + self.reason if self.reason else ''})"


class EngineUnsupported(ValueError):
    """engine='fused' asked for on networks it cannot run; the message says why."""


def choose_engine(requested: str, actor: nn.Module, critic: nn.Module) -> EngineChoice:
    """Resolve the config's ``engine`` for these built modules.

    'autograd' always runs; 'fused' runs when :func:`fused_problem` finds no problem (EngineUnsupported
    otherwise); 'auto' is fused where it runs, else autograd.
    """
    if requested == "autograd":
        return EngineChoice("autograd", requested)
    convolutional = any(isinstance(m, nn.Conv2d) for net in (actor, critic) for m in net.modules())
    if convolutional:
        problem: str | None = CNN_REFUSAL
    elif is_recurrent(actor) or is_recurrent(critic):
        problem = RECURRENT_PROBLEM
    else:
        problem = fused_problem(actor, critic)
    if requested == "fused":
        if problem is not None:
            raise EngineUnsupported(problem)
        return EngineChoice("fused", requested)
    if requested != "auto":
        raise ValueError(f"unknown engine {requested!r}; known: {', '.join(choices.ENGINES)}")
    return EngineChoice("fused", requested) if problem is None else EngineChoice("autograd", requested, problem)


def make_engine(name: str, actor: nn.Module | None, critic: nn.Module | None, optimizer: FlatAdam) -> Engine:
    """The engine ``name`` over the networks given (None: the other process trains that one, parallel.py);
    autograd over recurrent networks is the sequence engine (whole env sequences per minibatch)."""
    if name == "autograd" and (is_recurrent(actor) or is_recurrent(critic)):
        return SequenceEngine(actor, critic, optimizer)
    return ENGINES[name](actor, critic, optimizer)


#: Why engine=auto trains a recurrent policy on autograd (and engine=fused refuses it).
RECURRENT_PROBLEM = "it has no hand-derived gradient of a recurrent layer (LSTM/GRU)"


@functools.lru_cache(maxsize=128)
def fused_problem_for(actor_hidden: tuple[int, ...], critic_hidden: tuple[int, ...], activation: str,
                      layer_norm: bool, action_kind: str | None = None) -> str | None:
    """:func:`fused_problem` for the networks a config describes, without an env: built for stand-in spaces
    (both actor kinds, or the actor of ``action_kind`` when the env's is known: a MultiDiscrete / MultiBinary
    one has a head the fused engine does not derive; what it can run does not depend on the widths).
    Cached: config validation asks on every change of a form."""
    with torch.random.fork_rng(devices=[]):  # throwaway weights must not move the caller's generator
        critic = Critic(3, critic_hidden, activation, layer_norm)
        actors = (GaussianActor(3, 2, actor_hidden, activation, 0.0, layer_norm),
                  CategoricalActor(3, 2, actor_hidden, activation, layer_norm))
        if action_kind in ("multi_discrete", "multi_binary"):
            actors = (factored_actor(action_kind, 3, (2, 2), 2, actor_hidden, activation, layer_norm),)
        for actor in actors:
            problem = fused_problem(actor, critic)
            if problem is not None:
                return problem
    return None


__all__ = ["ENGINES", "Engine", "EngineChoice", "EngineUnsupported", "Minibatch", "MinibatchLosses",
           "choose_engine", "fused_problem", "fused_problem_for", "make_engine"]

"""The PPO loss and one update (epochs x minibatches) over a rollout batch.

Hot-loop choices, each measured to matter with networks this small on CPU:
- the rollout batch is permuted once per epoch (one gather per tensor) and minibatches are then
  contiguous slices (views, free) instead of six index gathers per minibatch;
- minibatch statistics stay tensors (one torch.stack per minibatch; KL and clip fraction once per epoch
  from the stored log-ratios; one sync per epoch) rather than .item() calls per minibatch;
- log-probs and entropy are closed form (networks.py), no torch.distributions objects;
- gradients are computed by hand (minibatch_grads; minibatch_loss is the autograd reference it is tested
  against): no autograd graph per minibatch;
- denormal floats are flushed to zero while the update runs: Adam's first moment of weights whose gradient
  is exactly 0 (dead ReLU units) decays into denormals within a few updates, and each op touching a
  denormal runs tens of times slower on x86 (measured: the Adam ops 3x faster with ~5% denormals). Scoped
  to the update so that callers' own numerics (evaluation, replay) never depend on whether it ran;
- actor and critic parameters live in one flat vector (networks.FlatAdam): gradient clipping, the Adam
  step and the NaN check are a few ops on one tensor.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import nn

from ppo_core.buffer import RolloutBatch
from ppo_core.config import PPOConfig
from ppo_core.networks import FlatAdam

_STAT_NAMES = ("policy_loss", "value_loss", "entropy", "approx_kl", "clip_fraction")


@dataclass(frozen=True)
class LossSettings:
    """The hyperparameters one update needs (live-changeable ones included, as they are at this update)."""

    clip_coef: float
    ent_coef: float
    vf_coef: float
    clip_vloss: bool
    norm_adv: bool
    max_grad_norm: float | None
    target_kl: float | None
    update_epochs: int
    num_minibatches: int

    @classmethod
    def from_config(cls, cfg: PPOConfig) -> LossSettings:
        return cls(cfg.clip_coef, cfg.ent_coef, cfg.vf_coef, cfg.clip_vloss, cfg.norm_adv, cfg.max_grad_norm,
                   cfg.target_kl, cfg.update_epochs, cfg.num_minibatches)


@dataclass(frozen=True)
class UpdateStats:
    """Diagnostics of one update. Losses, entropy and clip fraction are means over every minibatch done;
    approx_kl is the mean over the last epoch (the number compared with target_kl)."""

    policy_loss: float
    value_loss: float
    entropy: float
    approx_kl: float
    clip_fraction: float
    explained_variance: float
    epochs_done: int
    problem: str | None = None  # set when a loss or a parameter became NaN/inf: the run has diverged


def clipped_surrogate_loss(log_ratio: torch.Tensor, advantages: torch.Tensor,
                           clip_coef: float) -> tuple[torch.Tensor, torch.Tensor]:
    """PPO's clipped policy loss -mean(min(r A, clip(r, 1-eps, 1+eps) A)) and the ratio r.

    Once the ratio has left the clip range on the side the advantage pushes towards, the clipped term is
    the minimum and is constant in the parameters, so that sample contributes no gradient.
    """
    ratio = torch.exp(log_ratio)
    unclipped = ratio * advantages
    clipped = torch.clamp(ratio, 1.0 - clip_coef, 1.0 + clip_coef) * advantages
    return -torch.minimum(unclipped, clipped).mean(), ratio


def value_loss(values: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor,
               clip_coef: float | None) -> torch.Tensor:
    """Mean squared error to the returns; with clip_coef, the pessimistic max with a clipped update."""
    err = (values - returns).square()
    if clip_coef is None:
        return err.mean()
    clipped = old_values + torch.clamp(values - old_values, -clip_coef, clip_coef)
    return torch.maximum(err, (clipped - returns).square()).mean()


def explained_variance(values: torch.Tensor, returns: torch.Tensor) -> float:
    """1 - Var(returns - values) / Var(returns): 1 is a perfect critic, 0 no better than a constant."""
    var_returns = float(returns.var())
    if var_returns == 0.0:
        return math.nan
    return 1.0 - float((returns - values).var()) / var_returns


def minibatch_loss(actor: nn.Module, critic: nn.Module, obs: torch.Tensor, actions: torch.Tensor,
                   old_log_probs: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
                   old_values: torch.Tensor, settings: LossSettings
                   ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The total loss of one minibatch, its detached [policy_loss, value_loss, entropy] and log-ratios."""
    log_probs, entropy = actor.log_prob_entropy(obs, actions)
    log_ratio = log_probs - old_log_probs
    pg_loss, _ = clipped_surrogate_loss(log_ratio, advantages, settings.clip_coef)
    v_loss = value_loss(critic(obs), returns, old_values, settings.clip_coef if settings.clip_vloss else None)
    loss = pg_loss + settings.vf_coef * v_loss - settings.ent_coef * entropy
    with torch.no_grad():
        losses = torch.stack([pg_loss, v_loss, entropy])
    return loss, losses, log_ratio.detach()


@torch.no_grad()
def minibatch_grads(actor: nn.Module, critic: nn.Module, obs: torch.Tensor, actions: torch.Tensor,
                    old_log_probs: torch.Tensor, advantages: torch.Tensor, returns: torch.Tensor,
                    old_values: torch.Tensor, settings: LossSettings) -> tuple[torch.Tensor, torch.Tensor]:
    """minibatch_loss's gradients, written straight into the parameters' .grad, without autograd.

    Why: for two small MLPs a minibatch step is mostly per-op overhead, and autograd's engine (graph
    building, one node per op, grad accumulation) was the largest share of it; the hand-derived backward
    is the same maths with fewer, bigger ops (measured: the minibatch step about 1.45x faster).
    tests/test_ppo_loss.py checks every gradient against autograd on minibatch_loss, for Gaussian and
    categorical policies, relu and tanh, with and without value clipping. Returns the same detached
    [policy_loss, value_loss, entropy] and log-ratios as minibatch_loss.
    """
    pg_loss, entropy, log_ratio = actor_grads(actor, obs, actions, old_log_probs, advantages, settings)
    v_loss = critic_grads(critic, obs, returns, old_values, settings)
    return torch.stack([pg_loss, v_loss, entropy]), log_ratio


@torch.no_grad()
def actor_grads(actor: nn.Module, obs: torch.Tensor, actions: torch.Tensor, old_log_probs: torch.Tensor,
                advantages: torch.Tensor, settings: LossSettings) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The policy half of minibatch_grads (the loss's terms that depend on the actor's weights):
    writes the actor's .grads, returns policy loss, entropy and log-ratios."""
    n = obs.shape[0]
    log_probs, entropy, actor_backward = actor.log_prob_entropy_manual(obs, actions)
    log_ratio = log_probs - old_log_probs
    ratio = torch.exp(log_ratio)
    clip = settings.clip_coef
    unclipped, clipped = ratio * advantages, torch.clamp(ratio, 1.0 - clip, 1.0 + clip) * advantages
    pg_loss = -torch.minimum(unclipped, clipped).mean()
    # d(-mean(min(r A, clip(r) A)))/dr = -A/n where the unclipped term is the minimum (inside the clip range
    # both terms are equal, so that includes it) and 0 where the clipped, constant one is. With
    # d r/d log_prob = r, the gradient per log-prob is -r A/n = -unclipped/n there.
    g_log_probs = torch.where(unclipped <= clipped, unclipped, 0.0).mul_(-1.0 / n)
    actor_backward(g_log_probs, -settings.ent_coef)
    return pg_loss, entropy, log_ratio


@torch.no_grad()
def critic_grads(critic: nn.Module, obs: torch.Tensor, returns: torch.Tensor, old_values: torch.Tensor,
                 settings: LossSettings) -> torch.Tensor:
    """The value half of minibatch_grads: writes the critic's .grads (of vf_coef * value loss), returns
    the value loss."""
    n = obs.shape[0]
    clip = settings.clip_coef
    values, critic_backward = critic.value_manual(obs)
    err = values - returns
    if settings.clip_vloss:
        delta = values - old_values
        clipped_err = old_values + torch.clamp(delta, -clip, clip) - returns
        sq, sq_clipped = err.square(), clipped_err.square()
        v_loss = torch.maximum(sq, sq_clipped).mean()
        # torch.maximum's gradient: to the larger side, split in half on ties; the clamp passes it inside
        w_plain = (sq > sq_clipped).float() + 0.5 * (sq == sq_clipped).float()
        w_clipped = (1.0 - w_plain) * (delta.abs() <= clip).float()
        g_values = (w_plain * err + w_clipped * clipped_err).mul_(2.0 * settings.vf_coef / n)
    else:
        v_loss = err.square().mean()
        g_values = err.mul(2.0 * settings.vf_coef / n)
    critic_backward(g_values)
    return v_loss


def ratio_stats(log_ratio: torch.Tensor, clip_coef: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Approx KL ((r - 1) - log r, Schulman's low-variance estimator, always >= 0) and clip fraction."""
    ratio = torch.exp(log_ratio)
    return ((ratio - 1.0) - log_ratio).mean(), ((ratio - 1.0).abs() > clip_coef).float().mean()


class Partner(Protocol):
    """The process training the other network of a split update (parallel.py); both call these in step."""

    def combined_grad_norm(self, own_norm: torch.Tensor) -> torch.Tensor:
        """The global gradient norm from this side's norm and the other side's."""
        ...

    def agree_to_stop(self, stop: bool) -> bool:
        """After each epoch: True if either side wants to stop (target-KL reached, a NaN)."""
        ...


def minibatch_orders(batch_size: int, epochs: int, generator: torch.Generator) -> torch.Tensor:
    """Every epoch's permutation of the batch, [epochs, batch_size], drawn before the update starts: so
    that a split update's two sides share them, and an early stop does not change what comes next."""
    return torch.stack([torch.randperm(batch_size, generator=generator) for _ in range(epochs)])


def ppo_update(actor: nn.Module, critic: nn.Module, optimizer: FlatAdam, batch: RolloutBatch,
               settings: LossSettings, generator: torch.Generator) -> UpdateStats:
    """Run the PPO epochs over ``batch``; the optimizer's learning rate must already be set.

    Stops early (target-KL) once an epoch's mean approx KL exceeds target_kl, and at once, with
    ``problem`` set, when a loss or a parameter stops being finite.
    """
    orders = minibatch_orders(batch.size, settings.update_epochs, generator)
    return update_part(actor, critic, optimizer, batch, settings, orders)


def update_part(actor: nn.Module | None, critic: nn.Module | None, optimizer: FlatAdam, batch: RolloutBatch,
                settings: LossSettings, orders: torch.Tensor, partner: Partner | None = None) -> UpdateStats:
    """The update of the networks given (both, or one of them with ``partner`` doing the other's in another
    process, ``optimizer`` then being this network's part). Statistics of the other network are 0 here."""
    torch.set_flush_denormal(True)
    try:
        return _run_epochs(actor, critic, optimizer, batch, settings, orders, partner)
    finally:
        torch.set_flush_denormal(False)  # the process default; nothing else in PPO Lab sets it


def _run_epochs(actor: nn.Module | None, critic: nn.Module | None, optimizer: FlatAdam, batch: RolloutBatch,
                settings: LossSettings, orders: torch.Tensor, partner: Partner | None) -> UpdateStats:
    advantages = batch.advantages
    if settings.norm_adv and actor is not None:
        advantages = (advantages - advantages.mean()) / (advantages.std() + 1e-8)
    # minibatch columns: obs, then what the actor's gradient reads, then what the critic's reads
    tensors = ((batch.obs,) + ((batch.actions, batch.log_probs, advantages) if actor is not None else ())
               + ((batch.returns, batch.values) if critic is not None else ()))
    owned = [actor is not None, critic is not None, actor is not None, actor is not None, actor is not None]
    zero = torch.zeros(())
    combine = partner.combined_grad_norm if partner is not None else None
    mb_size = batch.size // settings.num_minibatches
    # Each minibatch's log-ratios (taken before its step) land here; KL and clip fraction are then computed
    # once per epoch over the whole batch instead of with ~10 small ops per minibatch.
    log_ratios = torch.zeros(batch.size)
    epoch_means: list[torch.Tensor] = []
    problem = None
    for epoch in range(settings.update_epochs):
        minibatches = zip(*(t[orders[epoch]].split(mb_size) for t in tensors), strict=True)
        losses = []
        for i, mb in enumerate(minibatches):
            pg_loss = entropy = v_loss = zero
            if actor is not None:
                pg_loss, entropy, log_ratio = actor_grads(actor, mb[0], *mb[1:4], settings)
                log_ratios[i * mb_size:(i + 1) * mb_size] = log_ratio
            if critic is not None:
                v_loss = critic_grads(critic, mb[0], *mb[-2:], settings)
            if settings.max_grad_norm is not None:
                optimizer.clip_grad_norm(settings.max_grad_norm, combine)
            optimizer.step()
            losses.append(torch.stack([pg_loss, v_loss, entropy]))
        approx_kl, clip_fraction = ratio_stats(log_ratios, settings.clip_coef)
        means = torch.cat([torch.stack(losses).mean(0), approx_kl.view(1), clip_fraction.view(1)])
        epoch_means.append(means)
        problem = _first_nonfinite(means, owned, optimizer, epoch)
        stop = problem is not None or (settings.target_kl is not None and actor is not None
                                       and float(approx_kl) > settings.target_kl)
        if partner is not None:
            stop = partner.agree_to_stop(stop)
        if stop:
            break
    overall = torch.stack(epoch_means).mean(0).tolist()
    return UpdateStats(policy_loss=overall[0], value_loss=overall[1], entropy=overall[2],
                       approx_kl=float(epoch_means[-1][3]), clip_fraction=overall[4],
                       explained_variance=explained_variance(batch.values, batch.returns),
                       epochs_done=len(epoch_means), problem=problem)


def _first_nonfinite(means: torch.Tensor, owned: list[bool], optimizer: FlatAdam, epoch: int) -> str | None:
    """Name the first statistic (of the ``owned`` ones) or parameter that is NaN/inf, or None when all is well."""
    bad = ~torch.isfinite(means) & torch.tensor(owned)
    if bool(bad.any()):
        name = _STAT_NAMES[int(bad.nonzero()[0])]
        return f"{name} became {float(means[_STAT_NAMES.index(name)])} in epoch {epoch + 1}"
    if not optimizer.params_finite():
        return f"the network weights became NaN/inf in epoch {epoch + 1}"
    return None

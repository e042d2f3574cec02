"""The PPO loss: clipping of the surrogate and of the value loss, KL early stop, divergence detection."""

from __future__ import annotations

import dataclasses

import pytest
import torch

from ppo_core.algorithm.buffer import RolloutBatch
from ppo_core.algorithm.engines import make_engine
from ppo_core.algorithm.loss import LossSettings, clipped_surrogate_loss, value_loss
from ppo_core.algorithm.networks import build_networks, build_optimizer
from ppo_core.algorithm.ppo import explained_variance, ppo_update
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.envs.factory import SpaceSpec

EPS = 0.2


def surrogate_grad(ratio: float, advantage: float) -> tuple[float, float]:
    log_ratio = torch.tensor([ratio], dtype=torch.float64).log().requires_grad_(True)
    loss, _ = clipped_surrogate_loss(log_ratio, torch.tensor([advantage], dtype=torch.float64), EPS)
    loss.backward()
    return loss.item(), log_ratio.grad.item()


@pytest.mark.parametrize(("ratio", "advantage"), [(1.5, 1.0), (0.5, -1.0), (1.21, 2.0), (0.79, -2.0)])
def test_no_gradient_once_the_ratio_left_the_clip_range_in_the_advantages_direction(ratio, advantage) -> None:
    loss, grad = surrogate_grad(ratio, advantage)
    clipped_ratio = min(max(ratio, 1 - EPS), 1 + EPS)
    assert loss == pytest.approx(-clipped_ratio * advantage)
    assert grad == 0.0


@pytest.mark.parametrize(("ratio", "advantage"), [(0.5, 1.0), (1.5, -1.0), (1.1, 1.0), (0.9, -1.0), (1.0, 3.0)])
def test_gradient_flows_inside_the_range_and_on_the_pessimistic_side(ratio, advantage) -> None:
    loss, grad = surrogate_grad(ratio, advantage)
    assert loss == pytest.approx(-ratio * advantage)
    # d/d(log r) of -r*A is -r*A: the unclipped term is the minimum here, so it carries the gradient.
    assert grad == pytest.approx(-ratio * advantage)


def test_value_loss_plain_and_clipped_by_hand() -> None:
    values, returns, old = torch.tensor([3.0, 0.0]), torch.tensor([1.0, 0.0]), torch.tensor([0.0, 0.5])
    assert value_loss(values, returns, old, None).item() == pytest.approx((4.0 + 0.0) / 2)
    # clip 0.2: v0 clipped to 0.2 -> (0.2-1)^2 = .64 < 4 so max = 4; v1 clipped to 0.3 -> .09 > 0 so .09
    assert value_loss(values, returns, old, 0.2).item() == pytest.approx((4.0 + 0.09) / 2)


def test_explained_variance() -> None:
    returns = torch.tensor([1.0, 2.0, 3.0, 4.0])
    assert explained_variance(returns.clone(), returns) == pytest.approx(1.0)
    assert explained_variance(torch.full((4,), 2.5), returns) == pytest.approx(0.0)
    assert explained_variance(returns, torch.ones(4)) != explained_variance(returns, torch.ones(4))  # nan


SPEC = SpaceSpec(obs_dim=4, discrete=False, action_dim=2, low=(-1.0, -1.0), high=(1.0, 1.0))


def make_batch(actor, n: int = 256, seed: int = 0) -> RolloutBatch:
    g = torch.Generator().manual_seed(seed)
    obs = torch.randn(n, 4, generator=g)
    with torch.no_grad():
        actions, log_probs = actor.sample(obs, g)
    advantages = torch.randn(n, generator=g)
    values = torch.randn(n, generator=g)
    return RolloutBatch(obs, actions, log_probs, values, advantages, values + advantages)


ENGINES = pytest.mark.parametrize("engine", ["fused", "autograd"])


def setup(engine: str = "fused", **overrides):
    cfg = PPOConfig(num_envs=4, num_steps=64, num_minibatches=4, update_epochs=8, learning_rate=3e-3,
                    hidden_size=16, **overrides)
    torch.manual_seed(0)
    actor, critic = build_networks(SPEC, cfg)
    return cfg, actor, critic, make_engine(engine, actor, critic, build_optimizer(actor, critic, cfg))


@ENGINES
def test_update_makes_positive_advantage_actions_more_likely(engine: str) -> None:
    cfg, actor, critic, eng = setup(engine, ent_coef=0.0)
    batch = make_batch(actor)
    stats = ppo_update(eng, batch, LossSettings.from_config(cfg), torch.Generator().manual_seed(0))
    with torch.no_grad():
        new_log_probs, _ = actor.log_prob_entropy(batch.obs, batch.actions)
    change = new_log_probs - batch.log_probs
    good, bad = batch.advantages > 0, batch.advantages < 0
    assert change[good].mean() > 0 > change[bad].mean()
    assert stats.epochs_done == 8 and stats.problem is None and stats.approx_kl > 0


@ENGINES
def test_target_kl_stops_the_epochs_early(engine: str) -> None:
    cfg, actor, critic, eng = setup(engine, target_kl=1e-6)
    stats = ppo_update(eng, make_batch(actor), LossSettings.from_config(cfg), torch.Generator().manual_seed(0))
    assert stats.epochs_done == 1 and stats.approx_kl > 1e-6


@ENGINES
def test_first_update_epoch_starts_at_ratio_one(engine: str) -> None:
    # A single minibatch and one epoch: the ratio is exactly 1 when the loss is taken, so the KL is 0.
    cfg, actor, critic, eng = setup(engine)
    settings = dataclasses.replace(LossSettings.from_config(cfg), update_epochs=1, num_minibatches=1)
    stats = ppo_update(eng, make_batch(actor), settings, torch.Generator().manual_seed(0))
    assert stats.approx_kl == pytest.approx(0.0, abs=1e-6) and stats.clip_fraction == 0.0


@ENGINES
def test_non_finite_loss_is_reported_not_raised(engine: str) -> None:
    cfg, actor, critic, eng = setup(engine, norm_adv=False)
    batch = make_batch(actor)
    poisoned = dataclasses.replace(batch, returns=batch.returns.clone().index_fill_(0, torch.tensor([3]), float("nan")))
    stats = ppo_update(eng, poisoned, LossSettings.from_config(cfg), torch.Generator().manual_seed(0))
    assert stats.problem is not None and stats.problem.startswith("value_loss became nan")
    assert stats.epochs_done == 1


# The fused engine's gradients against autograd, for every combination it supports: tests/test_engines.py.

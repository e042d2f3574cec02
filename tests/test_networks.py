"""Networks and the closed-form distribution maths, checked against torch.distributions."""

from __future__ import annotations

import copy
import math

import numpy as np
import pytest
import torch
from torch import nn
from torch.distributions import Categorical, Normal

from ppo_core.algorithm.networks import (
    CategoricalActor,
    GaussianActor,
    build_networks,
    build_optimizer,
    categorical_entropy,
    categorical_log_prob,
    gaussian_entropy,
    gaussian_log_prob,
)
from ppo_core.common.choices import ACTIVATIONS
from ppo_core.config.form import field_spec
from ppo_core.config.ppo_config import PPOConfig
from ppo_core.envs.factory import SpaceSpec, to_env_actions

BOX = SpaceSpec(obs_dim=8, discrete=False, action_dim=2, low=(-1.0, -1.0), high=(1.0, 1.0))
PENDULUM = SpaceSpec(obs_dim=3, discrete=False, action_dim=1, low=(-2.0,), high=(2.0,))
DISCRETE = SpaceSpec(obs_dim=4, discrete=True, action_dim=3)


def test_gaussian_log_prob_and_entropy_match_torch_normal() -> None:
    g = torch.Generator().manual_seed(0)
    mean = torch.randn(64, 3, generator=g)
    log_std = torch.tensor([-1.5, 0.0, 0.7])
    actions = mean + 3 * torch.randn(64, 3, generator=g)  # far outside the std too
    ref = Normal(mean, log_std.exp())
    assert torch.allclose(gaussian_log_prob(mean, log_std, actions), ref.log_prob(actions).sum(-1), atol=1e-5)
    assert torch.allclose(gaussian_entropy(log_std), ref.entropy().sum(-1)[0], atol=1e-6)


def test_gaussian_log_prob_gradients_match_torch_normal() -> None:
    mean = torch.randn(16, 2, requires_grad=True)
    log_std = torch.tensor([-0.5, 0.3], requires_grad=True)
    actions = torch.randn(16, 2)
    gaussian_log_prob(mean, log_std, actions).sum().backward()
    ours = (mean.grad.clone(), log_std.grad.clone())
    mean.grad = log_std.grad = None
    Normal(mean, log_std.exp()).log_prob(actions).sum().backward()
    assert torch.allclose(ours[0], mean.grad, atol=1e-5) and torch.allclose(ours[1], log_std.grad, atol=1e-5)


def test_categorical_log_prob_and_entropy_match_torch_categorical() -> None:
    g = torch.Generator().manual_seed(1)
    logits = 4 * torch.randn(50, 5, generator=g)
    actions = torch.randint(0, 5, (50,), generator=g)
    ref = Categorical(logits=logits)
    assert torch.allclose(categorical_log_prob(logits, actions), ref.log_prob(actions), atol=1e-5)
    assert torch.allclose(categorical_entropy(logits), ref.entropy(), atol=1e-5)


def test_gaussian_actor_is_tanh_mean_with_state_independent_log_std() -> None:
    actor = GaussianActor(8, 2, hidden=(16, 16), activation="relu", log_std_init=-0.5)
    obs = 100 * torch.randn(32, 8)
    mean = actor(obs)
    assert mean.shape == (32, 2) and mean.abs().max() <= 1.0
    assert torch.equal(actor.log_std.data, torch.full((2,), -0.5))
    assert actor.action_std() == pytest.approx(math.exp(-0.5))
    log_probs, entropy = actor.log_prob_entropy(obs, mean)
    assert log_probs.shape == (32,) and entropy.shape == ()


def test_sampling_follows_the_generator_and_returns_log_probs_of_the_raw_action() -> None:
    actor = GaussianActor(8, 2, hidden=(16,), activation="tanh", log_std_init=0.5)
    obs = torch.randn(256, 8)
    a1, lp1 = actor.sample(obs, torch.Generator().manual_seed(3))
    a2, lp2 = actor.sample(obs, torch.Generator().manual_seed(3))
    assert torch.equal(a1, a2) and torch.equal(lp1, lp2)
    assert a1.abs().max() > 1.0  # raw samples are not clipped (the env conversion clips)
    ref = Normal(actor(obs), actor.log_std.exp()).log_prob(a1).sum(-1)
    assert torch.allclose(lp1, ref, atol=1e-5)


def test_categorical_actor_samples_valid_actions_with_matching_frequencies() -> None:
    actor = CategoricalActor(4, 3, hidden=(8,), activation="relu")
    obs = torch.zeros(20000, 4)
    actions, log_probs = actor.sample(obs, torch.Generator().manual_seed(0))
    probs = torch.softmax(actor(obs[:1]), -1)[0]
    freq = torch.bincount(actions, minlength=3).float() / len(actions)
    assert actions.dtype == torch.int64 and set(actions.unique().tolist()) <= {0, 1, 2}
    assert torch.allclose(freq, probs, atol=0.02)
    assert torch.allclose(log_probs, probs.log()[actions], atol=1e-5)


def test_build_networks_for_box_and_discrete_and_orthogonal_init() -> None:
    cfg = PPOConfig(hidden_size=32, num_layers=3, ortho_init=True)
    actor, critic = build_networks(BOX, cfg)
    assert isinstance(actor, GaussianActor) and critic(torch.zeros(5, 8)).shape == (5,)
    linears = [m for m in actor.net if isinstance(m, torch.nn.Linear)]
    assert len(linears) == 4 and all(torch.count_nonzero(m.bias) == 0 for m in linears)
    w = linears[1].weight.detach()  # orthogonal with gain sqrt 2: W W^T = 2 I
    assert torch.allclose(w @ w.T, 2 * torch.eye(32), atol=1e-4)
    head = linears[-1].weight.detach()
    assert head.abs().max() < 0.05  # the policy head starts near zero (gain 0.01)
    d_actor, _ = build_networks(DISCRETE, PPOConfig())
    assert isinstance(d_actor, CategoricalActor) and d_actor(torch.zeros(1, 4)).shape == (1, 3)


def _layout(net: torch.nn.Sequential) -> list[str | tuple[int, int]]:
    return [(m.in_features, m.out_features) if isinstance(m, torch.nn.Linear) else type(m).__name__ for m in net]


def test_the_networks_are_plain_sequentials_built_from_the_config() -> None:
    cfg = PPOConfig(actor_layers="32,16", critic_layers="24", activation="gelu", layer_norm=True)
    actor, critic = build_networks(BOX, cfg)
    assert type(actor.net) is torch.nn.Sequential and type(critic.net) is torch.nn.Sequential
    assert _layout(actor.net) == [(8, 32), "LayerNorm", "GELU", (32, 16), "LayerNorm", "GELU", (16, 2)]
    assert _layout(critic.net) == [(8, 24), "LayerNorm", "GELU", (24, 1)]
    obs = torch.randn(5, 8)
    assert torch.equal(actor(obs), torch.tanh(actor.net(obs))) and torch.equal(critic(obs), critic.net(obs)[:, 0])
    # The shorthand: num_layers x hidden_size for a network whose widths are not listed.
    actor, critic = build_networks(BOX, PPOConfig(hidden_size=12, num_layers=3, critic_layers="7,5"))
    assert _layout(actor.net) == [(8, 12), "ReLU", (12, 12), "ReLU", (12, 12), "ReLU", (12, 2)]
    assert _layout(critic.net) == [(8, 7), "ReLU", (7, 5), "ReLU", (5, 1)]


@pytest.mark.parametrize("activation", sorted(ACTIVATIONS))
def test_every_activation_the_config_names_is_the_torch_module(activation: str) -> None:
    actor, _ = build_networks(BOX, PPOConfig(activation=activation, hidden_size=8, num_layers=1))
    assert type(actor.net[1]) is getattr(nn, ACTIVATIONS[activation])
    assert field_spec("activation").choices == tuple(ACTIVATIONS)  # the config allows exactly the registry's


def test_the_state_dict_keys_of_the_default_networks_are_those_old_checkpoints_hold() -> None:
    actor, critic = build_networks(BOX, PPOConfig(hidden_size=16))
    assert list(actor.state_dict()) == ["log_std", "net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias",
                                        "net.4.weight", "net.4.bias"]
    assert list(critic.state_dict()) == ["net.0.weight", "net.0.bias", "net.2.weight", "net.2.bias",
                                         "net.4.weight", "net.4.bias"]


@pytest.mark.slow
def test_flat_adam_matches_torch_adam_and_trains_the_modules_in_place() -> None:
    torch.manual_seed(0)
    actor, critic = build_networks(BOX, PPOConfig(hidden_size=16))
    ref_actor, ref_critic = copy.deepcopy(actor), copy.deepcopy(critic)
    initial = actor.net[0].weight.detach().clone()
    opt = build_optimizer(actor, critic, PPOConfig(learning_rate=3e-3, adam_eps=1e-5))
    ref_params = [*ref_actor.parameters(), *ref_critic.parameters()]
    ref = torch.optim.Adam(ref_params, lr=3e-3, eps=1e-5, foreach=False)
    obs = torch.randn(64, 8)
    for step in range(5):
        for a, c, zero, clip in ((actor, critic, opt.zero_grad, opt.clip_grad_norm),
                                 (ref_actor, ref_critic, ref.zero_grad,
                                  lambda n: torch.nn.utils.clip_grad_norm_(ref_params, n))):
            zero()
            (a(obs).square().sum() + c(obs).sum() + a.log_std.sum()).backward()
            clip(0.5 if step % 2 else 1e6)  # clipping active on odd steps only
        opt.step()
        ref.step()
    ours = [*actor.parameters(), *critic.parameters()]
    assert all(torch.allclose(x, y, atol=1e-6) for x, y in zip(ours, ref_params, strict=True))
    assert not torch.equal(actor.net[0].weight, initial)  # the module's own parameters were trained
    assert opt.flat.numel() == sum(p.numel() for p in ours) and opt.params_finite()
    with torch.no_grad():
        critic.net[0].bias[0] = float("nan")  # a parameter is a view into the flat vector
    assert not opt.params_finite()


def test_flat_adam_steps_exactly_as_the_torch_optim_adam_class_over_the_same_flat_pieces() -> None:
    """FlatAdam runs torch.optim.adam.adam(fused=True) (the class's own arithmetic, without its start-up and
    per-call bookkeeping): the class over the actor's and the critic's flat pieces gives the same bits."""
    torch.manual_seed(1)
    actor, critic = build_networks(BOX, PPOConfig(hidden_size=16))
    opt = build_optimizer(actor, critic, PPOConfig(learning_rate=3e-3, adam_eps=1e-5))
    flat, grad, split = opt.flat.clone(), torch.zeros_like(opt.grad), opt.split
    pieces = [flat[:split], flat[split:]]
    for piece, g in zip(pieces, (grad[:split], grad[split:]), strict=True):
        piece.grad = g
    ref = torch.optim.Adam(pieces, lr=3e-3, eps=1e-5, fused=True)
    g = torch.Generator().manual_seed(0)
    for _ in range(4):
        opt.grad.copy_(torch.randn(opt.grad.shape, generator=g))
        grad.copy_(opt.grad)
        opt.step()
        ref.step()
    assert torch.equal(opt.flat, flat) and opt.steps == 4
    assert torch.equal(opt.exp_avg, torch.cat([ref.state[p]["exp_avg"] for p in pieces]))


def test_env_actions_are_clipped_and_rescaled_to_the_box() -> None:
    raw = np.array([[-3.0, 0.5], [0.2, 7.0]], dtype=np.float32)
    assert np.allclose(to_env_actions(raw, BOX), [[-1.0, 0.5], [0.2, 1.0]])
    # Pendulum's torque lives in [-2, 2]: the [-1, 1] policy output is stretched onto it, then clipped.
    pend = to_env_actions(np.array([[-1.0], [0.25], [1.5]], dtype=np.float32), PENDULUM)
    assert pend.ravel().tolist() == pytest.approx([-2.0, 0.5, 2.0])
    assert to_env_actions(np.array([2, 0]), DISCRETE).dtype == np.int64

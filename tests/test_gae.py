"""GAE and returns against numbers worked out by hand: terminations, truncations and bootstrapping."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from ppo_core.algorithm.buffer import RolloutBuffer
from ppo_core.algorithm.gae import compute_gae, standardize_rewards

GAMMA, LAM = 0.9, 0.8


def column(*xs: float) -> torch.Tensor:
    return torch.tensor(xs, dtype=torch.float32).unsqueeze(1)


def test_gae_by_hand_with_a_termination_and_a_bootstrapped_last_step() -> None:
    # env 0: rewards 1, 2, 3; the episode ends after step 1; V = .5, 1, 1.5; V(after the rollout) = 2.
    # t=2: delta = 3 + .9*2 - 1.5 = 3.3                      A = 3.3
    # t=1: delta = 2 + 0 (episode over) - 1 = 1.0            A = 1.0  (no carry across the boundary)
    # t=0: delta = 1 + .9*1 - .5 = 1.4                       A = 1.4 + .9*.8*1.0 = 2.12
    # env 1: rewards 0, 0, 1; V = 0; no ending; V(after) = 10.
    # t=2: A = 1 + 9 = 10;  t=1: A = 0 + .72*10 = 7.2;  t=0: A = .72*7.2 = 5.184
    rewards = torch.cat([column(1, 2, 3), column(0, 0, 1)], dim=1)
    values = torch.cat([column(0.5, 1.0, 1.5), column(0, 0, 0)], dim=1)
    dones = torch.cat([column(0, 1, 0), column(0, 0, 0)], dim=1)
    adv, ret = compute_gae(rewards, values, dones, torch.tensor([2.0, 10.0]), GAMMA, LAM)
    assert adv[:, 0].tolist() == pytest.approx([2.12, 1.0, 3.3])
    assert adv[:, 1].tolist() == pytest.approx([5.184, 7.2, 10.0])
    assert ret[:, 0].tolist() == pytest.approx([2.62, 2.0, 4.8])
    assert ret[:, 1].tolist() == pytest.approx([5.184, 7.2, 10.0])


def test_episode_ending_at_the_last_step_ignores_last_value() -> None:
    adv, _ = compute_gae(column(1.0), column(0.25), column(1.0), torch.tensor([1000.0]), GAMMA, LAM)
    assert adv[0, 0].item() == pytest.approx(0.75)


def test_lambda_one_gives_discounted_returns_and_lambda_zero_one_step_targets() -> None:
    rewards, values, dones = column(1, 1, 1), column(0.3, 0.2, 0.1), column(0, 0, 0)
    last = torch.tensor([5.0])
    _, mc = compute_gae(rewards, values, dones, last, GAMMA, 1.0)
    assert mc[0, 0].item() == pytest.approx(1 + 0.9 + 0.81 + 0.729 * 5.0)
    _, td = compute_gae(rewards, values, dones, last, GAMMA, 0.0)
    assert td[:, 0].tolist() == pytest.approx([1 + 0.9 * 0.2, 1 + 0.9 * 0.1, 1 + 0.9 * 5.0])


def fill(buffer: RolloutBuffer, rewards: list[float], dones: list[float], values: list[float]) -> None:
    for t, (r, d, v) in enumerate(zip(rewards, dones, values, strict=True)):
        buffer.store_step(t, torch.zeros(1, 2), torch.zeros(1, 1))
        buffer.values[t] = v
        buffer.store_outcome(t, np.array([r]), np.array([d]))


def test_truncation_bootstrap_is_added_to_the_truncated_steps_reward() -> None:
    # Same env 0 as above, but step 1 was a time-limit truncation with V(final_obs) = 4:
    # reward_1 becomes 2 + .9*4 = 5.6, so delta_1 = 5.6 - 1 = 4.6, A_1 = 4.6, A_0 = 1.4 + .72*4.6 = 4.712.
    buffer = RolloutBuffer(3, 1, obs_dim=2, action_dim=1, discrete=False)
    fill(buffer, [1, 2, 3], [0, 1, 0], [0.5, 1.0, 1.5])
    buffer.bootstrap[1, 0] = GAMMA * 4.0
    buffer.last_value.fill_(2.0)
    batch = buffer.batch(gamma=GAMMA, gae_lambda=LAM, standardize=False)
    assert batch.advantages.tolist() == pytest.approx([4.712, 4.6, 3.3])
    assert batch.returns.tolist() == pytest.approx([5.212, 5.6, 4.8])
    # Without the bootstrap (the notebook's rule) the truncation is treated like a death.
    buffer.bootstrap.zero_()
    plain = buffer.batch(gamma=GAMMA, gae_lambda=LAM, standardize=False)
    assert plain.advantages.tolist() == pytest.approx([2.12, 1.0, 3.3])


def test_standardized_rewards_get_the_bootstrap_after_standardizing() -> None:
    buffer = RolloutBuffer(3, 1, obs_dim=2, action_dim=1, discrete=False)
    fill(buffer, [1, 2, 3], [0, 1, 0], [0.0, 0.0, 0.0])
    buffer.bootstrap[1, 0] = 0.5
    buffer.last_value.fill_(0.0)
    batch = buffer.batch(gamma=GAMMA, gae_lambda=LAM, standardize=True)
    z = [-1.0, 0.5, 1.0]  # (r - 2) / std([1, 2, 3]) = (r - 2) / 1, plus the bootstrap on step 1
    assert batch.advantages.tolist() == pytest.approx([z[0] + 0.72 * z[1], z[1], z[2]], abs=1e-6)


def test_standardize_rewards_matches_the_notebook_formula() -> None:
    r = torch.tensor([[1.0, 5.0], [2.0, -3.0]])
    expected = (r - r.mean()) / (r.std() + 1e-8)
    assert torch.equal(standardize_rewards(r), expected)
    assert standardize_rewards(r).mean().item() == pytest.approx(0.0, abs=1e-6)

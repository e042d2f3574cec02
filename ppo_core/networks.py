"""Actor and critic networks, and the closed-form distribution maths the PPO loss needs.

The log-probabilities and entropies are written out by hand instead of building torch.distributions
objects: those validate their arguments and allocate on every call, which is a large share of the cost of
a minibatch step with networks this small. tests/test_networks.py checks them against torch.distributions.
"""

from __future__ import annotations

import math

import torch
from torch import nn

from ppo_core.config import PPOConfig
from ppo_core.envs import SpaceSpec

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
_ACTIVATIONS: dict[str, type[nn.Module]] = {"relu": nn.ReLU, "tanh": nn.Tanh}


# ---------------------------------------------------------------------- closed-form distributions
def gaussian_log_prob(mean: torch.Tensor, log_std: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log N(actions | mean, exp(log_std)), summed over the action dimensions -> shape [batch]."""
    z = (actions - mean) * torch.exp(-log_std)
    return (-0.5 * z.square() - log_std).sum(-1) - _HALF_LOG_2PI * mean.shape[-1]


def gaussian_entropy(log_std: torch.Tensor) -> torch.Tensor:
    """Entropy of a diagonal Gaussian with these log stds (a scalar: the std does not depend on the state)."""
    return (log_std + 0.5 + _HALF_LOG_2PI).sum()


def categorical_log_prob(logits: torch.Tensor, actions: torch.Tensor) -> torch.Tensor:
    """log softmax(logits)[actions] -> shape [batch]."""
    log_p = torch.log_softmax(logits, dim=-1)
    return log_p.gather(-1, actions.long().unsqueeze(-1)).squeeze(-1)


def categorical_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy of each row's categorical distribution -> shape [batch]."""
    log_p = torch.log_softmax(logits, dim=-1)
    return -(log_p.exp() * log_p).sum(-1)


# ---------------------------------------------------------------------- networks
def mlp(in_dim: int, out_dim: int, hidden_size: int, num_layers: int, activation: str) -> nn.Sequential:
    """num_layers hidden layers of hidden_size units, then a linear output layer."""
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(num_layers):
        layers += [nn.Linear(width, hidden_size), _ACTIVATIONS[activation]()]
        width = hidden_size
    layers.append(nn.Linear(width, out_dim))
    return nn.Sequential(*layers)


def orthogonal_init(net: nn.Sequential, head_gain: float) -> None:
    """CleanRL/SB3 initialisation: orthogonal weights (gain sqrt 2, head_gain on the last layer), zero bias."""
    linears = [m for m in net if isinstance(m, nn.Linear)]
    for i, layer in enumerate(linears):
        nn.init.orthogonal_(layer.weight, gain=head_gain if i == len(linears) - 1 else math.sqrt(2.0))
        nn.init.zeros_(layer.bias)


class GaussianActor(nn.Module):
    """Gaussian policy like the notebook's: tanh-squashed mean, state-independent learned log std."""

    discrete = False

    def __init__(self, obs_dim: int, action_dim: int, hidden_size: int, num_layers: int, activation: str,
                 log_std_init: float) -> None:
        super().__init__()
        self.net = mlp(obs_dim, action_dim, hidden_size, num_layers, activation)
        self.log_std = nn.Parameter(torch.full((action_dim,), float(log_std_init)))

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The mean action, in [-1, 1]."""
        return torch.tanh(self.net(obs))

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampled raw actions (not clipped: their log-prob is what the update compares against) + log-probs."""
        mean = self(obs)
        noise = torch.randn(mean.shape, generator=generator, dtype=mean.dtype)
        actions = mean + noise * torch.exp(self.log_std)
        return actions, gaussian_log_prob(mean, self.log_std, actions)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return self(obs)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        """Log-probs of ``actions`` [batch] and the mean entropy (a scalar)."""
        return gaussian_log_prob(self(obs), self.log_std, actions), gaussian_entropy(self.log_std)

    def action_std(self) -> float:
        return float(torch.exp(self.log_std.detach()).mean())


class CategoricalActor(nn.Module):
    """Categorical policy over a Discrete action space: the MLP outputs the logits."""

    discrete = True

    def __init__(self, obs_dim: int, num_actions: int, hidden_size: int, num_layers: int,
                 activation: str) -> None:
        super().__init__()
        self.net = mlp(obs_dim, num_actions, hidden_size, num_layers, activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        """The logits."""
        return self.net(obs)

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self(obs)
        probs = torch.softmax(logits, dim=-1)
        actions = torch.multinomial(probs, 1, generator=generator).squeeze(-1)
        return actions, categorical_log_prob(logits, actions)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return self(obs).argmax(-1)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self(obs)
        return categorical_log_prob(logits, actions), categorical_entropy(logits).mean()

    def action_std(self) -> float:
        return math.nan


Actor = GaussianActor | CategoricalActor


class Critic(nn.Module):
    """State-value network: MLP -> one number per observation."""

    def __init__(self, obs_dim: int, hidden_size: int, num_layers: int, activation: str) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden_size, num_layers, activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)


def build_networks(spec: SpaceSpec, cfg: PPOConfig) -> tuple[Actor, Critic]:
    """The actor for the env's action space and the critic, initialised as cfg says.

    Called after the caller seeded torch (the initial weights come from torch's default generator).
    """
    if spec.discrete:
        actor: Actor = CategoricalActor(spec.obs_dim, spec.action_dim, cfg.hidden_size, cfg.num_layers,
                                        cfg.activation)
    else:
        actor = GaussianActor(spec.obs_dim, spec.action_dim, cfg.hidden_size, cfg.num_layers, cfg.activation,
                              cfg.log_std_init)
    critic = Critic(spec.obs_dim, cfg.hidden_size, cfg.num_layers, cfg.activation)
    if cfg.ortho_init:
        orthogonal_init(actor.net, head_gain=0.01)
        orthogonal_init(critic.net, head_gain=1.0)
    return actor, critic


def build_optimizer(actor: nn.Module, critic: nn.Module, cfg: PPOConfig) -> torch.optim.Adam:
    """One Adam over both networks, like the notebook.

    fused=True runs the whole Adam step as one kernel per parameter instead of a Python loop of small
    ops; on CPU that is a measurable part of every minibatch step.
    """
    params = list(actor.parameters()) + list(critic.parameters())
    return torch.optim.Adam(params, lr=cfg.learning_rate, eps=cfg.adam_eps, fused=True)

"""Actor and critic networks, and the closed-form distribution maths the PPO loss needs.

The log-probabilities and entropies are written out by hand instead of building torch.distributions
objects: those validate their arguments and allocate on every call, which is a large share of the cost of
a minibatch step with networks this small. tests/test_networks.py checks them against torch.distributions.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import torch
from torch import nn
from torch.nn import functional as F

from ppo_core.config import PPOConfig
from ppo_core.envs import SpaceSpec

_HALF_LOG_2PI = 0.5 * math.log(2.0 * math.pi)
#: backward(g_log_probs [B], g_entropy) of a manual actor pass: writes the actor's .grad tensors.
Backward = Callable[[torch.Tensor, float], None]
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
class MLP(nn.Sequential):
    """Linear/activation layers with a lean forward.

    Still an nn.Sequential (state_dict keys ``net.0.weight``..., iteration, printing), but forward calls
    F.linear on the layers' parameters directly: that skips the hooks machinery of one Module.__call__ per
    layer, a measurable share of a minibatch step and of every rollout step with layers this small.
    Same arithmetic as calling the layers (nn.Linear.forward is F.linear).
    """

    def __init__(self, layers: list[nn.Module], activation: str) -> None:
        super().__init__(*layers)
        self._activation = torch.relu if activation == "relu" else torch.tanh
        self._linears = [m for m in layers if isinstance(m, nn.Linear)]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        *hidden, last = self._linears
        for layer in hidden:
            x = self._activation(F.linear(x, layer.weight, layer.bias))
        return F.linear(x, last.weight, last.bias)

    # Hand-written backward (see ppo.minibatch_grads for why): forward_keep + backward_into compute the
    # same gradients autograd would (tests/test_ppo_loss.py compares them) with a third fewer ops.
    def forward_keep(self, x: torch.Tensor) -> tuple[torch.Tensor, list[torch.Tensor]]:
        """Like forward (call it under no_grad), also returning each linear layer's input for backward_into."""
        inputs = []
        *hidden, last = self._linears
        for layer in hidden:
            inputs.append(x)
            x = self._activation(torch.addmm(layer.bias, x, layer.weight.t()))
        inputs.append(x)
        return torch.addmm(last.bias, x, last.weight.t()), inputs

    def backward_into(self, inputs: list[torch.Tensor], grad_out: torch.Tensor) -> None:
        """Write dL/dW and dL/db of every layer into its .grad (overwriting), given dL/d(output).

        The .grad tensors must exist (FlatAdam creates them as views of its flat gradient).
        """
        g = grad_out
        for i in range(len(self._linears) - 1, -1, -1):
            layer = self._linears[i]
            torch.mm(g.t(), inputs[i], out=layer.weight.grad)
            torch.sum(g, 0, out=layer.bias.grad)
            if i:
                h = inputs[i]  # this layer's input = the previous layer's activation output
                # aten's own activation backwards: one fused op each (a bool-mask multiply costs three)
                g = (torch.ops.aten.threshold_backward(g @ layer.weight, h, 0.0) if self._activation is torch.relu
                     else torch.ops.aten.tanh_backward(g @ layer.weight, h))


def mlp(in_dim: int, out_dim: int, hidden_size: int, num_layers: int, activation: str) -> MLP:
    """num_layers hidden layers of hidden_size units, then a linear output layer."""
    layers: list[nn.Module] = []
    width = in_dim
    for _ in range(num_layers):
        layers += [nn.Linear(width, hidden_size), _ACTIVATIONS[activation]()]
        width = hidden_size
    layers.append(nn.Linear(width, out_dim))
    return MLP(layers, activation)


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

    def actions_from_noise(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """Raw sampled actions, mean + noise * std, not clipped (their log-prob is what the update compares
        against), from standard normal noise drawn beforehand (rollout.draw_noise says why)."""
        return torch.tanh(self.net(obs)).addcmul_(noise, torch.exp(self.log_std))

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        """Sampled raw actions and their log-probs."""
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

    def log_prob_entropy_manual(self, obs: torch.Tensor, actions: torch.Tensor
                                ) -> tuple[torch.Tensor, torch.Tensor, Backward]:
        """log_prob_entropy without autograd, plus backward(g_log_probs, g_entropy) writing the .grads."""
        z, inputs = self.net.forward_keep(obs)
        mean = torch.tanh(z)
        inv_std = torch.exp(-self.log_std)
        scaled = (actions - mean) * inv_std
        sq = scaled.square()
        log_probs = -0.5 * sq.sum(-1) - self.log_std.sum() - _HALF_LOG_2PI * mean.shape[-1]

        def backward(g_log_probs: torch.Tensor, g_entropy: float) -> None:
            g = g_log_probs.unsqueeze(-1)
            # d lp/d log_std = scaled^2 - 1 and d entropy/d log_std = 1; d lp/d mean = scaled / std
            torch.sum(g * (sq - 1.0), 0, out=self.log_std.grad)
            self.log_std.grad.add_(g_entropy)
            # through tanh: aten's fused tanh_backward, g * (1 - mean^2) in one op instead of three
            self.net.backward_into(inputs, torch.ops.aten.tanh_backward((g * scaled).mul_(inv_std), mean))

        return log_probs, gaussian_entropy(self.log_std), backward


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

    def actions_from_noise(self, obs: torch.Tensor, noise: torch.Tensor) -> torch.Tensor:
        """A categorical sample by the Gumbel-max trick: argmax(logits + Gumbel noise drawn beforehand)."""
        return (self(obs) + noise).argmax(-1)

    def sample(self, obs: torch.Tensor, generator: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self(obs)
        actions = torch.multinomial(torch.softmax(logits, dim=-1), 1, generator=generator).squeeze(-1)
        return actions, categorical_log_prob(logits, actions)

    def deterministic(self, obs: torch.Tensor) -> torch.Tensor:
        return self(obs).argmax(-1)

    def log_prob_entropy(self, obs: torch.Tensor, actions: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        logits = self(obs)
        return categorical_log_prob(logits, actions), categorical_entropy(logits).mean()

    def action_std(self) -> float:
        return math.nan

    def log_prob_entropy_manual(self, obs: torch.Tensor, actions: torch.Tensor
                                ) -> tuple[torch.Tensor, torch.Tensor, Backward]:
        """log_prob_entropy without autograd, plus backward(g_log_probs, g_entropy) writing the .grads."""
        logits, inputs = self.net.forward_keep(obs)
        log_p = torch.log_softmax(logits, dim=-1)
        p = log_p.exp()
        index = actions.long().unsqueeze(-1)
        row_entropy = -(p * log_p).sum(-1)

        def backward(g_log_probs: torch.Tensor, g_entropy: float) -> None:
            g = g_log_probs.unsqueeze(-1)
            # d log p[a]/d logits = onehot(a) - p;  d H/d logits = -p (log p + H), H averaged over the batch
            g_logits = (p * (log_p + row_entropy.unsqueeze(-1))).mul_(-g_entropy / len(logits)).sub_(p * g)
            g_logits.scatter_add_(-1, index, g)
            self.net.backward_into(inputs, g_logits)

        return log_p.gather(-1, index).squeeze(-1), row_entropy.mean(), backward


Actor = GaussianActor | CategoricalActor


class Critic(nn.Module):
    """State-value network: MLP -> one number per observation."""

    def __init__(self, obs_dim: int, hidden_size: int, num_layers: int, activation: str) -> None:
        super().__init__()
        self.net = mlp(obs_dim, 1, hidden_size, num_layers, activation)

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(obs).squeeze(-1)

    def value_manual(self, obs: torch.Tensor) -> tuple[torch.Tensor, Callable[[torch.Tensor], None]]:
        """Values without autograd, plus backward(g_values) writing the .grads."""
        out, inputs = self.net.forward_keep(obs)
        return out.squeeze(-1), lambda g_values: self.net.backward_into(inputs, g_values.unsqueeze(-1))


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


def bind_to_flat(modules: list[nn.Module], flat: torch.Tensor, grad: torch.Tensor, *, copy_values: bool) -> None:
    """Make every parameter of ``modules`` (in order) a view into ``flat`` and its .grad a view into ``grad``.

    ``copy_values`` first copies the parameters' current values into ``flat`` (building an optimizer);
    without it the parameters take the values already in ``flat`` (a second process attaching to the
    shared weights of a run, parallel.py).
    """
    offset = 0
    for p in (p for m in modules for p in m.parameters()):
        n = p.numel()
        if copy_values:
            flat[offset:offset + n].copy_(p.detach().reshape(-1))
        p.data = flat[offset:offset + n].view_as(p)
        p.grad = grad[offset:offset + n].view_as(p)  # never set to None: backward adds in place
        offset += n
    if offset != flat.numel():
        raise ValueError(f"the modules have {offset} parameters, the flat vector {flat.numel()}")


def combined_norm(first: torch.Tensor, second: torch.Tensor) -> torch.Tensor:
    """The L2 norm of two vectors together, from their norms (one formula for one process or two)."""
    return torch.sqrt(first * first + second * second)


def num_parameters(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


class FlatAdam:
    """Adam (the same update as torch.optim.Adam) over actor and critic stored as ONE contiguous vector.

    Why: with networks this small a minibatch step is dominated by per-tensor overhead, not arithmetic.
    Making every parameter a view into one flat buffer (and every .grad a view into one flat gradient)
    turns zero_grad, gradient-norm clipping, the Adam step and the NaN check into a handful of ops on one
    tensor instead of a Python loop over 13+ tensors; autograd accumulates straight into the views.
    The modules keep their normal parameters (state_dict, load_state_dict and deepcopy work as usual).
    """

    def __init__(self, modules: list[nn.Module], lr: float, eps: float = 1e-8,
                 betas: tuple[float, float] = (0.9, 0.999)) -> None:
        total = sum(num_parameters(m) for m in modules)
        self.flat = torch.empty(total)
        self.grad = torch.zeros(total)
        bind_to_flat(modules, self.flat, self.grad, copy_values=True)
        # Where the first module (the actor) ends: the gradient norm is taken per module and then combined,
        # the same arithmetic whether one process holds both or two processes one each (parallel.py).
        self.split = num_parameters(modules[0]) if len(modules) > 1 else total
        self.lr, self.eps, self.betas = lr, eps, betas
        self._step_count = torch.zeros(())  # a tensor: what torch's fused Adam kernel reads
        self._pieces: list[list[torch.Tensor]] | None = None
        self.exp_avg = torch.zeros(total)
        self.exp_avg_sq = torch.zeros(total)

    @property
    def steps(self) -> int:
        """Adam steps taken (what the bias correction uses)."""
        return int(self._step_count)

    @steps.setter
    def steps(self, value: int) -> None:
        self._step_count.fill_(value)

    def tensors(self) -> dict[str, torch.Tensor]:
        """Weights, gradient and moments by name: what a second process attaches to (:meth:`attach`)."""
        return {"flat": self.flat, "grad": self.grad, "exp_avg": self.exp_avg, "exp_avg_sq": self.exp_avg_sq}

    @classmethod
    def attach(cls, tensors: dict[str, torch.Tensor], lr: float, eps: float, steps: int,
               betas: tuple[float, float] = (0.9, 0.999)) -> FlatAdam:
        """An optimizer over existing (shared) tensors from :meth:`tensors`; parameters are bound separately
        with :func:`bind_to_flat`."""
        opt = object.__new__(cls)
        opt.flat, opt.grad = tensors["flat"], tensors["grad"]
        opt.exp_avg, opt.exp_avg_sq = tensors["exp_avg"], tensors["exp_avg_sq"]
        opt._step_count = torch.tensor(float(steps))
        opt._pieces = None
        opt.lr, opt.eps, opt.betas = lr, eps, betas
        opt.split = opt.flat.numel()
        return opt

    def share_memory_(self) -> FlatAdam:
        """Move weights, gradient and moments to shared memory in place (the parameter views follow), so a
        second process can train part of them (parallel.py)."""
        for t in (self.flat, self.grad, self.exp_avg, self.exp_avg_sq):
            t.share_memory_()
        return self

    def part(self, start: int, stop: int) -> FlatAdam:
        """An Adam over elements [start, stop) only, sharing this one's tensors and hyperparameters.

        Adam is elementwise, so stepping the actor's part and the critic's part separately (in two
        processes) is the same update as one step over the whole vector, provided both parts take the same
        number of steps. The part keeps its own step count; the caller sets this one's afterwards.
        """
        return FlatAdam.attach({name: t[start:stop] for name, t in self.tensors().items()}, self.lr, self.eps,
                               self.steps, self.betas)

    def zero_grad(self) -> None:
        self.grad.zero_()

    def clip_grad_norm(self, max_norm: float,
                       combine: Callable[[torch.Tensor], torch.Tensor] | None = None) -> torch.Tensor:
        """Scale the gradient to global L2 norm <= max_norm (as nn.utils.clip_grad_norm_); return the norm.

        ``combine`` turns this vector's norm into the global one when this is a :meth:`part` (the other
        part's gradient counts too, parallel.py).
        """
        if combine is not None:
            norm = combine(torch.linalg.vector_norm(self.grad))
        elif self.split < self.grad.numel():
            norm = combined_norm(torch.linalg.vector_norm(self.grad[:self.split]),
                                 torch.linalg.vector_norm(self.grad[self.split:]))
        else:
            norm = torch.linalg.vector_norm(self.grad)
        self.grad.mul_(torch.clamp(max_norm / (norm + 1e-6), max=1.0))
        return norm

    def step(self) -> None:
        """One Adam step with torch's fused CPU kernel (what torch.optim.Adam(fused=True) runs): one pass
        over the vector instead of six ops, each reading and writing it (measured: about 2x faster)."""
        beta1, beta2 = self.betas
        self._step_count += 1  # the kernel reads the count of the step it takes (as torch.optim.Adam does)
        if self._pieces is None:
            # Actor and critic as two pieces: the kernel's vector/tail split then falls on the same elements
            # as when two processes step one piece each (parallel.py), so both give the same bits. Views, made
            # once: they stay valid when the tensors move to shared memory or load a checkpoint in place.
            bounds = [(0, self.split), (self.split, None)] if self.split < self.flat.numel() else [(0, None)]
            self._pieces = [[t[a:b] for a, b in bounds] for t in (self.flat, self.grad, self.exp_avg, self.exp_avg_sq)]
        torch._fused_adam_(*self._pieces, [], [self._step_count] * len(self._pieces[0]), lr=self.lr, beta1=beta1,
                           beta2=beta2, weight_decay=0.0, eps=self.eps, amsgrad=False, maximize=False)

    def params_finite(self) -> bool:
        # One reduction: any NaN/inf makes the sum NaN/inf (finite weights near 1e38 would too, and are no
        # better). Elementwise isfinite over the vector costs more.
        return math.isfinite(float(self.flat.sum()))

    def state_dict(self) -> dict[str, object]:
        return {"kind": "flat_adam", "steps": self.steps, "lr": self.lr, "eps": self.eps,
                "betas": list(self.betas), "exp_avg": self.exp_avg.clone(), "exp_avg_sq": self.exp_avg_sq.clone()}

    def load_state_dict(self, state: dict[str, object]) -> None:
        if state.get("kind") != "flat_adam" or state["exp_avg"].shape != self.exp_avg.shape:
            raise ValueError("optimizer state does not match these networks")
        self.steps = int(state["steps"])
        self.lr, self.eps = float(state["lr"]), float(state["eps"])
        self.betas = (float(state["betas"][0]), float(state["betas"][1]))
        self.exp_avg.copy_(state["exp_avg"])
        self.exp_avg_sq.copy_(state["exp_avg_sq"])


def build_optimizer(actor: nn.Module, critic: nn.Module, cfg: PPOConfig) -> FlatAdam:
    """One Adam over both networks, like the notebook (see FlatAdam for why it is flat)."""
    return FlatAdam([actor, critic], lr=cfg.learning_rate, eps=cfg.adam_eps)

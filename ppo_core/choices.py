"""The choice lists the config declares, in one place.

Config's validation and :func:`ppo_core.config.hp` read them (and through the field specs the CLI's flags
and the Train form's select boxes), the networks build the activation modules from :data:`ACTIVATIONS`, and
the README points here. No torch import: config reads this module and must stay cheap to import.
"""

from __future__ import annotations

#: Hidden-layer activations: the config's name -> the torch.nn module class of that name. Adding one is this
#: one line plus its test. The fused engine runs those it has a hand-derived derivative for
#: (engines/fused.py's ACTIVATION_DERIVATIVES); engine=auto trains any other on autograd, and engine=fused
#: refuses it, naming the module.
ACTIVATIONS: dict[str, str] = {
    "relu": "ReLU", "tanh": "Tanh", "elu": "ELU", "gelu": "GELU", "silu": "SiLU", "leaky_relu": "LeakyReLU",
}
#: How an update computes its gradients (ppo_core.engines): "auto" is "fused" where it can run the network.
ENGINES = ("auto", "autograd", "fused")
#: 'sync' steps all envs in this process, 'async' in subprocesses (gymnasium's vector envs).
VECTOR_MODES = ("sync", "async")
#: How rewards are normalised before GAE (the trainer, with ppo_core.normalization).
REWARD_MODES = ("standardize_rollout", "scale_returns", "none", "sign")
#: What reads the observations before the heads (ppo_core/cnn.py): "auto" is "cnn" for image observations
#: (a uint8 Box of H x W [x C] pixels), "mlp" (the heads' hidden layers alone) for flat ones.
ENCODERS = ("auto", "mlp", "cnn")

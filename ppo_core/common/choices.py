"""The choice lists the config declares, in one place.

Config's validation and :func:`ppo_core.config.ppo_config.hp` read them (and through the field specs the CLI's flags
and the Train form's select boxes), the networks build the activation modules from :data:`ACTIVATIONS`, and
the README points here. No torch import: config reads this module and must stay cheap to import.
"""

from __future__ import annotations

#: Hidden-layer activations: the config's name -> the torch.nn module class of that name. Adding one is this
#: one line: tests/test_engines.py reads this dict (engine=auto trains it on autograd, engine=fused refuses it,
#: naming it).
ACTIVATIONS: dict[str, str] = {
    "relu": "ReLU", "tanh": "Tanh", "elu": "ELU", "gelu": "GELU", "silu": "SiLU", "leaky_relu": "LeakyReLU",
}
#: The activations the fused engine has a hand-derived backward for (algorithm/engines/fused.py's
#: ACTIVATION_DERIVATIVES, which tests/test_engines.py holds this list against): what config validation knows
#: of the fused engine without building a network. The engine itself still inspects and probes the real modules.
FUSED_ACTIVATIONS = ("relu", "tanh", "elu", "gelu", "silu", "leaky_relu")
#: How an update computes its gradients (ppo_core.algorithm.engines): "auto" is "fused" where it can run the network.
ENGINES = ("auto", "autograd", "fused")
#: 'sync' steps all envs in this process, 'async' in subprocesses (gymnasium's vector envs).
VECTOR_MODES = ("sync", "async")
#: Which checkpoint a run hands over (the trainer's delivery, ppo_core/training/evaluations.py): the last update's
#: weights, or the ones whose periodic evaluation scored best.
DELIVER_CHOICES = ("final", "best_eval")
#: Weights & Biases logging of a run (ppo_core/sharing/wandb_sink.py): none, files in the run folder for a later
#: ``wandb sync``, or live to the W&B server.
WANDB_MODES = ("off", "offline", "online")
#: A recurrent layer between the observation and the actor's (and critic's) MLP (ppo_core.algorithm.recurrent).
RECURRENT = ("none", "lstm", "gru")
#: mask_velocity: the observation components that are velocities, zeroed as RL Zoo's *NoVel envs do
#: (sb3-contrib's MaskVelocityWrapper). Keyed by canonical env id.
VELOCITY_INDICES: dict[str, tuple[int, ...]] = {
    "CartPole-v1": (1, 3),  # cart velocity, pole angular velocity
    "Pendulum-v1": (2,),  # angular velocity
    "LunarLander-v3": (2, 3, 5),  # x / y velocity, angular velocity
    "LunarLanderContinuous-v3": (2, 3, 5),
}
#: How rewards are normalised before GAE (the trainer, with ppo_core.algorithm.normalization); 'sign' trains on
#: sign(reward), as CleanRL's ClipRewardEnv (the episodes keep the env's own rewards).
REWARD_MODES = ("standardize_rollout", "scale_returns", "none", "sign")
#: What reads the observations before the heads (ppo_core/algorithm/cnn.py): "auto" is "cnn" (the Nature CNN) for
#: image observations of at least NATURE_MIN_SIDE pixels a side, "grid_cnn" (MinAtar's small CNN) for smaller
#: ones (10x10 grids), "mlp" (the heads' hidden layers alone) for flat ones.
ENCODERS = ("auto", "mlp", "cnn", "grid_cnn")
#: The Nature CNN's convolutions (8x8 stride 4, 4x4 stride 2, 3x3) need at least this many pixels a side.
NATURE_MIN_SIDE = 36
#: The Gaussian policy's mean (ppo_core.algorithm.networks.GaussianActor): "tanh" squashes the network's output into
#: [-1, 1] (the seed notebook's); "linear" leaves it unbounded, as SB3's DiagGaussianDistribution: either way the
#: sample is stored unclipped with its log-prob and clipped to the bounds only when the env is stepped.
GAUSSIAN_MEANS = ("tanh", "linear")
#: The learning rate over a run (the trainer's current_learning_rate): fixed, decayed linearly to 0 over
#: total_timesteps, or moved by each update's approx KL against kl_threshold (rl_games' "adaptive" schedule).
LR_SCHEDULES = ("constant", "linear", "kl_adaptive")


def image_encoder(encoder: str, height: int, width: int) -> str:
    """The convolutional encoder ("cnn" or "grid_cnn") that reads (C, height, width) frames for the config's
    ``encoder`` value ("auto": the Nature CNN where it fits, else the grid CNN)."""
    if encoder == "auto":
        return "cnn" if min(height, width) >= NATURE_MIN_SIDE else "grid_cnn"
    return encoder
